"""The paper's miniature walking robot in a tunnel (Chlebek & Hanebeck, Sec. II and IV).

State [x cm, phi rad]: lateral offset from the path and relative heading. The
robot walks at constant speed and steers by u (rad):

    x_{k+1}   = x_k + sin(phi_k + u_k) + w^x
    phi_{k+1} = phi_k + u_k + w^phi

A distance sensor measures the distance to the closest wall, y = 17 - |x| + v,
with walls at +-17 cm. At the centre both walls are equally far away, so the
sensor cannot tell which side the robot is on: |x| is observable, sign(x) only
through motion. That is what makes the problem dual.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from ..cost import QuadraticCost
from ..system import ReferenceResults, Scenario, System

# Chlebek & Hanebeck, Table I: "phi cost" and safety stops of 50 runs.
PAPER_TABLE_I = ReferenceResults(source="Chlebek & Hanebeck, Table I", runs=50,
                                 costs={"ApproxCLF": 8.47, "DiscreteCLF": 9.39, "LQG": 16.75},
                                 stops={"ApproxCLF": 0, "DiscreteCLF": 0, "LQG": 12}, baseline="ApproxCLF")


def _cost_description(state_weight, input_weight) -> str:
    q = [[float(v) for v in row] for row in state_weight]
    diagonal = all(q[i][j] == 0 for i in range(len(q)) for j in range(len(q)) if i != j)
    weight = f"diag({', '.join(f'{q[i][i]:g}' for i in range(len(q)))})" if diagonal else str(q)
    return (f"the realized cost on the true state: the sum over the executed steps of g(x_k, u_k) = x_k' {weight} x_k "
            f"+ {float(input_weight):g} u_k^2 (total), and that total divided by the number of steps (per step). "
            "In the executed cost a run with a safety stop contributes the steps it executed; the stop-adjusted cost "
            "also charges it g(x_s, 0) at its stop state x_s for each remaining step. The paper does not define its "
            "'average cost', and its values cannot be a 50-step sum of this stage cost (with the paper's constants the "
            "noise-free, known-state optimum from x0 = [5, 0] is already about 13.5), so compare "
            "ratios and orderings, not absolute values.")


def tunnel(*, wall: float = 17.0, crash_limit: float = 12.0, input_bound: float = 0.2,
           process_noise=((0.3, 0.0), (0.0, 0.001)), measurement_noise: float = 0.5,
           initial_mean=(5.0, 0.0), initial_cov=((0.1, 0.0), (0.0, 0.03)),
           state_weight=((0.1, 0.0), (0.0, 1.0)), input_weight: float = 1.0, robot: str = "closed-form",
           sensor_offset=(0.0, 0.0), state_constraints=None, dtype: torch.dtype = torch.float64,
           device=None) -> System:
    """The tunnel walker with every constant as in the paper; any can be overridden.

    Args:
        wall: wall distance from the path centre (cm); walls at +-wall.
        crash_limit: |x| beyond which the run makes a safety stop (cm).
        input_bound: |u| <= input_bound (rad).
        process_noise: C_w [2, 2].  measurement_noise: C_v (a number).
        initial_mean, initial_cov: the initial belief N(x_0, C_0).
        state_weight, input_weight: the quadratic cost x'Qx + u'Ru.
        robot: "closed-form" (h = wall - |x|, centre-based crash limit; the fast default) or
            "urdf" (the packaged six-legged walker through pytorch-kinematics: the sensor's
            distance to the nearest wall, and a safety check on the rotated footprint).
        sensor_offset: with robot="urdf", the sensor mount in the body frame (cm).
        state_constraints: the half-spaces A x <= b the chance-constrained planners keep (``System``); None:
            |x| <= crash_limit, two half-spaces, which are then also the safety stop of the closed-form robot
            (with other constraints the stop stays |x| > crash_limit).
    """
    if not crash_limit < wall:
        raise ValueError(f"tunnel: crash_limit ({crash_limit}) must be smaller than wall ({wall})")
    if robot not in ("closed-form", "urdf"):
        raise ValueError(f"tunnel: robot must be 'closed-form' or 'urdf', got {robot!r}")

    # unbind/squeeze instead of x[..., i]: their backward is one stack/view, not a zero-fill per index
    def dynamics(x: Tensor, u: Tensor, k: int) -> Tensor:
        position, heading = x.unbind(-1)
        heading = heading + u.squeeze(-1)
        return torch.stack([position + torch.sin(heading), heading], dim=-1)

    def measure(x: Tensor, k: int) -> Tensor:
        position, _ = x.unbind(-1)
        return (wall - position.abs()).unsqueeze(-1)

    def crash_check(x: Tensor) -> Tensor:
        return x[..., 0].abs() <= crash_limit

    levels = (-1.0, -0.5, 0.0, 0.5, 1.0)
    scenario = Scenario(
        plotted_state=0, state_label="x (cm)", safety_limits=(-crash_limit, crash_limit), walls=(-wall, wall),
        cost_description=_cost_description(state_weight, input_weight), reference=PAPER_TABLE_I,
        input_set=tuple((input_bound * level,) for level in levels),  # the paper's U_d = {-0.2, -0.1, 0, 0.1, 0.2}
        probe_belief=((1.0, 0.0), (1.0, 0.03)))  # near the centre, where the sensor is least informative
    mean = torch.as_tensor(initial_mean, dtype=dtype, device=device)
    closed_form = System(
        dynamics=dynamics, measure=measure,
        process_noise=process_noise, measurement_noise=measurement_noise,
        input_lower=[-input_bound], input_upper=[input_bound],
        cost=QuadraticCost(state_weight, input_weight, dtype=dtype, device=device),
        initial_mean=mean, initial_cov=initial_cov, name="tunnel", scenario=scenario,
        # by default |x| <= crash_limit as two half-spaces, which then also are the safety stop (no is_safe);
        # other constraints are the planners' set, and the crash stays at |x| > crash_limit
        state_constraints=([[1.0, 0.0], [-1.0, 0.0]], [crash_limit, crash_limit]) if state_constraints is None
        else state_constraints, is_safe=None if state_constraints is None else crash_check,
        symbolic_dynamics=lambda x, u, k, ca: ca.vertcat(x[0] + ca.sin(x[1] + u[0]), x[1] + u[0]))
    if robot == "closed-form":
        return closed_form

    from .kinematics import walker

    body = walker(wall=wall, sensor_offset=sensor_offset, dtype=dtype, device=device)
    # With the sensor at the body centre the URDF measurement equals the closed form (to 1e-8), which is
    # ~40x faster in the planners' hot path: planners and the estimator then use the closed form.
    centred = tuple(float(v) for v in sensor_offset) == (0.0, 0.0)
    urdf_scenario = dataclasses.replace(
        scenario, planning_model=closed_form if centred else None,
        limit_stop_label=f"centre-based stops (|x| > {crash_limit:g} cm)",
        notes=("**Safety stops with the URDF walker** are footprint-based: a run stops when a leg tip of the "
               "rotated body crosses a wall. 'Centre-based stops' counts the runs whose centre passed the "
               f"paper's |x| > {crash_limit:g} cm limit before that; the difference is the runs stopped by rotation.",))
    return closed_form.replace(measure=body.measure, is_safe=body.is_safe, name="tunnel-urdf", scenario=urdf_scenario)
