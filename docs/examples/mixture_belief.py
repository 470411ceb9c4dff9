"""A belief that holds both mirror hypotheses: a GaussianMixture, the Gaussian-sum UKF, a plan over the mixture.

In the tunnel the sensor reads h = 17 - |x|: it cannot tell x from -x. Near the centre the posterior is
bimodal, and one Gaussian (the UKF) locks onto one side. A bank of UKFs (``GaussianSumUKF``) splits its
components where h is nonlinear and keeps both sides; ApproxCLF then plans over the whole mixture (every tree
node a K-component mixture). Run it: ``python docs/examples/mixture_belief.py``.
"""

import torch

import torchclf as tc
from torchclf.planners import ApproxCLF, ApproxCLFSettings
from torchclf.sim import simulate

torch.set_num_threads(1)

system = tc.systems.tunnel(initial_mean=(0.3, 0.0))     # the robot starts near the centre
isas = tc.UnscentedSettings.isas()
bank = tc.GaussianSumUKF(system, isas, tc.GaussianSumSettings(max_components=6, planning_components=2))
start = tc.Gaussian(system.initial_mean[None], system.initial_cov[None])
mixture = bank.initial(start)                            # K = 6 slots, one of them used
u, y = torch.zeros(1, 1, dtype=torch.float64), torch.tensor([[16.9]], dtype=torch.float64)
mixture = bank.update(bank.predict(mixture, u, 0), y, 1) # y = 16.9: |x| is about 0.1, on either side
used = mixture.weights[0] > 0
print(f"after one update: {int(used.sum())} components, weights {mixture.weights[0][used].numpy().round(3)}, "
      f"x means {mixture.means[0, used, 0].numpy().round(2)}")
right = mixture.probability(lambda means, covs: torch.special.ndtr(means[..., 0] / covs[..., 0, 0].sqrt()))
print(f"P(x > 0) = {right.item():.3f}; "
      f"moment-matched mean x {mixture.moments().mean[0, 0]:+.3f}, heaviest component {mixture.dominant().mean[0, 0]:+.3f}")

planning = bank.planning_belief(mixture)                 # reduced to 2 components (Runnalls, moments kept)
for view, what in (("whole", "the whole mixture"), ("dominant", "its heaviest component")):
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=4, candidates=3, mixture=view), bank.ukf,
                        components=planning.components)  # the tree is sized for K components
    plan = planner.plan(planning, 1)
    print(f"ApproxCLF (N = 4) over {what:>22}: input {plan.input[0, 0]:+.3f}, "
          f"expected cost {plan.expected_cost[0]:.3f}")

# the closed loop: the bank filters every run, the planner sees its 2-component reduction at each step
tunnel = tc.systems.tunnel()
bank = tc.GaussianSumUKF(tunnel, isas, tc.GaussianSumSettings(planning_components=2))
planner = ApproxCLF(tunnel, ApproxCLFSettings(horizon=4, candidates=3), bank.ukf, components=2)
result = simulate(tunnel, planner, runs=3, steps=10, seed=0, estimator=bank)
print(f"ApproxCLF-GM on the tunnel, 3 runs x 10 steps: total cost {result.summary()['total_cost_mean']:.2f}, "
      f"{result.safety_stops} safety stops, mean |x estimate| at the end {result.means[:, -1, 0].abs().mean():.2f}")
