"""The homotopy of ApproxCLF: f_gamma = gamma f + (1 - gamma) (f0 + A dx + B du) and h_gamma likewise, linearized
along each root's nominal trajectory; gamma = 0 is the linear model, gamma = 1 the exact one."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ...models.system import System
from ..linearize import jacobians_of_steps


@dataclass(frozen=True, eq=False)
class HomotopyModel:
    """f_gamma and h_gamma for one batch of R roots, linearized along their nominal trajectories.

    ``f_gamma = gamma f + (1 - gamma) (f0 + A dx + B du)`` and likewise h. One value per gamma,
    handed to the kernel through ``UKF.with_system(model.system())``; nothing is mutated. Tree
    tensors have the roots as their first dimension, so the per-root linearization of depth d
    broadcasts over every node, branch and sigma point.
    """

    base: System
    """The exact model."""
    terms: dict
    """``linearize_along`` output: x [R, N+1, n], u [R, N, m], f0, A, B, h0, H per depth."""
    start: int
    """The time step k of the roots."""
    gamma: float | Tensor
    """The continuation parameter in [0, 1]; 1 is the exact model. A tensor [R] gives every root its own."""

    def system(self) -> System:
        """The blended model as a System (no re-validation: its functions are tied to these R roots)."""
        return self.base.with_functions(dynamics=self.dynamics, measure=self.measure)

    def _blend(self, exact, linear):
        gamma = self.gamma
        if isinstance(gamma, Tensor):
            e, l = exact(), linear()
            gamma = gamma.reshape(gamma.shape[0], *([1] * (e.ndim - 1)))
            return torch.where(gamma == 0, l, gamma * e + (1.0 - gamma) * l)  # gamma 0: the linear model alone
        if gamma == 1.0:
            return exact()
        if gamma == 0.0:
            return linear()
        return gamma * exact() + (1.0 - gamma) * linear()

    def _term(self, name: str, index: int, like: Tensor) -> Tensor:
        """Per-root term ``terms[name][:, index]`` [R, *event], shaped to broadcast against ``like`` [R, ..., n]."""
        t = self.terms[name][:, index]
        return t.reshape(t.shape[0], *([1] * (like.ndim - 2)), *t.shape[1:])

    def dynamics(self, x: Tensor, u: Tensor, k: int) -> Tensor:
        def linear():  # f0 + A (x - x_nom) + B (u - u_nom) at depth d
            d = k - self.start
            dx = (x - self._term("x", d, x)).unsqueeze(-1)
            du = (u - self._term("u", d, x)).unsqueeze(-1)
            return self._term("f0", d, x) + (self._term("A", d, x) @ dx + self._term("B", d, x) @ du).squeeze(-1)
        return self._blend(lambda: self.base.dynamics(x, u, k), linear)

    def measure(self, x: Tensor, k: int) -> Tensor:
        def linear():  # h0 + H (x - x_nom) for the state after d steps, linearized at nominal index d
            d = k - self.start
            dx = (x - self._term("x", d, x)).unsqueeze(-1)
            return self._term("h0", d - 1, x) + (self._term("H", d - 1, x) @ dx).squeeze(-1)
        return self._blend(lambda: self.base.measure(x, k), linear)


def nominal_rollout(system: System, mean: Tensor, controls: Tensor, start: int) -> Tensor:
    """Noise-free trajectory from mean [R, n] under controls [R, N, m] -> [R, N+1, n]."""
    states = [mean]
    with torch.no_grad():
        for d in range(controls.shape[1]):
            states.append(system.dynamics(states[-1], controls[:, d], start + d))
    return torch.stack(states, dim=1)


def linearize_along(system: System, states: Tensor, controls: Tensor, start: int,
                    measurement: bool = True) -> dict[str, Tensor]:
    """A, B, f0 at (x_d, u_d) and (if ``measurement``) H, h0 at x_{d+1}, d = 0..N-1,
    for states [R, N+1, n] and controls [R, N, m]: the values of ``linearize_dynamics`` and
    ``linearize_measurement`` step by step, from one autograd graph over all N steps (n + p backward passes
    in all instead of n + p per step)."""
    horizon = controls.shape[1]
    with torch.enable_grad():
        xs = [states[:, d].detach().requires_grad_(True) for d in range(horizon)]
        us = [controls[:, d].detach().requires_grad_(True) for d in range(horizon)]
        f = torch.stack([system.dynamics(xs[d], us[d], start + d) for d in range(horizon)], dim=1)
        A, B = jacobians_of_steps(f, xs, us)
        terms = {"f0": f.detach(), "A": A, "B": B}
        if measurement:
            ys = [states[:, d + 1].detach().requires_grad_(True) for d in range(horizon)]
            h = torch.stack([system.measure(ys[d], start + d + 1) for d in range(horizon)], dim=1)
            (H,) = jacobians_of_steps(h, ys)
            terms.update(h0=h.detach(), H=H)
    return {"x": states, "u": controls, **terms}
