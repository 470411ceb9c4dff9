"""The multi-start candidates of ApproxCLF: the successive-linearization LQG start, the warm start, its mirror
and two probes; and the mapping between a control per depth (a sequence) and a control per tree node."""

from __future__ import annotations

import torch
from torch import Tensor

from ...models.system import System
from ...tree.kernel import tree_nodes
from ..linearize import riccati_gains
from ..lqg import require_quadratic_cost
from .homotopy import linearize_along, nominal_rollout
from .settings import CANDIDATE_KINDS


def successive_lqg(system: System, mean: Tensor, controls: Tensor, start: int, passes: int) -> Tensor:
    """The initial solution: linearize along the nominal, LQR gains, closed-loop re-roll; ``passes`` times.

    mean: [B, n], controls: [B, N, m] (the first nominal) -> LQG input sequence [B, N, m].
    """
    cost = require_quadratic_cost(system, "ApproxCLF")
    for _ in range(passes):
        states = nominal_rollout(system, mean, controls, start)
        terms = linearize_along(system, states, controls, start, measurement=False)
        gains, _ = riccati_gains(terms["A"], terms["B"], cost.state_weight, cost.input_weight, cost.terminal_weight)
        x, inputs = mean, []
        with torch.no_grad():
            for d in range(controls.shape[1]):
                u = system.clip_input(-(gains[:, d] @ (x - cost.target).unsqueeze(-1)).squeeze(-1))
                inputs.append(u)
                x = system.dynamics(x, u, start + d)
        controls = torch.stack(inputs, dim=1)
    return controls


def sequence_to_tree(sequence: Tensor, branches) -> Tensor:
    """[R, N, m] -> per-node controls [R, T, m]: every node at depth d gets u_d (``branches``: L, or L per depth)."""
    sizes = tree_nodes(sequence.shape[1], branches)[:-1]
    return torch.cat([sequence[:, d:d + 1].expand(-1, size, -1) for d, size in enumerate(sizes)], dim=1)


def tree_to_sequence(controls: Tensor, horizon: int, branches) -> Tensor:
    """Per-node controls [R, T, m] -> [R, N, m], the mean control of each depth (the warm start)."""
    if controls.shape[1] == horizon:
        return controls
    parts = controls.split(tree_nodes(horizon, branches)[:-1], dim=1)
    return torch.stack([part.mean(1) for part in parts], dim=1)


def candidate_sequences(system: System, mean: Tensor, k: int, horizon: int, count: int, passes: int,
                        warm: Tensor | None) -> Tensor:
    """Candidate sequences [B, count, N, m] from the means [B, n] at step k, in the order of ``CANDIDATE_KINDS``:
    the LQG start (linearized along ``warm`` [B, N, m], the previous solution shifted, else along zero inputs),
    the warm start (the LQG start without one), its mirror -u, and +-half the input range."""
    batch, m = mean.shape[0], system.input_dim
    zeros = system.clip_input(torch.zeros(batch, horizon, m, dtype=mean.dtype, device=mean.device))
    warm = warm if warm is not None and warm.shape[0] == batch else None
    lqg = successive_lqg(system, mean, zeros if warm is None else warm, k, passes)
    warm = lqg if warm is None else warm
    half_range = 0.5 * (system.input_upper - system.input_lower).nan_to_num(posinf=1.0)
    kinds = {"lqg": lqg, "warm": warm, "mirrored": system.clip_input(-warm),
             "probe+": system.clip_input(zeros + half_range), "probe-": system.clip_input(zeros - half_range)}
    return torch.stack([kinds[name] for name in CANDIDATE_KINDS[:count]], dim=1)
