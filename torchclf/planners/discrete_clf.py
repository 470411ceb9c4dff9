"""DiscreteCLF: closed-loop tree search over a finite input set (the paper's baseline [12])."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

from ..beliefs.chance import ChanceConstraint
from ..beliefs.gaussian import Gaussian
from ..beliefs.mixture import GaussianMixture
from ..tree.rules import Expected, MeasurementRule, check_aggregation, check_aggregation_over
from ..models.system import System
from ..tree.plan_tree import plan_trees
from ..tree.kernel import check_tree_size, expand_tree, penalty_beliefs, spelled_branches, tree_nodes
from ..filters.ukf import UKF
from .base import MIXTURE_VIEWS, Planner, PlanResult, PlanStatus, check_belief_batch

CHANCE_METHODS = ("prune", "penalty", "log-penalty")
"""The chance-constraint methods DiscreteCLF offers, its default first."""


@dataclass(frozen=True)
class DiscreteCLFSettings:
    """Settings of the discrete-input closed-loop tree search."""

    inputs: tuple[tuple[float, ...], ...] | None = None
    """The finite input set U_d, one tuple of m values per input; None: the system's
    ``scenario.input_set``, else 5 evenly spaced levels per input between the bounds."""
    horizon: int = 3
    """Search horizon N; the tree has (M*L)**N leaves."""
    measurement_rule: MeasurementRule = Expected()
    """Representative measurements per step."""
    aggregation: str = "mean"
    """"mean" over branches, "worst" (max), or "cvar-ALPHA" (the mean of the costliest branches of probability
    ALPHA, 0 < ALPHA <= 1: between the two)."""
    mixture: str = "whole"
    """Given a GaussianMixture belief: "whole" (search over all its components), or "dominant" (its most
    probable component alone)."""
    chance: ChanceConstraint | None = None
    """A chance constraint on the child of every (node, input) (``beliefs/chance.py``): method "prune" (default: an
    input whose child violates costs ``chance.PRUNE_COST``, so it is chosen only where every input violates) or
    "penalty" (rho/2 max(0, P - epsilon)^2) or "log-penalty" (on log P(safe), which keeps pulling where a
    violation is deep). None: none."""

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool) or self.horizon < 1:
            raise ValueError(f"DiscreteCLFSettings.horizon: must be an integer >= 1, got {self.horizon!r}")
        if self.inputs is not None and (len(self.inputs) == 0 or len({len(u) for u in self.inputs}) != 1):
            raise ValueError(f"DiscreteCLFSettings.inputs: must be a non-empty list of equally long inputs, got {self.inputs!r}")
        if self.inputs is not None and not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                               for u in self.inputs for v in u):
            raise ValueError(f"DiscreteCLFSettings.inputs: every value must be a finite number, got {self.inputs!r}")
        if self.mixture not in MIXTURE_VIEWS:
            raise ValueError(f"DiscreteCLFSettings.mixture: expected one of {MIXTURE_VIEWS}, got {self.mixture!r}")
        check_aggregation(self.aggregation, "DiscreteCLFSettings.aggregation")
        if isinstance(self.measurement_rule, MeasurementRule):
            check_aggregation_over(self.aggregation, self.measurement_rule, "DiscreteCLFSettings.aggregation")
        if not isinstance(self.measurement_rule, MeasurementRule):
            raise ValueError(f"DiscreteCLFSettings.measurement_rule: expected a MeasurementRule, got {self.measurement_rule!r}")
        if self.chance is not None:
            if not isinstance(self.chance, ChanceConstraint):
                raise ValueError(f"DiscreteCLFSettings.chance: expected a ChanceConstraint or None, got {self.chance!r}")
            object.__setattr__(self, "chance", self.chance.resolved("DiscreteCLFSettings", CHANCE_METHODS))


def input_set(system: System, inputs=None, levels: int = 5) -> tuple[tuple[float, ...], ...]:
    """The discrete input set: ``inputs`` if given, else the system's ``scenario.input_set``, else
    ``levels`` evenly spaced values per input between its (finite) bounds, all combinations."""
    if inputs is not None:
        return tuple(tuple(u) for u in inputs)
    if system.scenario.input_set is not None:
        return system.scenario.input_set
    lower, upper = system.input_lower.tolist(), system.input_upper.tolist()
    if not all(math.isfinite(v) for v in lower + upper):
        raise ValueError("DiscreteCLFSettings.inputs: the input bounds are not finite, so give the input set explicitly")
    grids = [[lo + (hi - lo) * i / (levels - 1) for i in range(levels)] for lo, hi in zip(lower, upper)]
    return tuple(itertools.product(*grids))


class DiscreteCLF(Planner):
    """Backward DP on the kernel's enumerated tree: V = min_u [E g + sum_j w_j V(child)], argmin at the root."""

    name = "DiscreteCLF"
    models_the_filter = True
    keeps_trees = True
    dual = True

    def __init__(self, system: System, settings: DiscreteCLFSettings | None = None, estimator: UKF | None = None,
                 components: int = 1):
        self.system, self.settings = system, settings or DiscreteCLFSettings()
        self.ukf = estimator or UKF(system)
        self.components = self.expected_components(components)
        inputs = torch.tensor(input_set(system, self.settings.inputs), dtype=system.dtype, device=system.device)
        if inputs.shape[1] != system.input_dim:
            raise ValueError(f"DiscreteCLFSettings.inputs: each input needs {system.input_dim} values, got {inputs.shape[1]}")
        outside = (inputs < system.input_lower) | (inputs > system.input_upper)
        if outside.any():
            raise ValueError(f"DiscreteCLFSettings.inputs: {inputs[outside.any(-1)].tolist()} lie outside the input bounds")
        self.inputs = inputs
        chance = self.settings.chance
        if chance is not None and system.state_constraints is None:
            raise ValueError(f"DiscreteCLF: a chance constraint (epsilon = {chance.epsilon}) needs a system with "
                             "state_constraints")
        if chance is not None and chance.hypothesis_floor is not None and (
                self.components == 1 or self.settings.mixture == "dominant"):
            raise ValueError("DiscreteCLF: chance.hypothesis_floor constrains the components of a mixture belief, but "
                             "this planner plans on a Gaussian (components = 1 or mixture = \"dominant\"); leave it out")
        self.penalty = None if chance is None else chance.penalty(system.state_constraints)

    def branches(self) -> int | list[int]:
        """L per node, or L per depth where it varies (``FirstDepths``)."""
        return spelled_branches(self._depth_branches())

    def _depth_branches(self) -> tuple[int, ...]:
        return self.settings.measurement_rule.depth_branches(self.system.measurement_dim, self.components,
                                                             self.settings.horizon)

    def tree_nodes(self) -> int:
        return sum(tree_nodes(self.settings.horizon, self._depth_branches(), self.inputs.shape[0]))

    def check_size(self, batch: int) -> None:
        check_tree_size(self.settings.horizon, self._depth_branches(), batch, self.system.state_dim, self.system.dtype,
                        controls_per_node=self.inputs.shape[0], device=self.system.device, components=self.components,
                        penalty_beliefs=penalty_beliefs(getattr(self.penalty, "prediction", None),
                                                        self.settings.measurement_rule, self.settings.horizon))

    def _plan(self, belief: Gaussian | GaussianMixture, k: int, until: float | None = None,
              keep_tree: bool = False) -> PlanResult:
        # one tree search of fixed size: a deadline does not change it
        s = self.settings
        batch = check_belief_batch(belief, self.system.state_dim)
        penalty = None if self.penalty is None else self.penalty.held_at(belief)
        with torch.no_grad():
            tree = expand_tree(self.ukf, s.measurement_rule, belief.detach(), s.horizon, input_set=self.inputs,
                               start_step=k, aggregation=s.aggregation, stage_penalty=penalty)
        values = torch.where(torch.isfinite(tree.root_values), tree.root_values, torch.full_like(tree.root_values, float("inf")))
        best = values.argmin(-1)
        ok = tree.valid & torch.isfinite(values.amin(-1))
        status = torch.where(ok, int(PlanStatus.CONVERGED), int(PlanStatus.NUMERICAL_FAILURE))
        trees = None
        if keep_tree:  # the root inputs are the candidates
            trees = tuple(plan_trees(tree, self.ukf, s.measurement_rule, k, s.aggregation, values, best,
                                     tuple(f"u = {u}" for u in self.inputs.tolist()), input_set=self.inputs,
                                     penalty=penalty, failed=~ok))
        return PlanResult(input=self.inputs[best], status=status, iterations=torch.zeros(batch, dtype=torch.int64, device=belief.device),
                          expected_cost=tree.expected_cost, trees=trees)
