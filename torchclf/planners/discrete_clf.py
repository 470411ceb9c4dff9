"""DiscreteCLF: closed-loop tree search over a finite input set (the paper's baseline [12])."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..gaussian import Gaussian
from ..measurements import AGGREGATIONS, Expected, MeasurementRule
from ..system import System
from ..tree import expand_tree
from ..ukf import UKF
from .base import Planner, PlanResult, PlanStatus, check_belief_batch


@dataclass(frozen=True)
class DiscreteCLFSettings:
    """Settings of the discrete-input closed-loop tree search."""

    inputs: tuple[tuple[float, ...], ...] = ((-0.2,), (-0.1,), (0.0,), (0.1,), (0.2,))
    """The finite input set U_d, one tuple of m values per input."""
    horizon: int = 3
    """Search horizon N; the tree has (M*L)**N leaves."""
    measurement_rule: MeasurementRule = Expected()
    """Representative measurements per step."""
    aggregation: str = "mean"
    """"mean" over branches, or "worst" (max)."""

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"DiscreteCLFSettings.horizon: must be an integer >= 1, got {self.horizon!r}")
        if len(self.inputs) == 0 or len({len(u) for u in self.inputs}) != 1:
            raise ValueError(f"DiscreteCLFSettings.inputs: must be a non-empty list of equally long inputs, got {self.inputs!r}")
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"DiscreteCLFSettings.aggregation: expected one of {AGGREGATIONS}, got {self.aggregation!r}")
        if not isinstance(self.measurement_rule, MeasurementRule):
            raise ValueError(f"DiscreteCLFSettings.measurement_rule: expected a MeasurementRule, got {self.measurement_rule!r}")


class DiscreteCLF(Planner):
    """Backward DP on the kernel's enumerated tree: V = min_u [E g + sum_j w_j V(child)], argmin at the root."""

    name = "DiscreteCLF"

    def __init__(self, system: System, settings: DiscreteCLFSettings | None = None, estimator: UKF | None = None):
        self.system, self.settings = system, settings or DiscreteCLFSettings()
        self.ukf = estimator or UKF(system)
        inputs = torch.tensor(self.settings.inputs, dtype=system.dtype, device=system.device)
        if inputs.shape[1] != system.input_dim:
            raise ValueError(f"DiscreteCLFSettings.inputs: each input needs {system.input_dim} values, got {inputs.shape[1]}")
        outside = (inputs < system.input_lower) | (inputs > system.input_upper)
        if outside.any():
            raise ValueError(f"DiscreteCLFSettings.inputs: {inputs[outside.any(-1)].tolist()} lie outside the input bounds")
        self.inputs = inputs

    def plan(self, belief: Gaussian, k: int) -> PlanResult:
        s = self.settings
        batch = check_belief_batch(belief, self.system.state_dim)
        with torch.no_grad():
            tree = expand_tree(self.ukf, s.measurement_rule, belief.detach(), s.horizon, input_set=self.inputs,
                               start_step=k, aggregation=s.aggregation)
        values = torch.where(torch.isfinite(tree.root_values), tree.root_values, torch.full_like(tree.root_values, float("inf")))
        best = values.argmin(-1)
        ok = tree.valid & torch.isfinite(values.amin(-1))
        status = torch.where(ok, int(PlanStatus.CONVERGED), int(PlanStatus.NUMERICAL_FAILURE))
        return PlanResult(input=self.inputs[best], status=status, iterations=torch.zeros(batch, dtype=torch.int64, device=belief.device),
                          expected_cost=tree.expected_cost)
