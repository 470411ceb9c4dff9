"""An online control loop: a sensor you supply, a Controller (filter + planner), a time budget per step.

The "robot" here is the tunnel walker simulated in a few lines; on hardware, `sensor` reads the distance sensor
and `actuate` sends the turn rate. Each step folds the new measurement into the belief, plans within the
deadline and returns the input inside the bounds. A NaN reading (a dropout) is skipped and counted. The deadline
bounds the optimizer's iterations; the LQG start, the filter step and the final ranking come on top of it.
"""

import time

import torch

import torchclf as tc

system = tc.systems.tunnel()
planner = tc.ApproxCLF(system, tc.ApproxCLFSettings(horizon=6, measurement_rule=tc.Expected()))
controller = tc.Controller(system, planner, tc.UKF(system, tc.UnscentedSettings.isas()))

generator = torch.Generator().manual_seed(0)
state = system.initial_mean + 0.5 * torch.randn(2, generator=generator, dtype=torch.float64)


def actuate(u: torch.Tensor) -> None:
    """Apply the input to the 'robot' (here: its dynamics with process noise)."""
    global state
    noise = torch.randn(2, generator=generator, dtype=torch.float64) * system.process_cov(state, 0).diagonal().sqrt()
    state = system.dynamics(state, u, 0) + noise


def sensor(k: int) -> torch.Tensor:
    """The distance sensor; every fourth reading drops out (NaN)."""
    if k % 4 == 3:
        return torch.tensor([float("nan")], dtype=torch.float64)
    noise = torch.randn(1, generator=generator, dtype=torch.float64) * system.measurement_cov(state, k).diagonal().sqrt()
    return system.measure(state, k) + noise


BUDGET = 0.05  # seconds of planning per step (a 20 Hz loop with room for the rest)
controller.reset()
u = controller.step(deadline=BUDGET)
for k in range(1, 11):
    actuate(u)
    tick = time.perf_counter()
    u = controller.step(sensor(k), deadline=BUDGET)
    took = time.perf_counter() - tick
    status = tc.PlanStatus(int(controller.last_plan.status[0])).name
    print(f"step {k:2d}: u = {float(u):+.3f}  estimate x = {float(controller.estimate.mean[0, 0]):+6.2f}  "
          f"plan {1e3 * took:5.1f} ms  {status}")
print(f"skipped measurements: {int(controller.skipped[0])}; true x = {float(state[0]):+.2f}")
