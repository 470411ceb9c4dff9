"""A new system in 20 lines: plain functions -> tc.System -> one UKF step -> an ApproxCLF plan.

A cart on a rail (position, velocity) is pushed by a bounded force and measures its range to a beacon
that stands 1 m beside the rail at position 3. The range tells |x - 3|, not the side: the same kind of
ambiguity as the paper's tunnel. Run it from anywhere: ``python docs/examples/system_in_20_lines.py``.
"""

import torch

import torchclf as tc
from torchclf.planners import ApproxCLF, ApproxCLFSettings

torch.set_num_threads(1)


def f(x, u, k):                                          # x [..., 2], u [..., 1] -> [..., 2]; broadcasts
    position, velocity = x[..., 0], x[..., 1]
    return torch.stack([position + 0.1 * velocity, 0.95 * velocity + 0.1 * u[..., 0]], dim=-1)


def h(x, k):                                             # x [..., 2] -> [..., 1]: the range to the beacon
    return torch.sqrt((x[..., :1] - 3.0) ** 2 + 1.0)


system = tc.System(
    dynamics=f, measure=h,
    process_noise=[[1e-3, 0.0], [0.0, 1e-2]], measurement_noise=0.05,
    input_lower=[-1.0], input_upper=[1.0],
    cost=tc.QuadraticCost(state_weight=[[1.0, 0.0], [0.0, 0.1]], input_weight=0.1),
    initial_mean=[1.0, 0.0], initial_cov=[[0.5, 0.0], [0.0, 0.1]],
    name="cart-and-beacon",
)
print(f"{system.name}: n = {system.state_dim}, m = {system.input_dim}, p = {system.measurement_dim}")

ukf = tc.UKF(system, tc.UnscentedSettings.isas())        # settings are one object, not keywords
belief = tc.Gaussian(system.initial_mean[None], system.initial_cov[None])   # a batch of one belief
predicted = ukf.predict(belief, torch.tensor([[0.5]], dtype=torch.float64), k=0)
updated = ukf.update(predicted, torch.tensor([[2.1]], dtype=torch.float64), k=1)
print("UKF: variance of the position", f"{belief.cov[0, 0, 0]:.3f} -> {predicted.cov[0, 0, 0]:.3f} (predict)",
      f"-> {updated.cov[0, 0, 0]:.3f} (update)")

planner = ApproxCLF(system, ApproxCLFSettings(horizon=4, candidates=3), ukf)  # a tree over expected measurements
plan = planner.plan(updated, 1)
info = plan.info(0)                                      # one batch element's record
print(f"ApproxCLF plan at k = 1: input {plan.input[0, 0]:+.3f} (within [-1, 1]), "
      f"status {info.status.name}, expected cost {info.expected_cost:.3f}, {planner.tree_nodes()} tree nodes")
