"""Batched Gaussian beliefs and a Cholesky factorisation that never returns NaN."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .._validate import check_finite, check_spd

# Relative jitter tried, in order, when a Cholesky factorisation fails. It is
# bounded: a covariance that needs more than the last value is reported, not fixed.
JITTER = (1e-10, 1e-8, 1e-6)


def symmetrize(matrix: Tensor) -> Tensor:
    """(A + A') / 2 for [..., n, n]."""
    return 0.5 * (matrix + matrix.mT)


# Up to this size the factorisation is unrolled into elementwise tensor ops:
# batched LAPACK calls on thousands of 2x2 matrices cost far more per matrix,
# and so does their backward (triangular solves).
UNROLLED_MAX_DIM = 4


def cholesky_ex(matrix: Tensor) -> tuple[Tensor, Tensor]:
    """Cholesky factor [..., n, n] of a symmetric ``matrix`` and a success mask [...].

    Like ``torch.linalg.cholesky_ex`` (failed entries hold garbage), but
    elementwise, and therefore much faster on large batches of small matrices.
    """
    n = matrix.shape[-1]
    if n > UNROLLED_MAX_DIM:
        factor, info = torch.linalg.cholesky_ex(matrix)
        return factor, info == 0
    tiny = torch.finfo(matrix.dtype).tiny
    if n == 1:  # a scalar variance (e.g. the innovation of a 1-D sensor)
        return matrix.clamp_min(tiny).sqrt(), matrix[..., 0, 0] > 0
    entries = matrix.flatten(-2).unbind(-1)  # entries[i*n + j] = A[i, j]; only i >= j is read
    factor: dict[tuple[int, int], Tensor] = {}
    ok = None
    for j in range(n):
        pivot = entries[j * n + j]
        for k in range(j):
            pivot = pivot - factor[j, k] ** 2
        ok = pivot > 0 if ok is None else ok & (pivot > 0)
        factor[j, j] = pivot.clamp_min(tiny).sqrt()
        for i in range(j + 1, n):
            entry = entries[i * n + j]
            for k in range(j):
                entry = entry - factor[i, k] * factor[j, k]
            factor[i, j] = entry / factor[j, j]
    zero = torch.zeros_like(factor[0, 0])
    flat = torch.stack([factor.get((i, j), zero) for i in range(n) for j in range(n)], dim=-1)
    return flat.unflatten(-1, (n, n)), ok


def solve_lower(factor: Tensor, vector: Tensor) -> Tensor:
    """L^-1 v [..., n] for a lower triangular ``factor`` L [..., n, n] with a nonzero diagonal and v [..., n]:
    ``torch.linalg.solve_triangular`` up to rounding, by forward substitution in elementwise ops up to
    ``UNROLLED_MAX_DIM`` (on large batches of small systems, e.g. a particle filter's likelihoods, LAPACK's
    per-matrix calls cost far more)."""
    n = factor.shape[-1]
    if n > UNROLLED_MAX_DIM:
        return torch.linalg.solve_triangular(factor, vector.unsqueeze(-1), upper=False).squeeze(-1)
    rows = factor.flatten(-2).unbind(-1)  # rows[i*n + j] = L[i, j]
    values = vector.unbind(-1)
    solved: list[Tensor] = []
    for i in range(n):
        entry = values[i]
        for j in range(i):
            entry = entry - rows[i * n + j] * solved[j]
        solved.append(entry / rows[i * n + i])
    return torch.stack(solved, -1)


def robust_cholesky(cov: Tensor) -> tuple[Tensor, Tensor]:
    """Lower Cholesky factor of ``cov`` [..., n, n], read from its lower triangle.

    Reading one triangle is what symmetrising (A + A')/2 would achieve, up to
    rounding, without the extra ops on the hot path.

    Where the factorisation fails, jitter ``eps * mean(diag)`` (eps from ``JITTER``,
    the smallest that works) is added to the symmetrised matrix. Matrices that still
    fail get the square root of their clamped diagonal as a finite stand-in.

    The repair is branch-free (``torch.where`` over the batch, the failure a tensor), so
    the function has no host synchronisation when it is compiled or runs on a GPU. Eager
    on the CPU, where one check costs less than the repair's ops, a batch that factors
    everywhere skips the repair; the values are the same either way.

    Returns:
        factor: [..., n, n] lower triangular, always finite for finite input.
        ok: [...] bool, False where the matrix was not positive definite even
            with the largest jitter.
    """
    factor, ok = cholesky_ex(cov)
    if cov.device.type == "cpu" and not torch.compiler.is_compiling() and bool(ok.all()):
        return factor, ok  # eager CPU fast path: one cheap host check instead of the repair's ops
    return _repaired_cholesky(cov, factor, ok)


def _repaired_cholesky(cov: Tensor, factor: Tensor, ok: Tensor) -> tuple[Tensor, Tensor]:
    """``robust_cholesky``'s repair, branch-free: the factor [..., n, n] of ``cov`` where ``ok`` [...] (its first
    factorisation ``factor`` succeeded), else of the symmetrised matrix plus the smallest working jitter, else of
    its clamped diagonal."""
    sym = symmetrize(cov)
    n = cov.shape[-1]
    tiny = torch.finfo(cov.dtype).tiny
    eye = torch.eye(n, dtype=cov.dtype, device=cov.device)
    scale = sym.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(tiny)
    stand_in = torch.diag_embed(sym.diagonal(dim1=-2, dim2=-1).clamp_min(tiny))
    # the smallest jitter that works wins: try them from the largest down, each overwriting the last
    target, fixed = stand_in, torch.zeros_like(ok)
    for eps in reversed(JITTER):
        trial = sym + (eps * scale)[..., None, None] * eye
        works = cholesky_ex(trial)[1]
        target, fixed = torch.where(works[..., None, None], trial, target), fixed | works
    # factor once more from matrices that are all positive definite, so that neither the values nor the
    # gradients of the failed entries are NaN (the first factor's failed entries hold garbage, and selecting
    # from it by torch.where would still send gradients through them); where ``ok``, this is that factor again
    repaired, _ = cholesky_ex(torch.where(ok[..., None, None], cov, target))
    if torch.compiler.is_compiling():
        # The same values from the first factor. With torch 2.13, inductor computed wrong gradients for the
        # refactored form on mixture trees (tests/test_compiled.py); this form compiles right, but where a
        # factorisation failed its gradient can be NaN (0 x the garbage of the failed factor), which marks the
        # row invalid in the planners.
        return torch.where(ok[..., None, None], factor, repaired), ok | fixed
    return repaired, ok | fixed


@dataclass(frozen=True, eq=False)
class Gaussian:
    """A batch of Gaussian beliefs N(mean, cov).

    Construction checks shapes only (it is on the hot path); call ``check()``
    to also verify finiteness and positive definiteness of user input.
    """

    mean: Tensor
    """[..., n]"""
    cov: Tensor
    """[..., n, n]"""
    valid: Tensor | None = None
    """[...] bool: False marks a branch whose covariance lost positive definiteness."""

    def __post_init__(self) -> None:
        mean, cov = self.mean, self.cov
        if not isinstance(mean, Tensor) or not isinstance(cov, Tensor):
            raise ValueError("Gaussian: mean and cov must be tensors")
        if mean.ndim < 1 or cov.shape[-2:] != (mean.shape[-1], mean.shape[-1]):
            raise ValueError(f"Gaussian: mean [..., n] and cov [..., n, n] do not match: "
                             f"{tuple(mean.shape)} vs {tuple(cov.shape)}")
        if mean.dtype != cov.dtype or mean.device != cov.device:
            raise ValueError(f"Gaussian: mean and cov differ in dtype/device: "
                             f"{mean.dtype}/{mean.device} vs {cov.dtype}/{cov.device}")
        batch = mean.shape[:-1]
        if cov.shape[:-2] != batch:  # torch.broadcast_shapes is slow; only call it when needed
            batch = torch.broadcast_shapes(batch, cov.shape[:-2])
        if mean.shape[:-1] != batch:
            object.__setattr__(self, "mean", mean.expand(*batch, mean.shape[-1]))
        if cov.shape[:-2] != batch:
            object.__setattr__(self, "cov", cov.expand(*batch, *cov.shape[-2:]))
        valid = self.valid
        if valid is None:
            valid = torch.ones(batch, dtype=torch.bool, device=mean.device)
        elif valid.shape != batch:
            valid = valid.expand(batch)
        object.__setattr__(self, "valid", valid)

    @property
    def batch_shape(self) -> torch.Size:
        return self.mean.shape[:-1]

    @property
    def dim(self) -> int:
        return self.mean.shape[-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.mean.dtype

    @property
    def device(self) -> torch.device:
        return self.mean.device

    def check(self, name: str = "Gaussian") -> "Gaussian":
        """Raise ValueError unless mean is finite and every cov is symmetric positive definite."""
        check_finite(self.mean, f"{name}.mean")
        check_spd(self.cov, f"{name}.cov")
        return self

    def cholesky(self) -> tuple[Tensor, Tensor]:
        """``robust_cholesky(cov)``: factor [..., n, n] and ok mask [...]."""
        return robust_cholesky(self.cov)

    def unsqueeze(self, dim: int) -> "Gaussian":
        """Insert a batch dimension of size 1 (``dim`` counts batch dims only)."""
        if dim < 0:
            dim += len(self.batch_shape) + 1
        return Gaussian(self.mean.unsqueeze(dim), self.cov.unsqueeze(dim), self.valid.unsqueeze(dim))

    def reshape(self, *batch_shape: int) -> "Gaussian":
        """Reshape the batch dimensions."""
        n = self.dim
        return Gaussian(self.mean.reshape(*batch_shape, n), self.cov.reshape(*batch_shape, n, n),
                        self.valid.reshape(batch_shape))

    def repeat_interleave(self, repeats: int) -> "Gaussian":
        """Each element of a batch [B] repeated ``repeats`` times in a row -> [B * repeats]."""
        return Gaussian(self.mean.repeat_interleave(repeats, 0), self.cov.repeat_interleave(repeats, 0),
                        self.valid.repeat_interleave(repeats, 0))

    def __getitem__(self, index) -> "Gaussian":
        """Index the batch dimensions, e.g. ``belief[2]`` or ``belief[:, 0]``."""
        index = index if isinstance(index, tuple) else (index,)
        return Gaussian(self.mean[index], self.cov[index], self.valid[index])

    def to(self, dtype: torch.dtype | None = None, device=None) -> "Gaussian":
        return Gaussian(self.mean.to(dtype=dtype, device=device), self.cov.to(dtype=dtype, device=device),
                        self.valid.to(device=device))

    def detach(self) -> "Gaussian":
        return Gaussian(self.mean.detach(), self.cov.detach(), self.valid)

    def where(self, mask: Tensor, other: "Gaussian") -> "Gaussian":
        """This belief where ``mask`` [...] is True, ``other`` elsewhere."""
        return Gaussian(torch.where(mask[..., None], self.mean, other.mean),
                        torch.where(mask[..., None, None], self.cov, other.cov),
                        torch.where(mask, self.valid, other.valid))
