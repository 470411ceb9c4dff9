"""Cost functions g_k(x, u) and g_N(x).

A cost is used in two ways: pointwise on states (the simulator's realized
cost) and in expectation under a Gaussian belief (the planners). A cost that
knows its expectation in closed form returns it from ``expected_stage`` /
``expected_terminal``; otherwise those return ``None`` and the UKF integrates
``stage`` / ``terminal`` with sigma points (``UKF.expected_stage_cost``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._ops import matmul
from .._validate import as_tensor, check_psd, check_shape, check_finite


class Cost:
    """Interface of a stage cost g_k(x, u) and a terminal cost g_N(x)."""

    def stage(self, x: Tensor, u: Tensor, k: int) -> Tensor:
        """x: [..., n] state, u: [..., m] input -> [...] cost."""
        raise NotImplementedError

    def terminal(self, x: Tensor) -> Tensor:
        """x: [..., n] state -> [...] cost."""
        raise NotImplementedError

    def expected_stage(self, mean: Tensor, cov: Tensor, u: Tensor, k: int) -> Tensor | None:
        """Closed-form E{g_k(x, u)} for x ~ N(mean [..., n], cov [..., n, n]), or None."""
        return None

    def expected_terminal(self, mean: Tensor, cov: Tensor) -> Tensor | None:
        """Closed-form E{g_N(x)}, or None to integrate with sigma points."""
        return None

    def check_dimensions(self, state_dim: int, input_dim: int) -> None:
        """Raise ValueError if the cost does not fit an n-state, m-input system."""

    def to(self, dtype: torch.dtype | None = None, device=None) -> "Cost":
        """A copy whose tensors have ``dtype``/``device`` (user costs: themselves)."""
        return self


def _quadratic_form(d: Tensor, weight: Tensor) -> Tensor:
    """d' W d for d: [..., n] -> [...].

    The reduction is a matrix-vector product: eager torch is slow at
    ``.sum(-1)`` over a tiny trailing dimension of a large batch.
    """
    return matmul(matmul(d, weight) * d, weight.new_ones(weight.shape[-1]))


def _trace_product(weight: Tensor, cov: Tensor) -> Tensor:
    """tr(W P) for symmetric W [n, n] and P [..., n, n] -> [...]."""
    return matmul(cov.flatten(-2), weight.flatten())


class QuadraticCost(Cost):
    """g_k = (x-t)'Q(x-t) + u'Ru and g_N = (x-t)'Q_N(x-t).

    Args:
        state_weight: Q [n, n], symmetric positive semidefinite.
        input_weight: R [m, m] (a number for m = 1), symmetric PSD.
        terminal_weight: Q_N [n, n]; None uses Q (the paper's g_N = g without input).
        target: t [n]; None means the origin.
    """

    def __init__(self, state_weight, input_weight, terminal_weight=None, target=None,
                 dtype: torch.dtype = torch.float64, device=None):
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"QuadraticCost: dtype {dtype} is not supported; use float32 or float64")
        Q = as_tensor(state_weight, "QuadraticCost.state_weight", dtype, device)
        R = as_tensor(input_weight, "QuadraticCost.input_weight", dtype, device)
        if R.ndim == 0:
            R = R.reshape(1, 1)
        if Q.ndim != 2:
            raise ValueError(f"QuadraticCost.state_weight: expected shape [n, n], got {tuple(Q.shape)}")
        if R.ndim != 2:
            raise ValueError(f"QuadraticCost.input_weight: expected shape [m, m], got {tuple(R.shape)}")
        n = Q.shape[-1]
        QN = Q if terminal_weight is None else as_tensor(terminal_weight, "QuadraticCost.terminal_weight", dtype, device)
        t = torch.zeros(n, dtype=dtype, device=device) if target is None else as_tensor(
            target, "QuadraticCost.target", dtype, device)
        check_psd(Q, "QuadraticCost.state_weight")
        check_psd(R, "QuadraticCost.input_weight")
        check_shape(QN, (n, n), "QuadraticCost.terminal_weight")
        check_psd(QN, "QuadraticCost.terminal_weight")
        check_shape(t, (n,), "QuadraticCost.target")
        check_finite(t, "QuadraticCost.target")
        self.state_weight, self.input_weight, self.terminal_weight, self.target = Q, R, QN, t
        self._zero_target = not bool(t.any())  # skip a subtraction per call in the hot path

    def _offset(self, x: Tensor) -> Tensor:
        return x if self._zero_target else x - self.target

    def stage(self, x: Tensor, u: Tensor, k: int) -> Tensor:
        return _quadratic_form(self._offset(x), self.state_weight) + _quadratic_form(u, self.input_weight)

    def terminal(self, x: Tensor) -> Tensor:
        return _quadratic_form(self._offset(x), self.terminal_weight)

    def expected_stage(self, mean: Tensor, cov: Tensor, u: Tensor, k: int) -> Tensor:
        # E{(x-t)'Q(x-t)} = (m-t)'Q(m-t) + tr(QP); Q symmetric, so tr(QP) = sum(Q * P).
        return self.stage(mean, u, k) + _trace_product(self.state_weight, cov)

    def expected_terminal(self, mean: Tensor, cov: Tensor) -> Tensor:
        return self.terminal(mean) + _trace_product(self.terminal_weight, cov)

    def check_dimensions(self, state_dim: int, input_dim: int) -> None:
        if self.state_weight.shape[-1] != state_dim:
            raise ValueError(f"QuadraticCost.state_weight: is {tuple(self.state_weight.shape)} "
                             f"but the system has {state_dim} states")
        if self.input_weight.shape[-1] != input_dim:
            raise ValueError(f"QuadraticCost.input_weight: is {tuple(self.input_weight.shape)} "
                             f"but the system has {input_dim} inputs")

    def to(self, dtype=None, device=None) -> "QuadraticCost":
        dtype = dtype or self.state_weight.dtype
        return QuadraticCost(self.state_weight, self.input_weight, self.terminal_weight, self.target,
                             dtype=dtype, device=device)
