"""The belief tree a plan anticipated, as data: ``PlanTree``, one robot's tree node by node.

``plan_trees`` reads it off a rolled-out ``BeliefTree`` (the planner's chosen controls evaluated once more, without
a gradient): for each root it follows the chosen control of every node (with an enumerated input set, the minimizing
one, as the tree search decides) and keeps, per node, where it sits in the tree, the anticipated measurement and its
weight, the belief, the control, the costs and P(violation). The representative measurements are not part of a
``BeliefTree``; they are computed again from the nodes' predicted beliefs by the same rule, so that the kernel does
no extra work for a plan that keeps no tree.

Shapes: V nodes, n states, m inputs, p measurements, K mixture components (1 for a Gaussian), C candidates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..beliefs.chance import ChancePenalty, component_violation_log_probabilities, violation_probability
from ..beliefs.gaussian import Gaussian
from ..beliefs.mixture import GaussianMixture
from ..filters.gaussian_sum import GaussianSumUKF
from ..filters.ukf import UKF
from .kernel import BeliefTree, _controls_per_depth, _parts
from .rules import Aggregation, MeasurementRule, aggregate


@dataclass(frozen=True, eq=False)
class PlanTree:
    """One robot's anticipated belief tree, in breadth-first order: depth by depth, and inside a depth by parent,
    then branch (node 0 is the root). Plain detached tensors."""

    step: int
    """k, the time step of the root; a node of depth d is at step k + d."""
    depth: Tensor
    """[V] int64."""
    parent: Tensor
    """[V] int64 index of the parent node; -1 at the root."""
    measurement: Tensor
    """[V, p] the representative measurement whose update gave the node's belief; NaN at the root and below a
    depth whose rule anticipates none (``NoMeasurement``)."""
    branch_weight: Tensor
    """[V] that measurement's weight among its siblings (1 at the root)."""
    path_probability: Tensor
    """[V] the product of the branch weights from the root."""
    weights: Tensor
    """[V, K] the belief's component weights (normalized; 0 for an unused slot); ones [V, 1] for a Gaussian."""
    means: Tensor
    """[V, K, n] component means."""
    covs: Tensor
    """[V, K, n, n] component covariances."""
    mean: Tensor
    """[V, n] the belief's mean (a mixture's moments)."""
    cov: Tensor
    """[V, n, n] its covariance."""
    control: Tensor
    """[V, m] the node's control; NaN at the leaves."""
    stage_cost: Tensor
    """[V] the expected stage cost of the node under its control, with the chance penalty where one is set; at a
    leaf its expected terminal cost."""
    penalty: Tensor | None
    """[V] the chance penalty's part of ``stage_cost`` (NaN at the leaves); None without a chance penalty."""
    value: Tensor
    """[V] the node's cost-to-go V_d; the root's is the plan's expected cost."""
    violation: Tensor | None
    """[V, K] P(violation | component) of the state constraints at step k + d + 1 under the belief the node's
    control leads to: its prediction, or, with a chance constraint, the belief that constraint was evaluated on
    (``expand_tree``'s ``penalty_prediction``: the prediction, open-loop or per hypothesis). NaN at the leaves and
    for an unused slot; None for a system without state constraints."""
    violation_mixture: Tensor | None
    """[V] P(violation) of that whole belief (what a chance constraint without ``hypothesis_floor`` bounds)."""
    held: Tensor | None
    """[V, K] bool: the components a per-hypothesis chance constraint holds at the belief a node's control leads to
    (heavier than its floor there, or with floor_at = "root" at the root); False at the leaves, which have no
    control; None without such a constraint."""
    valid: Tensor
    """[V] bool: the node's belief stayed positive definite."""
    candidate_costs: Tensor
    """[C] each candidate's expected cost (inf where it failed): the optimized multi-start candidates of ApproxCLF,
    the root inputs of DiscreteCLF."""
    candidate_names: tuple[str, ...]
    """[C] what each candidate is."""
    chosen: int
    """The index of the candidate whose controls the tree holds."""
    failed: bool = False
    """True where the plan failed numerically (no candidate evaluated to finite numbers, or the tree search's tree
    lost positive definiteness): its status is ``NUMERICAL_FAILURE`` and the robot got the planner's fallback input,
    not this tree's root control."""

    @property
    def nodes(self) -> int:
        return int(self.depth.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.depth.max())

    @property
    def expected_cost(self) -> float:
        """The root's value: the plan's expected cost on the exact model, up to rounding (the plan may evaluate it in
        another batch, or compiled)."""
        return float(self.value[0])

    def at_depth(self, depth: int) -> Tensor:
        """[V_d] int64: the indices of the nodes at ``depth``."""
        return torch.nonzero(self.depth == depth).flatten()

    def children(self, node: int) -> Tensor:
        """int64 indices of the node's children (empty at a leaf)."""
        return torch.nonzero(self.parent == node).flatten()


def plan_trees(tree: BeliefTree, ukf: UKF, rule: MeasurementRule, k: int, aggregation: Aggregation,
               candidate_costs: Tensor, chosen: Tensor, candidate_names: tuple[str, ...], *,
               controls: Tensor | None = None, input_set: Tensor | None = None, system=None,
               penalty: ChancePenalty | None = None, failed: Tensor | None = None) -> list[PlanTree]:
    """The ``PlanTree`` of each root [B] of ``tree`` (rolled out by ``expand_tree`` with ``ukf``, ``rule``,
    ``aggregation`` and the chance ``penalty`` from step k, with ``controls`` [B, N or T, m] or an ``input_set``
    [M, m]).

    candidate_costs [B, C] and chosen [B] are the plan's candidates and its choice, ``failed`` [B] where the plan
    failed numerically (``PlanTree.failed``). P(violation) is evaluated under the state constraints of ``system`` (default
    ``ukf.system``), combined over half-spaces by the penalty's bound (without one, Boole's "union")."""
    bound = "union" if penalty is None else penalty.bound
    system = system or ukf.system
    roots = tree.beliefs[0]
    batch, horizon = roots.batch_shape[0], tree.horizon
    mixture = isinstance(roots, GaussianMixture)
    filters = GaussianSumUKF.bank(ukf) if mixture else ukf
    choices = 1 if input_set is None else input_set.shape[0]
    branches = [weights.shape[-1] for weights in tree.branch_weights]
    if controls is not None:
        per_depth = _controls_per_depth(controls, batch, horizon, branches, system.input_dim)
    rows = torch.arange(batch, device=roots.device)[:, None]
    with torch.no_grad():
        kept = torch.zeros(batch, 1, dtype=torch.int64, device=roots.device)  # [B, V_d] indices into depth d
        path = torch.ones(batch, 1, dtype=roots.dtype, device=roots.device)
        parts: dict[str, list[Tensor]] = {name: [] for name in (
            "depth", "parent", "measurement", "branch_weight", "path", "control", "stage", "penalty", "value",
            "index", "violation", "violation_mixture", "held")}
        start = 0  # the breadth-first index of depth d's first node
        nan = math.nan
        p, m = system.measurement_dim, system.input_dim
        parts["measurement"].append(torch.full((batch, 1, p), nan, dtype=roots.dtype, device=roots.device))
        parts["branch_weight"].append(torch.ones_like(path))
        parts["parent"].append(torch.full((batch, 1), -1, dtype=torch.int64, device=roots.device))
        for d in range(horizon + 1):
            width = kept.shape[1]
            parts["index"].append(kept)
            parts["depth"].append(torch.full((batch, width), d, dtype=torch.int64, device=roots.device))
            parts["path"].append(path)
            parts["value"].append(tree.node_values[d][rows, kept])
            if d == horizon:
                parts["stage"].append(tree.terminal_costs[rows, kept])
                parts["control"].append(torch.full((batch, width, m), nan, dtype=roots.dtype, device=roots.device))
                if tree.penalties is not None:
                    parts["penalty"].append(torch.full((batch, width), nan, dtype=roots.dtype, device=roots.device))
                if system.state_constraints is not None:
                    K = parts["violation"][-1].shape[-1]
                    parts["violation"].append(torch.full((batch, width, K), nan, dtype=roots.dtype, device=roots.device))
                    parts["violation_mixture"].append(torch.full((batch, width), nan, dtype=roots.dtype,
                                                                 device=roots.device))
                    if parts["held"]:
                        parts["held"].append(torch.zeros(batch, width, K, dtype=torch.bool, device=roots.device))
                break
            stage = tree.stage_costs[d].expand(batch, -1, choices)  # [B, nodes_d, C]
            L = branches[d]
            weights = tree.branch_weights[d].expand(batch, stage.shape[1], choices, L)  # from [L] or per node
            if input_set is None:
                choice = torch.zeros_like(kept)
                control = per_depth[d].expand(batch, stage.shape[1], 1, m)[rows, kept, 0]
            else:  # the control the tree search takes at each node: the minimizer of its cost-to-go
                children = tree.node_values[d + 1].reshape(batch, stage.shape[1], choices, L)
                choice = (stage + aggregate(children, weights, aggregation))[rows, kept].argmin(-1)
                control = input_set[choice]
            parts["control"].append(control)
            parts["stage"].append(stage[rows, kept, choice])
            if tree.penalties is not None:
                parts["penalty"].append(tree.penalties[d].expand(batch, -1, choices)[rows, kept, choice])
            branch = weights[rows, kept, choice]  # [B, V_d, L]
            predicted = _select(tree.predicted[d], batch, stage.shape[1], choices, rows, kept, choice)
            if system.state_constraints is not None:  # on what the chance constraint saw, else on the prediction
                constrained = predicted if tree.penalized is None else \
                    _select(tree.penalized[d], batch, stage.shape[1], choices, rows, kept, choice)
                probability, mixture_probability, held = _violation(constrained, system, k + d + 1, bound, penalty)
                parts["violation"].append(probability)
                parts["violation_mixture"].append(mixture_probability)
                if held is not None:
                    parts["held"].append(held)
            here = rule.at_depth(d)
            if here.updates:
                prediction = filters.predict_measurement(predicted, k + d + 1)
                ys, _ = here.points(filters, predicted, prediction, k + d + 1)  # [B, V_d, L, p]
                ys = ys.expand(batch, width, L, p)
            else:
                ys = torch.full((batch, width, L, p), nan, dtype=roots.dtype, device=roots.device)
            parts["measurement"].append(ys.reshape(batch, width * L, p))
            parts["branch_weight"].append(branch.reshape(batch, width * L))
            parts["parent"].append((start + torch.arange(width, device=roots.device)).repeat_interleave(L)
                                   .expand(batch, -1))
            path = (path[..., None] * branch).reshape(batch, width * L)
            kept = ((kept * choices + choice)[..., None] * L + torch.arange(L, device=roots.device)).reshape(batch, -1)
            start += width
        beliefs = [_gathered(tree.beliefs[d], rows, index) for d, index in enumerate(parts["index"])]
        joined = {name: torch.cat(values, dim=1) for name, values in parts.items() if values and name != "index"}
        weights, means, covs, valid = _components(beliefs)
        moments = [b.moments() if isinstance(b, GaussianMixture) else b for b in beliefs]
        mean = torch.cat([b.mean for b in moments], dim=1)
        cov = torch.cat([b.cov for b in moments], dim=1)
    trees = []
    for b in range(batch):
        trees.append(PlanTree(
            step=k, depth=joined["depth"][b], parent=joined["parent"][b], measurement=joined["measurement"][b],
            branch_weight=joined["branch_weight"][b], path_probability=joined["path"][b], weights=weights[b],
            means=means[b], covs=covs[b], mean=mean[b], cov=cov[b], control=joined["control"][b],
            stage_cost=joined["stage"][b], penalty=joined["penalty"][b] if "penalty" in joined else None,
            value=joined["value"][b], violation=joined["violation"][b] if "violation" in joined else None,
            violation_mixture=joined["violation_mixture"][b] if "violation_mixture" in joined else None,
            held=joined["held"][b] if "held" in joined else None, valid=valid[b],
            candidate_costs=candidate_costs[b].detach().clone(), candidate_names=tuple(candidate_names),
            chosen=int(chosen[b]), failed=bool(failed[b]) if failed is not None else False))
    return trees


def _select(belief, batch: int, nodes: int, choices: int, rows: Tensor, kept: Tensor, choice: Tensor):
    """The beliefs [B, nodes, C] (or broadcasting to it) at the nodes ``kept`` [B, V] under their ``choice`` [B, V]."""
    tensors = tuple(t.expand(batch, nodes, choices, *t.shape[3:])[rows, kept, choice] for t in _parts(belief))
    return GaussianMixture(*tensors) if len(tensors) == 4 else Gaussian(*tensors)


def _gathered(belief, rows: Tensor, index: Tensor):
    """The beliefs [B, nodes] at ``index`` [B, V]."""
    batch = index.shape[0]
    tensors = tuple(t.expand(batch, *t.shape[1:])[rows, index] for t in _parts(belief))
    return GaussianMixture(*tensors) if len(tensors) == 4 else Gaussian(*tensors)


def _components(beliefs: list) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Weights [B, V, K], means [B, V, K, n], covs [B, V, K, n, n] and valid [B, V] of the depths' beliefs [B, V_d]."""
    weights, means, covs, valid = [], [], [], []
    for belief in beliefs:
        if isinstance(belief, GaussianMixture):
            log_w = belief.log_weights - torch.logsumexp(belief.log_weights, -1, keepdim=True)
            weights.append(torch.where(torch.isfinite(log_w), log_w.exp(), torch.zeros_like(log_w)))
            means.append(belief.means)
            covs.append(belief.covs)
        else:
            weights.append(torch.ones_like(belief.mean[..., :1]))
            means.append(belief.mean.unsqueeze(-2))
            covs.append(belief.cov.unsqueeze(-3))
        valid.append(belief.valid.expand(belief.batch_shape))
    return tuple(torch.cat(parts, dim=1) for parts in (weights, means, covs, valid))


def _violation(belief, system, k: int, bound: str, penalty) -> tuple[Tensor, Tensor, Tensor | None]:
    """P(violation | component) [B, V, K] (NaN for an unused component), P(violation) [B, V] of beliefs [B, V] at
    step k, and the components a per-hypothesis ``penalty`` holds [B, V, K] (None if it holds none one by one)."""
    A, b = system.state_constraints.at(k)
    mixture = belief if isinstance(belief, GaussianMixture) else GaussianMixture.from_gaussian(belief)
    probability = component_violation_log_probabilities(mixture, A, b, bound).exp()
    probability = torch.where(mixture.log_weights == -math.inf, torch.full_like(probability, math.nan), probability)
    total = violation_probability(belief, A, b, bound)
    held = None
    if penalty is not None and penalty.per_hypothesis(belief):
        weights = torch.softmax(belief.log_weights, -1)
        held = weights > penalty.hypothesis_floor
        if penalty.root_held is not None:
            held = held | penalty.root_held[:, None, :]
    return probability, total, held
