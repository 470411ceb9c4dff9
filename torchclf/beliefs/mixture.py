"""Gaussian-mixture beliefs: a fixed number K of Gaussian components per belief, with log-weights.

The components are one more batch dimension: ``means [..., K, n]``,
``covs [..., K, n, n]``, ``log_weights [..., K]``. An unused component has
log-weight -inf (weight 0), so shapes stay static and every operation is
batched over runs, tree nodes and components alike. A ``Gaussian`` is the
K = 1 case (``GaussianMixture.from_gaussian``).

Two moment-preserving operations keep a mixture small and expressive:

- ``split``: replace a component by J children along a direction (a
  ``SplitLibrary``; by default three, in the spirit of Huber et al. 2008 and
  DeMars et al. 2013: weights 1/4, 1/2, 1/4 at -1.2, 0, +1.2 standard
  deviations, the variance along the direction shrunk to 0.28 so that mean
  and covariance are exact; ``SplitLibrary.hermite`` places J children at
  Gauss-Hermite nodes, matching the parent's moments up to order 2J - 1);
- ``reduce``: prune components below a relative weight, merge pairs greedily by
  Runnalls' (2007) upper bound on the Kullback-Leibler discrepancy of a
  moment-matched merge, and keep at most K.
"""

from __future__ import annotations

import math
import numbers
import operator
from dataclasses import dataclass

import torch
from torch import Tensor

from .gaussian import Gaussian, cholesky_ex, symmetrize

SPLIT_WEIGHTS = (0.25, 0.5, 0.25)
"""Weights of the three children of a split component."""
SPLIT_OFFSET = 1.2
"""The outer children sit at +-SPLIT_OFFSET standard deviations along the principal axis."""
SPLIT_VARIANCE = 1.0 - 2 * 0.25 * SPLIT_OFFSET**2
"""Variance of each child along the axis, relative to the parent's: 0.28 keeps the covariance exact."""


@dataclass(frozen=True, eq=False)
class GaussianMixture:
    """A batch of Gaussian mixtures sum_i w_i N(mean_i, cov_i).

    Construction checks shapes only (it is on the hot path). Weights are kept
    as log-weights that need not be normalized; ``weights`` normalizes them.
    """

    log_weights: Tensor
    """[..., K] (unnormalized) log-weights; -inf marks an unused component."""
    means: Tensor
    """[..., K, n]"""
    covs: Tensor
    """[..., K, n, n]"""
    valid: Tensor | None = None
    """[...] bool: False marks a mixture whose update broke down."""

    def __post_init__(self) -> None:
        lw, means, covs = self.log_weights, self.means, self.covs
        if lw.ndim < 1 or means.shape[:-1] != lw.shape or covs.shape[:-1] != means.shape \
                or covs.shape[-1] != means.shape[-1]:
            raise ValueError(f"GaussianMixture: log_weights [..., K], means [..., K, n] and covs [..., K, n, n] do not "
                             f"match: {tuple(lw.shape)}, {tuple(means.shape)}, {tuple(covs.shape)}")
        if not (lw.dtype == means.dtype == covs.dtype):
            raise ValueError(f"GaussianMixture: dtypes differ: {lw.dtype}, {means.dtype}, {covs.dtype}")
        valid = self.valid
        if valid is None:
            valid = torch.ones(lw.shape[:-1], dtype=torch.bool, device=lw.device)
        object.__setattr__(self, "valid", valid.expand(lw.shape[:-1]))

    # ------------------------------------------------------------- construction
    @classmethod
    def from_gaussian(cls, belief: Gaussian, components: int = 1) -> "GaussianMixture":
        """The Gaussian [...] as a mixture with ``components`` slots: itself in the first, the others unused."""
        mean, cov = belief.mean.unsqueeze(-2), belief.cov.unsqueeze(-3)
        lw = torch.zeros(*belief.batch_shape, 1, dtype=belief.dtype, device=belief.device)
        mixture = cls(lw, mean, cov, belief.valid)
        return mixture.padded(components)

    def padded(self, components: int) -> "GaussianMixture":
        """The same mixture with ``components`` >= K slots (the new ones unused, copies of the first)."""
        extra = components - self.components
        if extra < 0:
            raise ValueError(f"GaussianMixture.padded: has {self.components} components, asked for {components}")
        if extra == 0:
            return self
        def first(t: Tensor, events: int) -> Tensor:  # the first component, repeated ``extra`` times
            d = t.ndim - 1 - events
            return t.narrow(d, 0, 1).expand(*t.shape[:d], extra, *t.shape[d + 1:])
        lw = torch.cat([self.log_weights, torch.full_like(first(self.log_weights, 0), -math.inf)], -1)
        return GaussianMixture(lw, torch.cat([self.means, first(self.means, 1)], -2),
                               torch.cat([self.covs, first(self.covs, 2)], -3), self.valid)

    # ------------------------------------------------------------------ views
    @property
    def batch_shape(self) -> torch.Size:
        return self.log_weights.shape[:-1]

    @property
    def components(self) -> int:
        return self.log_weights.shape[-1]

    @property
    def dim(self) -> int:
        return self.means.shape[-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def weights(self) -> Tensor:
        """[..., K] normalized weights (0 for unused components)."""
        return torch.softmax(self.log_weights, dim=-1)

    def unsqueeze(self, dim: int) -> "GaussianMixture":
        """Insert a batch dimension of size 1 (``dim`` counts batch dims only)."""
        if dim < 0:
            dim += len(self.batch_shape) + 1
        return GaussianMixture(self.log_weights.unsqueeze(dim), self.means.unsqueeze(dim), self.covs.unsqueeze(dim),
                               self.valid.unsqueeze(dim))

    def reshape(self, *batch_shape: int) -> "GaussianMixture":
        """Reshape the batch dimensions."""
        K, n = self.components, self.dim
        return GaussianMixture(self.log_weights.reshape(*batch_shape, K), self.means.reshape(*batch_shape, K, n),
                               self.covs.reshape(*batch_shape, K, n, n), self.valid.reshape(batch_shape))

    def __getitem__(self, index) -> "GaussianMixture":
        """Index the batch dimensions, e.g. ``mixture[rows]`` or ``mixture[:, 0]`` (as ``Gaussian`` does)."""
        index = index if isinstance(index, tuple) else (index,)
        return GaussianMixture(self.log_weights[index], self.means[index], self.covs[index], self.valid[index])

    def repeat_interleave(self, repeats: int) -> "GaussianMixture":
        """Each element of a batch [B] repeated ``repeats`` times in a row -> [B * repeats]."""
        return GaussianMixture(self.log_weights.repeat_interleave(repeats, 0), self.means.repeat_interleave(repeats, 0),
                               self.covs.repeat_interleave(repeats, 0), self.valid.repeat_interleave(repeats, 0))

    def component_beliefs(self) -> Gaussian:
        """The components as a Gaussian with batch [..., K]."""
        return Gaussian(self.means, self.covs, self.valid.unsqueeze(-1).expand(self.log_weights.shape))

    def moments(self) -> Gaussian:
        """The moment-matched Gaussian [...]: mean sum w_i m_i, covariance sum w_i (P_i + (m_i - m)(m_i - m)')."""
        mean, cov = moment_match(self.weights, self.means, self.covs)
        return Gaussian(mean, cov, self.valid)

    def dominant(self) -> Gaussian:
        """The heaviest component [...] (certainty equivalence on a multimodal belief uses it).

        It is one component, not a whole mode: a mode that the filter carries as several nearby
        components is represented by its heaviest piece (grouping components into hypotheses
        first is not built yet)."""
        index = self.log_weights.argmax(-1, keepdim=True)
        mean = self.means.gather(-2, index[..., None].expand(*index.shape, self.dim)).squeeze(-2)
        cov = self.covs.gather(-3, index[..., None, None].expand(*index.shape, self.dim, self.dim)).squeeze(-3)
        return Gaussian(mean, cov, self.valid)

    def with_unused_filled(self) -> "GaussianMixture":
        """The same mixture with every unused slot (weight 0) holding a copy of the heaviest component, so
        that nothing an unused slot held (NaN, a stale component) can reach a cost, a gradient or a branch."""
        used = torch.isfinite(self.log_weights)
        heaviest = self.dominant()
        means = torch.where(used[..., None], self.means, heaviest.mean.unsqueeze(-2))
        covs = torch.where(used[..., None, None], self.covs, heaviest.cov.unsqueeze(-3))
        log_weights = torch.where(used, self.log_weights, torch.full_like(self.log_weights, -math.inf))
        return GaussianMixture(log_weights, means, covs, self.valid)

    def probability(self, event) -> Tensor:
        """P(event) [...] for an event given as a function of each component, e.g. the normal tail
        ``lambda means, covs: Phi(means[..., 0] / covs[..., 0, 0].sqrt())`` for P(x > 0)."""
        weights = self.weights
        return torch.where(weights > 0, weights * event(self.means, self.covs), torch.zeros_like(weights)).sum(-1)

    def where(self, mask: Tensor, other: "GaussianMixture") -> "GaussianMixture":
        """This mixture where ``mask`` [...] is True, ``other`` elsewhere."""
        return GaussianMixture(torch.where(mask[..., None], self.log_weights, other.log_weights),
                               torch.where(mask[..., None, None], self.means, other.means),
                               torch.where(mask[..., None, None, None], self.covs, other.covs),
                               torch.where(mask, self.valid, other.valid))

    def detach(self) -> "GaussianMixture":
        return GaussianMixture(self.log_weights.detach(), self.means.detach(), self.covs.detach(), self.valid)


def moment_match(weights: Tensor, means: Tensor, covs: Tensor) -> tuple[Tensor, Tensor]:
    """Mean [..., n] and covariance [..., n, n] of the mixture with weights [..., K] (summing to 1).
    Components of weight 0 do not enter, whatever their means and covariances hold."""
    used = weights > 0
    means = torch.where(used[..., None], means, torch.zeros_like(means))
    covs = torch.where(used[..., None, None], covs, torch.zeros_like(covs))
    mean = (weights.unsqueeze(-1) * means).sum(-2)
    offset = torch.where(used[..., None], means - mean.unsqueeze(-2), torch.zeros_like(means))
    spread = offset.unsqueeze(-1) * offset.unsqueeze(-2)
    return mean, symmetrize((weights[..., None, None] * (covs + spread)).sum(-3))


@dataclass(frozen=True)
class SplitLibrary:
    """How a split replaces a component N(m, P) along a unit direction a of its whitened space: children at
    m + offsets_i L a with weights w_i, each with the covariance L (I - (1 - variance) a a') L'.

    Checked at construction: finite values, positive weights, a variance in (0, 1), offsets increasing and
    symmetric about a middle child at 0 with symmetric weights, and the children's mean and covariance equal
    to the parent's (sum w_i offsets_i = 0 and sum w_i offsets_i^2 + variance = 1).
    """

    offsets: tuple[float, ...]
    """Child positions along the axis, in parent standard deviations (odd count, symmetric)."""
    weights: tuple[float, ...]
    """Child weights (sum 1)."""
    variance: float
    """Each child's variance along the axis, relative to the parent's."""

    def __post_init__(self) -> None:
        def real(value) -> bool:
            return isinstance(value, numbers.Real) and not isinstance(value, bool)

        try:
            offsets, weights = tuple(self.offsets), tuple(self.weights)
        except TypeError:
            raise TypeError(f"SplitLibrary: offsets and weights must be sequences of numbers, got "
                            f"{self.offsets!r}, {self.weights!r}") from None
        if not all(real(v) for v in (*offsets, *weights, self.variance)):
            raise TypeError(f"SplitLibrary: offsets, weights and variance must be real numbers, got {offsets!r}, "
                            f"{weights!r}, {self.variance!r}")
        offsets, weights = tuple(float(o) for o in offsets), tuple(float(w) for w in weights)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "variance", float(self.variance))
        n = len(offsets)
        if n < 3 or n % 2 == 0 or len(weights) != n:
            raise ValueError(f"SplitLibrary: an odd number >= 3 of offsets with one weight each, got "
                             f"{n} offsets and {len(weights)} weights")
        values = (*offsets, *weights, self.variance)
        if not all(math.isfinite(v) for v in values) or not 0 < self.variance < 1 or any(w <= 0 for w in weights):
            raise ValueError(f"SplitLibrary: finite values, a variance in (0, 1) and positive weights, got "
                             f"{self.variance!r}, {weights!r}, {offsets!r}")
        if any(b <= a for a, b in zip(offsets, offsets[1:])) or offsets[n // 2] != 0 or any(
                abs(offsets[i] + offsets[-1 - i]) > 1e-12 or abs(weights[i] - weights[-1 - i]) > 1e-12 for i in range(n)):
            raise ValueError(f"SplitLibrary: offsets increasing and symmetric about a middle child at 0, with "
                             f"symmetric weights, got {offsets!r}, {weights!r}")
        mean = sum(w * o for w, o in zip(weights, offsets))
        second = sum(w * o * o for w, o in zip(weights, offsets)) + self.variance
        if not (abs(sum(weights) - 1) <= 1e-12 and abs(mean) <= 1e-12 and abs(second - 1) <= 1e-12):
            raise ValueError(f"SplitLibrary: the children must keep the parent's moments (weights sum "
                             f"{sum(weights)!r}, mean {mean!r}, variance {second!r})")

    @classmethod
    def hermite(cls, children: int, variance: float) -> "SplitLibrary":
        """Children at the Gauss-Hermite nodes of N(0, 1 - variance), with its weights: as the parent is
        N(0, 1 - variance) convolved with N(0, variance), the mixture then matches every moment of the parent
        up to order 2 * children - 1 (the tails: kurtosis 3 from 3 children on), not only mean and covariance."""
        import numpy as np

        try:
            count = operator.index(children) if not isinstance(children, bool) else None
        except TypeError:
            count = None
        if count is None or not 3 <= count <= MAX_SPLIT_CHILDREN or count % 2 == 0:
            raise ValueError(f"SplitLibrary.hermite: children must be an odd integer in 3..{MAX_SPLIT_CHILDREN}, "
                             f"got {children!r}")
        if isinstance(variance, bool) or not isinstance(variance, numbers.Real) \
                or not MIN_SPLIT_VARIANCE <= variance < 1:
            raise ValueError(f"SplitLibrary.hermite: variance must be a number in [{MIN_SPLIT_VARIANCE:g}, 1), "
                             f"got {variance!r}")
        children, variance = count, float(variance)
        nodes, weights = np.polynomial.hermite_e.hermegauss(children)
        weights = weights / weights.sum()
        offsets = math.sqrt(1.0 - variance) * nodes
        offsets = (offsets - offsets[::-1]) / 2  # exactly symmetric
        # the quadrature is exact in exact arithmetic; rescale away its rounding so the moment check holds
        offsets = offsets * math.sqrt((1.0 - variance) / float((weights * offsets**2).sum()))
        return cls(tuple(float(o) for o in offsets), tuple(float(w) for w in weights), variance)


MIN_SPLIT_VARIANCE = 1e-6
"""The smallest relative child variance of ``SplitLibrary.hermite`` (below ~1e-16, 1 - V rounds to 1)."""
MAX_SPLIT_CHILDREN = 99
"""The most children ``SplitLibrary.hermite`` makes (every child is a UKF update and a candidate for merging)."""

THREE_WAY = SplitLibrary((-SPLIT_OFFSET, 0.0, SPLIT_OFFSET), SPLIT_WEIGHTS, SPLIT_VARIANCE)
"""The default library: weights 1/4, 1/2, 1/4 at -1.2, 0, +1.2 standard deviations, variance 0.28."""


def split(mixture: GaussianMixture, selected: Tensor, directions: Tensor | None = None,
          library: SplitLibrary = THREE_WAY) -> GaussianMixture:
    """Split every selected component [..., K] into J = len(library.offsets) children along a direction
    (mean and covariance preserved exactly); an unselected one keeps itself as the middle child and gets
    J - 1 unused siblings.

    ``directions [..., K, n]`` are directions in state space (any length); None means each component's
    principal axis. A component with covariance P = L L' is split along L a, a the unit vector of
    L^-1 direction (``SplitLibrary``; by default children at m +- 1.2 L a sharing L (I - 0.72 a a') L').

    Returns a mixture with J K components, ordered by offset per parent.
    """
    if not isinstance(library, SplitLibrary):
        raise TypeError(f"split: library must be a SplitLibrary (e.g. SplitLibrary.hermite(7, 0.1)), got {library!r}")
    covs = symmetrize(mixture.covs)
    factor, _ = cholesky_ex(covs)
    if directions is None:
        _, eigenvectors = torch.linalg.eigh(covs)
        directions = eigenvectors[..., -1]
    whitened = torch.linalg.solve_triangular(factor, directions.unsqueeze(-1), upper=False).squeeze(-1)
    length = whitened.norm(dim=-1, keepdim=True)
    if not bool((length > 0).all()):  # no direction given (e.g. y does not see the state at a mirror point)
        _, eigenvectors = torch.linalg.eigh(covs)
        principal = torch.linalg.solve_triangular(factor, eigenvectors[..., -1:], upper=False).squeeze(-1)
        whitened = torch.where(length > 1e-12 * length.amax().clamp_min(1e-300), whitened, principal)
        length = whitened.norm(dim=-1, keepdim=True)
    unit = whitened / length.clamp_min(torch.finfo(covs.dtype).tiny)
    axis = (factor @ unit.unsqueeze(-1)).squeeze(-1)          # L a [..., K, n]: one standard deviation along it
    chosen = selected.to(mixture.dtype)
    offsets = torch.tensor(library.offsets, dtype=mixture.dtype, device=mixture.device)
    means = mixture.means.unsqueeze(-2) + chosen[..., None, None] * offsets[:, None] * axis.unsqueeze(-2)  # [..., K, J, n]
    removed = (1.0 - library.variance) * (axis.unsqueeze(-1) * axis.unsqueeze(-2))
    child_cov = mixture.covs - chosen[..., None, None] * removed
    covs = child_cov.unsqueeze(-3).expand(*child_cov.shape[:-2], len(library.offsets), *child_cov.shape[-2:])
    log_split = torch.tensor([math.log(w) for w in library.weights], dtype=mixture.dtype, device=mixture.device)
    middle = len(library.offsets) // 2
    log_keep = torch.tensor([0.0 if j == middle else -math.inf for j in range(len(library.offsets))],
                            dtype=mixture.dtype, device=mixture.device)
    log_children = torch.where(selected.unsqueeze(-1), log_split, log_keep)  # [..., K, J]
    lw = mixture.log_weights.unsqueeze(-1) + log_children
    flat = lambda t, d: t.flatten(d - 1, d)  # noqa: E731  (K, J) -> J K
    return GaussianMixture(flat(lw, -1), flat(means, -2), flat(covs, -3), mixture.valid)


def _component(t: Tensor, index: Tensor, event_dims: int) -> Tensor:
    """t [..., K, *event] at component index [...] -> [..., *event]."""
    shape = (*index.shape, 1, *t.shape[t.ndim - event_dims:])
    picked = t.gather(-1 - event_dims, index.reshape(*index.shape, 1, *([1] * event_dims)).expand(shape))
    return picked.squeeze(-1 - event_dims)


def _log_det(covs: Tensor) -> Tensor:
    factor, _ = cholesky_ex(covs)
    return 2.0 * factor.diagonal(dim1=-2, dim2=-1).clamp_min(torch.finfo(covs.dtype).tiny).log().sum(-1)


def _merge_down(lw: Tensor, means: Tensor, covs: Tensor, components: int) -> tuple[Tensor, Tensor, Tensor]:
    """``reduce``'s step 2 on log-weights [..., M], means [..., M, n], covs [..., M, n, n]: each round merges one
    pair in every mixture that still uses more than ``components`` slots, and computes on those mixtures alone
    (the discrepancy of every pair is most of the work, and most mixtures need few rounds or none)."""
    batch, total, n = lw.shape[:-1], lw.shape[-1], means.shape[-1]
    lw = lw.reshape(-1, total)
    means = means.expand(*batch, total, n).reshape(-1, total, n)
    covs = covs.expand(*batch, total, n, n).reshape(-1, total, n, n)
    rows = (torch.isfinite(lw).sum(-1) > components).nonzero().squeeze(-1)
    for _ in range(total - components):  # a round retires one slot per mixture (bounded even where costs are NaN)
        if not rows.numel():
            break
        merged_lw, merged_means, merged_covs = _merge_one_pair(lw[rows], means[rows], covs[rows], rows, lw.shape[0])
        lw = lw.index_copy(0, rows, merged_lw)
        means = means.index_copy(0, rows, merged_means)
        covs = covs.index_copy(0, rows, merged_covs)
        rows = rows[torch.isfinite(merged_lw).sum(-1) > components]
    return lw.reshape(*batch, total), means.reshape(*batch, total, n), covs.reshape(*batch, total, n, n)


def _at_their_places(function, rows: Tensor, size: int, *values: Tensor) -> Tensor:
    """``function(*values)`` for values [R] of the rows ``rows`` [R] of ``size`` mixtures, evaluated with each
    value at its row's place in a [size] vector. torch's vectorized sigmoid and logaddexp round differently in
    a vector's tail than in its body, so a mixture's merge must not depend on which others are merged with it:
    this gives the bits of evaluating all ``size`` rows at once."""
    placed = [torch.zeros(size, dtype=value.dtype, device=value.device).index_copy(0, rows, value) for value in values]
    return function(*placed)[rows]


def _merge_one_pair(lw: Tensor, means: Tensor, covs: Tensor, rows: Tensor, size: int) -> tuple[Tensor, Tensor, Tensor]:
    """Merge the pair of least Runnalls discrepancy in each of R mixtures (log-weights [R, M], means [R, M, n],
    covs [R, M, n, n]), rows ``rows`` [R] of ``size`` mixtures: the pair's moments go to its first slot, the
    second slot's weight to zero."""
    total = lw.shape[-1]
    alive = torch.isfinite(lw)
    w = torch.softmax(lw, -1)
    # the discrepancies only among the A slots in use (A the most any of the R mixtures uses), kept in slot order
    # so that the first least pair is the same; a mixture that uses fewer is padded with unused slots
    used = int(alive.sum(-1).max())
    live = torch.argsort((~alive).to(torch.int8), dim=-1, stable=True)[:, :used]   # [R, A]
    w_live, alive_live = w.gather(-1, live), alive.gather(-1, live)
    means_live = means.gather(-2, live[..., None].expand(*live.shape, means.shape[-1]))
    covs_live = covs.gather(-3, live[..., None, None].expand(*live.shape, *covs.shape[-2:]))
    wi, wj = w_live.unsqueeze(-1), w_live.unsqueeze(-2)                    # [R, A, 1], [R, 1, A]
    pair = (wi + wj).clamp_min(torch.finfo(w.dtype).tiny)
    mi, mj = means_live.unsqueeze(-2), means_live.unsqueeze(-3)            # [R, A, 1, n], [R, 1, A, n]
    # the moment-matched covariance of every pair (for its log-determinant)
    merged_mean = (wi[..., None] * mi + wj[..., None] * mj) / pair[..., None]
    di, dj = mi - merged_mean, mj - merged_mean
    outer = lambda d: d.unsqueeze(-1) * d.unsqueeze(-2)  # noqa: E731
    merged_cov = (wi[..., None, None] * (covs_live.unsqueeze(-3) + outer(di))
                  + wj[..., None, None] * (covs_live.unsqueeze(-4) + outer(dj))) / pair[..., None, None]
    log_det = _log_det(covs_live)
    cost = 0.5 * (pair * _log_det(symmetrize(merged_cov)) - wi * log_det.unsqueeze(-1) - wj * log_det.unsqueeze(-2))
    usable = alive_live.unsqueeze(-1) & alive_live.unsqueeze(-2) & ~torch.eye(used, dtype=torch.bool, device=lw.device)
    # a usable pair whose discrepancy overflows still comes before every unusable one, so that a merge never
    # pairs a slot with itself (which would drop its weight)
    cost = torch.where(usable, cost.clamp_max(torch.finfo(cost.dtype).max), torch.full_like(cost, math.inf))
    best = cost.flatten(-2).argmin(-1)                                     # [R]
    i, j = live.gather(-1, (best // used)[:, None])[:, 0], live.gather(-1, (best % used)[:, None])[:, 0]
    lw_i, lw_j = _component(lw, i, 0), _component(lw, j, 0)
    # w_i / (w_i + w_j) from log-weights: no underflow for tiny weights
    share_i = _at_their_places(torch.sigmoid, rows, size, lw_i - lw_j)
    new_mean, new_cov = moment_match(
        torch.stack([share_i, 1.0 - share_i], -1),
        torch.stack([_component(means, i, 1), _component(means, j, 1)], -2),
        torch.stack([_component(covs, i, 2), _component(covs, j, 2)], -3))
    slot = torch.arange(total, device=lw.device)
    at_i, at_j = slot == i.unsqueeze(-1), slot == j.unsqueeze(-1)
    log_pair = _at_their_places(torch.logaddexp, rows, size, lw_i, lw_j)
    lw = torch.where(at_j, torch.full_like(lw, -math.inf), torch.where(at_i, log_pair.unsqueeze(-1), lw))
    means = torch.where(at_i.unsqueeze(-1), new_mean.unsqueeze(-2), means)
    covs = torch.where(at_i[..., None, None], new_cov.unsqueeze(-3), covs)
    return lw, means, covs


def reduce(mixture: GaussianMixture, components: int, prune: float = 1e-4) -> GaussianMixture:
    """At most ``components`` components, preserving the mixture's mean and covariance:

    1. prune components whose weight is below ``prune`` times the largest (their weight is
       renormalized onto the others by the softmax; this is the only step that changes the moments);
    2. while more than ``components`` are in use, merge the pair with the smallest Runnalls
       discrepancy B(i, j) = [(w_i + w_j) log det P_ij - w_i log det P_i - w_j log det P_j] / 2,
       P_ij the moment-matched covariance of the pair (one merge per round, for every mixture that still
       has too many; the others are not computed on);
    3. keep the ``components`` heaviest slots, in descending weight.

    With ``prune=0`` the moments are preserved exactly.
    """
    if isinstance(components, bool) or not isinstance(components, int) or components < 1:
        raise ValueError(f"reduce: components must be an integer >= 1, got {components!r}")
    lw = mixture.log_weights
    if prune > 0:
        lw = torch.where(lw >= lw.amax(-1, keepdim=True) + math.log(prune), lw, torch.full_like(lw, -math.inf))
    means, covs = mixture.means, mixture.covs
    if lw.shape[-1] > components:
        lw, means, covs = _merge_down(lw, means, covs, components)
    order = lw.argsort(-1, descending=True)[..., :components]
    keep_lw = lw.gather(-1, order)
    keep_means = means.gather(-2, order[..., None].expand(*order.shape, means.shape[-1]))
    keep_covs = covs.gather(-3, order[..., None, None].expand(*order.shape, *covs.shape[-2:]))
    return GaussianMixture(keep_lw, keep_means, keep_covs, mixture.valid)
