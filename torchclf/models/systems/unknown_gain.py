"""The integrator with unknown gain: the classic dual-control problem.

    x_{k+1} = x_k + b_k u_k + w^x        (position, to be regulated to 0)
    b_{k+1} = b_k + w^b                  (the input gain, unknown, a random walk)
    y_k     = x_k + v_k

Only the product b u moves x, so the gain is learnt only by acting: a large
|u| makes x_{k+1} - x_k informative about b. Astrom & Helmersson (1986) and
Bar-Shalom & Tse (1974) use it to show the three behaviours of stochastic
control: certainty equivalence (u = -x / b_hat) bursts when the estimate of b
nears 0; a cautious controller (u = -b_hat x / (b_hat^2 + P_b)) "turns off"
there and stops learning; a dual controller probes to keep b identifiable.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..cost import QuadraticCost
from ..system import Scenario, System


def unknown_gain(*, gain: float = 0.5, gain_variance: float = 0.25, gain_drift: float = 0.01,
                 position: float = 2.0, position_variance: float = 0.5, process_noise: float = 0.05,
                 measurement_noise: float = 0.1, input_bound: float = 2.0, position_weight: float = 1.0,
                 input_weight: float = 0.1, limit: float = 10.0, state_constraints=None,
                 dtype: torch.dtype = torch.float64,
                 device=None) -> System:
    """The integrator with unknown, drifting gain. State [x, b], input [u], measurement [y = x + v].

    Args:
        gain, gain_variance: the prior of b (mean, variance).
        gain_drift: the variance of b's random walk per step.
        position, position_variance: the prior of x.
        process_noise: the variance of w^x.  measurement_noise: the variance of v.
        input_bound: |u| <= input_bound.
        position_weight, input_weight: the cost q x^2 + r u^2 (b is not penalized).
        limit: |x| beyond which a run makes a safety stop (the loop is lost).
        state_constraints: the half-spaces A x <= b (``System``); None: |x| <= limit, also the safety stop (other
            constraints keep |x| > limit as the stop).
    """
    if not limit > 0 or not input_bound > 0:
        raise ValueError(f"unknown_gain: limit and input_bound must be > 0, got {limit}, {input_bound}")

    def dynamics(x: Tensor, u: Tensor, k: int) -> Tensor:
        position_, gain_ = x.unbind(-1)
        moved = position_ + gain_ * u.squeeze(-1)  # broadcasts x against u
        return torch.stack([moved, gain_.expand_as(moved)], dim=-1)

    def measure(x: Tensor, k: int) -> Tensor:
        return x[..., :1]

    scenario = Scenario(
        plotted_state=0, state_label="x", safety_limits=(-limit, limit),
        cost_description=(f"the realized cost on the true state: the sum over the executed steps of "
                          f"{position_weight:g} x_k^2 + {input_weight:g} u_k^2 (the gain b is not penalized). A run "
                          f"whose |x| exceeds {limit:g} is stopped (the loop is lost); in the executed cost it "
                          "contributes the steps it executed, in the stop-adjusted cost also the stage cost at its stop "
                          "state with zero input for each remaining step."),
        probe_belief=((position, gain), (position_variance, gain_variance)))
    return System(
        dynamics=dynamics, measure=measure,
        process_noise=[[process_noise, 0.0], [0.0, gain_drift]], measurement_noise=measurement_noise,
        input_lower=[-input_bound], input_upper=[input_bound],
        cost=QuadraticCost([[position_weight, 0.0], [0.0, 0.0]], input_weight, dtype=dtype, device=device),
        initial_mean=torch.tensor([position, gain], dtype=dtype, device=device),
        initial_cov=[[position_variance, 0.0], [0.0, gain_variance]], name="unknown_gain",
        state_constraints=([[1.0, 0.0], [-1.0, 0.0]], [limit, limit]) if state_constraints is None
        else state_constraints,  # |x| <= limit, also the safety stop; other constraints keep that stop
        is_safe=None if state_constraints is None else (lambda x: x[..., 0].abs() <= limit),
        scenario=scenario, symbolic_dynamics=lambda x, u, k, ca: ca.vertcat(x[0] + x[1] * u[0], x[1]))
