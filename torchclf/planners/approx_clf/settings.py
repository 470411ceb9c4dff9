"""ApproxCLF's settings: the tree, the homotopy, the multi-start candidates; the optimizer and the chance
constraint are objects of their own, each holding only its fields."""

from __future__ import annotations

from dataclasses import dataclass

from ...beliefs.chance import ChanceConstraint
from ...optimizers.base import check_integer
from ...optimizers.gradient import GradientDescent
from ...optimizers.newton import NewtonCG, ProjectedNewton
from ...tree.rules import Expected, MeasurementRule, check_aggregation, check_aggregation_over
from ..base import MIXTURE_VIEWS

CANDIDATE_KINDS = ("lqg", "warm", "mirrored", "probe+", "probe-")
COMPILE_MODES = ("auto", True, False)
AUTO_COMPILE_CALLS = 1500
"""compile = "auto" compiles from this many announced plan calls. On the 2-core CPU a cold compile of the depth step's
graphs took 60-80 s. Over three runs of ``scripts/benchmark.py --kernel``, compiling saved 0.05-0.1 s per one-robot
plan at N = 10 on one UKF (pays back after 600-1600 plans), 0.14-0.19 s on the K = 2 mixture on a busy machine but
nothing on an idle one, and 1.0-1.3x on 50 robots: elsewhere it may never pay back. With the compiled chain
(``tree.CompiledChain``, one run, ``docs/results/planners.md``) a cold compile took 68-82 s and saved 0.14 s per
one-robot plan at N = 10 (about 500 plans to pay back), 0.14 s on the K = 2 mixture and 0.3-0.65 s on 50 robots;
from the disk cache a compile costs about 8 s."""
CHANCE_METHODS = ("augmented-lagrangian", "penalty", "log-penalty")
"""The chance-constraint methods ApproxCLF offers, its default first."""
OPTIMIZER_TYPES = (GradientDescent, ProjectedNewton, NewtonCG)


@dataclass(frozen=True)
class ApproxCLFSettings:
    """Settings of ApproxCLF (and OLF)."""

    horizon: int = 5
    """Planning horizon N."""
    measurement_rule: MeasurementRule = Expected()
    """Representative measurements per step; ``Expected()`` is the paper's configuration."""
    aggregation: str = "mean"
    """"mean" over branches, "worst" (max), or "cvar-ALPHA" (the mean of the costliest branches of probability
    ALPHA, 0 < ALPHA <= 1: between the two)."""
    mixture: str = "whole"
    """Given a GaussianMixture belief: "whole" (plan over all its components), or "dominant" (plan on its
    most probable component alone)."""
    policy: str = "tree"
    """"tree": a control per node; "sequence": one control per depth, shared by all nodes."""
    continuation_steps: int | None = None
    """Gamma takes continuation_steps + 1 values 0, 1/s, ..., 1 (0 steps: gamma = 1 only). None: the optimizer's
    ``continuation_steps``."""
    gammas: tuple[float, ...] | None = None
    """An explicit gamma schedule in [0, 1], overriding ``continuation_steps``."""
    candidates: int = 5
    """Multi-start candidates, taken in the order of ``CANDIDATE_KINDS``."""
    linearization_passes: int = 2
    """Successive-linearization passes of the initial LQG solution."""
    optimizer: GradientDescent | ProjectedNewton | NewtonCG = ProjectedNewton()
    """``GradientDescent()`` (the paper's), ``ProjectedNewton()`` (a Hessian per candidate where it fits its
    ``max_variables``, else its ``fallback``, Newton-CG) or ``NewtonCG()``."""
    compile: bool | str = "auto"
    """Run the belief tree compiled by ``torch.compile`` wherever the exact model is evaluated (gamma = 1): a chain
    (one branch per node, no chance constraint) in blocks of depths (``tree.CompiledChain``), any other tree one
    depth step at a time (``tree.CompiledDepthStep``): true, false, or "auto": compile once the planner is told (``prepare``,
    as ``simulate`` does) that it will plan at least ``AUTO_COMPILE_CALLS`` times, enough to pay the compile back."""
    chance: ChanceConstraint | None = None
    """A chance constraint at every tree node, in the path-weighted sense of ``beliefs/chance.py`` (the plan's
    ``expected_cost`` then includes the penalty); method "augmented-lagrangian" (default), "penalty" or
    "log-penalty" (on log P(safe), which keeps pulling where a violation is deep). None: none."""

    def __post_init__(self) -> None:
        check_integer("ApproxCLFSettings", "horizon", self.horizon, 1)
        if self.continuation_steps is not None:
            check_integer("ApproxCLFSettings", "continuation_steps", self.continuation_steps, 0)
        check_integer("ApproxCLFSettings", "linearization_passes", self.linearization_passes, 1)
        if not isinstance(self.optimizer, OPTIMIZER_TYPES):
            raise ValueError("ApproxCLFSettings.optimizer: expected GradientDescent(...), ProjectedNewton(...) or "
                             f"NewtonCG(...), got {self.optimizer!r}")
        if self.compile not in COMPILE_MODES or not isinstance(self.compile, (bool, str)):
            raise ValueError(f"ApproxCLFSettings.compile: expected true, false or \"auto\", got {self.compile!r}")
        if not isinstance(self.candidates, int) or not 1 <= self.candidates <= len(CANDIDATE_KINDS):
            raise ValueError(f"ApproxCLFSettings.candidates: must be 1..{len(CANDIDATE_KINDS)}, got {self.candidates!r}")
        if not isinstance(self.measurement_rule, MeasurementRule):
            raise ValueError(f"ApproxCLFSettings.measurement_rule: expected a MeasurementRule, got {self.measurement_rule!r}")
        if self.mixture not in MIXTURE_VIEWS:
            raise ValueError(f"ApproxCLFSettings.mixture: expected one of {MIXTURE_VIEWS}, got {self.mixture!r}")
        check_aggregation(self.aggregation, "ApproxCLFSettings.aggregation")
        if isinstance(self.measurement_rule, MeasurementRule):
            check_aggregation_over(self.aggregation, self.measurement_rule, "ApproxCLFSettings.aggregation")
        if self.policy not in ("tree", "sequence"):
            raise ValueError(f"ApproxCLFSettings.policy: expected 'tree' or 'sequence', got {self.policy!r}")
        if self.chance is not None:
            if not isinstance(self.chance, ChanceConstraint):
                raise ValueError(f"ApproxCLFSettings.chance: expected a ChanceConstraint or None, got {self.chance!r}")
            object.__setattr__(self, "chance", self.chance.resolved("ApproxCLFSettings", CHANCE_METHODS))
        if self.gammas is not None:
            if len(self.gammas) == 0 or any(not 0 <= g <= 1 for g in self.gammas) or list(self.gammas) != sorted(self.gammas):
                raise ValueError(f"ApproxCLFSettings.gammas: must be a non-empty, non-decreasing schedule in [0, 1], "
                                 f"got {self.gammas!r}")

    def schedule(self, mixture: bool = False, optimizer=None) -> list[float]:
        """The gamma values of the continuation (for a mixture belief if ``mixture``), for ``optimizer`` (None: the
        setting's)."""
        if self.gammas is not None:
            return [float(g) for g in self.gammas]
        steps = self.continuation_steps
        if steps is None:
            steps = (optimizer or self.optimizer).default_continuation_steps(mixture)
        return [1.0] if steps == 0 else [i / steps for i in range(steps + 1)]
