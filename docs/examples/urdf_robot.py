"""A robot from a URDF: the packaged six-legged walker in the paper's tunnel, through pytorch-kinematics.

The measurement (the sensor link's distance to the nearest wall) and the safety check (no leg tip beyond a
wall, so rotation counts) come from the URDF's kinematic chain, batched and differentiable. With the sensor
at the body centre it equals the closed form h = 17 - |x|, which the planners then use as their faster model;
with the sensor mounted 2 cm forward it does not, and the planner plans on the URDF model itself.
Run it: ``python docs/examples/urdf_robot.py``.
"""

import torch

import torchclf as tc
from torchclf.models.systems import Scene, URDFRobot, walker_urdf
from torchclf.models.systems.kinematics import WALKER_LINKS
from torchclf.planners import LQG, ApproxCLF, ApproxCLFSettings
from torchclf.sim import simulate

torch.set_num_threads(1)

walker = tc.systems.tunnel(robot="urdf")                 # the URDF walker as the true system
closed_form = walker.model                               # its planning model: the equivalent closed form
states = torch.stack([torch.linspace(-11.0, 11.0, 9), torch.linspace(-0.6, 0.6, 9)], -1).double()
difference = (walker.measure(states, 0) - closed_form.measure(states, 0)).abs().max()
print(f"{walker.name}: URDF measurement - closed form, largest over 9 states: {difference:.1e} cm")

near_wall = torch.tensor([[11.0, 0.0], [11.0, 0.6]], dtype=torch.float64)   # straight, and turned 0.6 rad
print("11 cm off centre: footprint safe (straight, turned) =", walker.is_safe(near_wall).tolist(),
      "| centre-based safe =", closed_form.safe(near_wall, 0).tolist())

ukf = tc.UKF(closed_form, tc.UnscentedSettings.isas())
result = simulate(walker, LQG(closed_form), runs=5, steps=15, seed=0, estimator=ukf)
print(f"LQG on the URDF walker, 5 runs x 15 steps: total cost {result.summary()['total_cost_mean']:.2f}, "
      f"{result.safety_stops} safety stops (footprint-based)")

robot = URDFRobot(walker_urdf(sensor_offset=(0.0, 2.0)), scene=Scene.tunnel(wall=17.0), **WALKER_LINKS)
forward = closed_form.replace(measure=robot.measure, is_safe=robot.is_safe, name="walker-sensor-forward")
turned = torch.tensor([[5.0, 0.5]], dtype=torch.float64)
print(f"sensor 2 cm forward, at x = 5 turned 0.5 rad: h = {forward.measure(turned, 0).item():.3f} cm "
      f"(closed form {closed_form.measure(turned, 0).item():.3f})")
planner = ApproxCLF(forward, ApproxCLFSettings(horizon=3, candidates=3), tc.UKF(forward, tc.UnscentedSettings.isas()))
plan = planner.plan(tc.Gaussian(forward.initial_mean[None], forward.initial_cov[None]), 0)
print(f"ApproxCLF on the URDF model (N = 3): input {plan.input[0, 0]:+.3f} rad, {plan.info(0).status.name}")
