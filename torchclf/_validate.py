"""Input validation shared by the model classes.

Every check raises ``ValueError`` with a message that names the offending
field, so a user sees *what* is wrong before anything runs.
"""

from __future__ import annotations

import torch
from torch import Tensor


def as_tensor(value, name: str, dtype: torch.dtype, device=None) -> Tensor:
    """Convert ``value`` to a floating tensor of ``dtype``, naming it on failure."""
    try:
        tensor = torch.as_tensor(value, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ValueError(f"{name}: cannot convert {type(value).__name__} to a tensor ({error})") from None
    return tensor


def check_shape(tensor: Tensor, shape: tuple[int, ...], name: str) -> None:
    if tuple(tensor.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(tensor.shape)}")


def check_finite(tensor: Tensor, name: str, allow_inf: bool = False) -> None:
    if torch.isnan(tensor).any():
        raise ValueError(f"{name}: contains NaN")
    if not allow_inf and torch.isinf(tensor).any():
        raise ValueError(f"{name}: contains inf")


def _check_symmetric(matrix: Tensor, name: str) -> None:
    if matrix.shape[-1] != matrix.shape[-2]:
        raise ValueError(f"{name}: expected a square matrix [..., n, n], got shape {tuple(matrix.shape)}")
    scale = matrix.abs().amax().clamp_min(1.0)
    if (matrix - matrix.mT).abs().amax() > 1e-9 * scale:
        raise ValueError(f"{name}: covariance/weight matrix is not symmetric")


def check_spd(matrix: Tensor, name: str) -> None:
    """Finite, symmetric and positive definite (Cholesky succeeds everywhere)."""
    check_finite(matrix, name)
    _check_symmetric(matrix, name)
    _, info = torch.linalg.cholesky_ex(matrix)
    if (info != 0).any():
        raise ValueError(f"{name}: matrix is not positive definite")


def check_psd(matrix: Tensor, name: str) -> None:
    """Finite, symmetric and positive semidefinite (for cost weights)."""
    check_finite(matrix, name)
    _check_symmetric(matrix, name)
    smallest = torch.linalg.eigvalsh(matrix).amin()
    if smallest < -1e-12 * matrix.abs().amax().clamp_min(1.0):
        raise ValueError(f"{name}: matrix is not positive semidefinite (smallest eigenvalue {smallest.item():.3g})")


def available_memory(device=None) -> int | None:
    """Bytes of memory available now on ``device``: free GPU memory for CUDA, else the host's
    MemAvailable (Linux /proc/meminfo); None if unknown."""
    if device is not None and torch.device(device).type == "cuda":
        return torch.cuda.mem_get_info(torch.device(device))[0]
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None
