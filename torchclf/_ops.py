"""Small tensor ops that choose their formulation for eager PyTorch or for ``torch.compile``.

Eager PyTorch at the sizes of a belief tree is bound by per-op dispatch, so the
UKF writes its sums as matrix products with constant matrices (one BLAS call
each). Under ``torch.compile`` a matrix product stays a separate BLAS call,
while a broadcast product and sum is fused with its neighbours into one loop:
for the 2x2 to 10x10 matrices of a small UKF step the loop is far cheaper.
"""

from __future__ import annotations

import torch
from torch import Tensor

FUSED_MAX_INNER = 32
"""Products with an inner dimension up to this are written as broadcast-and-sum when compiling."""


def matmul(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` (with its broadcasting and 1-D rules); when compiling, as a fused broadcast product and sum."""
    if not torch.compiler.is_compiling() or a.shape[-1] > FUSED_MAX_INNER:
        return a @ b
    if b.ndim == 1:
        return (a * b).sum(-1)
    if a.ndim == 1:
        return (a.unsqueeze(-1) * b).sum(-2)
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
