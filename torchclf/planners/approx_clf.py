"""ApproxCLF, the paper's method: a belief tree over representative measurements,
optimized by homotopy continuation from a successive-linearization LQG start.

One ``plan`` call, for B root beliefs and K multi-start candidates:

1. Initial solution: roll the nominal trajectory from each mean, linearize
   (A_k, B_k) along it, compute finite-horizon LQR gains, re-roll in closed
   loop; repeat ``linearization_passes`` times.
2. Candidates [B*K]: that LQG sequence, the warm start (previous solution
   shifted by one step), its mirror -u, and two probes at +-half the input
   range. Each is linearized along its own nominal trajectory.
3. Continuation: f_gamma = gamma f + (1 - gamma) (f_0 + A dx + B du) and
   h_gamma likewise, for gamma rising from 0 to 1. At each gamma, projected
   gradient descent with a per-element Armijo step on all tree controls of all
   candidates at once; one forward + backward pass of the kernel per iteration.
4. Safeguard: a candidate whose optimized gamma = 1 cost is above its own
   starting cost falls back to the start. The cheapest candidate wins.
5. The root control is applied.

With ``chance_epsilon`` every evaluation adds the chance-constraint penalty of ``chance.py`` at each
node's predicted belief; the augmented Lagrangian then updates one multiplier per node
``constraint_iterations`` times after step 3, each update followed by a solve at gamma = 1.

A ``GaussianMixture`` belief (settings ``mixture = "whole"``, the default) is planned over as a whole:
every tree node is a K-component mixture and the measurement rule branches on it (``Hypotheses()``:
one branch per component). The LQG start and the homotopy's linearization are taken along the nominal
trajectory of the mixture's most probable component, not its mean: the mean of a mirror-symmetric
pair sits between the hypotheses (in the tunnel, at the kink of h), where neither the LQG gain nor the
linear model describes either hypothesis. The mirrored candidate covers the other hypothesis, and at
gamma = 1 every component sees the exact model.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from ..beliefs.chance import ChancePenalty
from ..beliefs.gaussian import Gaussian
from ..tree.rules import AGGREGATIONS, Expected, MeasurementRule, NoMeasurement
from ..models.system import System
from ..tree.kernel import CompiledDepthStep, check_tree_size, expand_tree, tree_control_count, tree_nodes
from ..filters.ukf import UKF
from ..beliefs.mixture import GaussianMixture
from .base import MIXTURE_VIEWS, Planner, PlanResult, PlanStatus, check_belief_batch
from .linearize import linearize_dynamics, linearize_measurement, riccati_gains
from ..optimizers.newton import DIFFERENCES, SecondOrder, hessian_from_stencil, newton_continuation, stencil, stencil_size
from .lqg import require_quadratic_cost

log = logging.getLogger(__name__)

CANDIDATE_KINDS = ("lqg", "warm", "mirrored", "probe+", "probe-")
OPTIMIZERS = ("auto", "gradient", "newton", "newton-cg")
SECOND_ORDER = ("newton", "newton-cg")
COMPILE_MODES = ("auto", True, False)
AUTO_COMPILE_CALLS = 1500
"""compile = "auto" compiles from this many announced plan calls. On the 2-core CPU a cold compile of the depth step's
graphs took 60-80 s. Over three runs of ``scripts/benchmark.py --kernel``, compiling saved 0.05-0.1 s per one-robot
plan at N = 10 on one UKF (pays back after 600-1600 plans), 0.14-0.19 s on the K = 2 mixture on a busy machine but
nothing on an idle one, and 1.0-1.3x on 50 robots: elsewhere it may never pay back."""


@dataclass(frozen=True)
class ApproxCLFSettings:
    """Settings of ApproxCLF (and OLF)."""

    horizon: int = 5
    """Planning horizon N."""
    measurement_rule: MeasurementRule = Expected()
    """Representative measurements per step; ``Expected()`` is the paper's configuration."""
    aggregation: str = "mean"
    """"mean" over branches, or "worst" (max)."""
    mixture: str = "whole"
    """Given a GaussianMixture belief: "whole" (plan over all its components), or "dominant" (plan on its
    most probable component alone)."""
    policy: str = "tree"
    """"tree": a control per node; "sequence": one control per depth, shared by all nodes."""
    continuation_steps: int | None = None
    """Gamma takes continuation_steps + 1 values 0, 1/s, ..., 1 (0 steps: gamma = 1 only). None: 4 for the
    gradient optimizer; for Newton 0 on a Gaussian belief and 1 (gamma 0, then 1) on a mixture, where gamma = 1
    alone more often ends in a worse local optimum (docs/results.md, "Newton's defaults")."""
    gammas: tuple[float, ...] | None = None
    """An explicit gamma schedule in [0, 1], overriding ``continuation_steps``."""
    iterations: int = 10
    """Gradient iterations per gamma."""
    step_size: float = 0.05
    """Initial step length of the projected gradient step (per element, adapted)."""
    armijo: float = 1e-4
    """Sufficient-decrease constant of the step acceptance test."""
    tolerance: float = 1e-7
    """Converged when the projected gradient step is shorter than this (input units)."""
    candidates: int = 5
    """Multi-start candidates, taken in the order of ``CANDIDATE_KINDS``."""
    linearization_passes: int = 2
    """Successive-linearization passes of the initial LQG solution."""
    optimizer: str = "auto"
    """"gradient": projected gradient descent (``iterations`` per gamma, the paper's); "newton": projected
    Newton with finite-difference Hessians and the tangent predictor between gammas (``planners/newton.py``);
    "newton-cg": the same Newton iteration with each step a truncated conjugate-gradient solve on
    Hessian-vector products, for trees too large for a Hessian; "auto": "newton" where its Hessian fits
    ``newton_max_variables``, else "newton-cg"."""
    compile: bool | str = "auto"
    """Run the belief tree's depth steps compiled by ``torch.compile`` (``tree.CompiledDepthStep``) wherever the
    exact model is evaluated (gamma = 1): true, false, or "auto": compile once the planner is told (``prepare``,
    as ``simulate`` does) that it will plan at least ``AUTO_COMPILE_CALLS`` times, enough to pay the compile back."""
    newton_iterations: int = 6
    """optimizer = "newton" or "newton-cg": Newton iterations per gamma."""
    hessian_step: float | None = None
    """optimizer = "newton" or "newton-cg": the finite-difference step of the Hessian, of its products and of
    d/dgamma, in input units; None: 1e-5 in float64, and in float32 3e-4 (forward differences, and Newton-CG's
    products) or 3e-3 (central differences)."""
    hessian_differences: str = "forward"
    """optimizer = "newton": "central" (2 T*m + 1 copies per candidate) or "forward" (T*m + 1, half the work)
    differences of the exact gradient."""
    predictor: bool = True
    """optimizer = "newton" or "newton-cg": predict the next gamma's solution along the tangent du/dgamma."""
    newton_max_variables: int = 64
    """optimizer = "newton": the most tree controls T*m per candidate it accepts (its Hessian is T*m x T*m, and the
    stencil evaluates T*m + 1 or 2 T*m + 1 copies of every candidate's tree)."""
    cg_iterations: int = 20
    """optimizer = "newton-cg": the most conjugate-gradient steps (Hessian-vector products, one gradient evaluation
    each) per Newton step."""
    dominance_margin: float | None = None
    """optimizer = "newton" or "newton-cg": a candidate more than this fraction above its robot's best candidate stops iterating
    (None: every candidate iterates to the end)."""
    chance_epsilon: float | None = None
    """A chance constraint: P(the predicted state violates the system's ``state_constraints``) <= epsilon at every
    tree node, in the path-weighted sense of ``chance.py`` (the plan's ``expected_cost`` then includes the
    penalty); None: none."""
    constraint_method: str = "augmented-lagrangian"
    """"penalty" (rho/2 max(0, P - epsilon)^2 per node) or "augmented-lagrangian" (a multiplier per node,
    updated ``constraint_iterations`` times, each followed by a solve at gamma = 1)."""
    constraint_weight: float = 1e3
    """rho, in cost units per squared probability."""
    constraint_bound: str = "union"
    """Several half-spaces: "union" (Boole's bound, conservative) or "max"."""
    constraint_iterations: int = 3
    """constraint_method = "augmented-lagrangian": multiplier updates."""

    def __post_init__(self) -> None:
        def positive_int(name, value, minimum=1):
            if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
                raise ValueError(f"ApproxCLFSettings.{name}: must be an integer >= {minimum}, got {value!r}")
        positive_int("horizon", self.horizon)
        if self.continuation_steps is not None:
            positive_int("continuation_steps", self.continuation_steps, 0)
        positive_int("iterations", self.iterations, 0)
        positive_int("linearization_passes", self.linearization_passes)
        positive_int("newton_iterations", self.newton_iterations, 0)
        positive_int("newton_max_variables", self.newton_max_variables)
        positive_int("cg_iterations", self.cg_iterations)
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"ApproxCLFSettings.optimizer: expected one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.compile not in COMPILE_MODES or not isinstance(self.compile, (bool, str)):
            raise ValueError(f"ApproxCLFSettings.compile: expected true, false or \"auto\", got {self.compile!r}")
        if self.hessian_differences not in DIFFERENCES:
            raise ValueError(f"ApproxCLFSettings.hessian_differences: expected one of {DIFFERENCES}, "
                             f"got {self.hessian_differences!r}")
        if not isinstance(self.predictor, bool):
            raise ValueError(f"ApproxCLFSettings.predictor: must be true or false, got {self.predictor!r}")
        if not isinstance(self.candidates, int) or not 1 <= self.candidates <= len(CANDIDATE_KINDS):
            raise ValueError(f"ApproxCLFSettings.candidates: must be 1..{len(CANDIDATE_KINDS)}, got {self.candidates!r}")
        if not isinstance(self.measurement_rule, MeasurementRule):
            raise ValueError(f"ApproxCLFSettings.measurement_rule: expected a MeasurementRule, got {self.measurement_rule!r}")
        if self.mixture not in MIXTURE_VIEWS:
            raise ValueError(f"ApproxCLFSettings.mixture: expected one of {MIXTURE_VIEWS}, got {self.mixture!r}")
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"ApproxCLFSettings.aggregation: expected one of {AGGREGATIONS}, got {self.aggregation!r}")
        if self.policy not in ("tree", "sequence"):
            raise ValueError(f"ApproxCLFSettings.policy: expected 'tree' or 'sequence', got {self.policy!r}")
        if self.dominance_margin is not None and not self.dominance_margin >= 0:
            raise ValueError(f"ApproxCLFSettings.dominance_margin: must be >= 0 or None, got {self.dominance_margin!r}")
        ChancePenalty.check_settings(self, ("augmented-lagrangian", "penalty"))
        positive_int("constraint_iterations", self.constraint_iterations, 0)
        if self.hessian_step is not None and not self.hessian_step > 0:
            raise ValueError(f"ApproxCLFSettings.hessian_step: must be > 0 or None, got {self.hessian_step!r}")
        for name in ("step_size", "tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ApproxCLFSettings.{name}: must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.armijo < 1:
            raise ValueError(f"ApproxCLFSettings.armijo: must be in [0, 1), got {self.armijo!r}")
        if self.gammas is not None:
            if len(self.gammas) == 0 or any(not 0 <= g <= 1 for g in self.gammas) or list(self.gammas) != sorted(self.gammas):
                raise ValueError(f"ApproxCLFSettings.gammas: must be a non-empty, non-decreasing schedule in [0, 1], "
                                 f"got {self.gammas!r}")

    def schedule(self, mixture: bool = False, optimizer: str | None = None) -> list[float]:
        """The gamma values of the continuation (for a mixture belief if ``mixture``), for ``optimizer`` ("gradient",
        "newton" or "newton-cg"; None: the setting, where "auto" counts as Newton)."""
        if self.gammas is not None:
            return [float(g) for g in self.gammas]
        optimizer = optimizer or self.optimizer
        steps = self.continuation_steps
        if steps is None:
            steps = (1 if mixture else 0) if optimizer in (*SECOND_ORDER, "auto") else 4
        return [1.0] if steps == 0 else [i / steps for i in range(steps + 1)]


@dataclass(frozen=True, eq=False)
class HomotopyModel:
    """f_gamma and h_gamma for one batch of R roots, linearized along their nominal trajectories.

    ``f_gamma = gamma f + (1 - gamma) (f0 + A dx + B du)`` and likewise h. One value per gamma,
    handed to the kernel through ``UKF.with_system(model.system())``; nothing is mutated. Tree
    tensors have the roots as their first dimension, so the per-root linearization of depth d
    broadcasts over every node, branch and sigma point.
    """

    base: System
    """The exact model."""
    terms: dict
    """``linearize_along`` output: x [R, N+1, n], u [R, N, m], f0, A, B, h0, H per depth."""
    start: int
    """The time step k of the roots."""
    gamma: float | Tensor
    """The continuation parameter in [0, 1]; 1 is the exact model. A tensor [R] gives every root its own."""

    def system(self) -> System:
        """The blended model as a System (no re-validation: its functions are tied to these R roots)."""
        return self.base.with_functions(dynamics=self.dynamics, measure=self.measure)

    def _blend(self, exact, linear):
        gamma = self.gamma
        if isinstance(gamma, Tensor):
            e, l = exact(), linear()
            gamma = gamma.reshape(gamma.shape[0], *([1] * (e.ndim - 1)))
            return torch.where(gamma == 0, l, gamma * e + (1.0 - gamma) * l)  # gamma 0: the linear model alone
        if gamma == 1.0:
            return exact()
        if gamma == 0.0:
            return linear()
        return gamma * exact() + (1.0 - gamma) * linear()

    def _term(self, name: str, index: int, like: Tensor) -> Tensor:
        """Per-root term ``terms[name][:, index]`` [R, *event], shaped to broadcast against ``like`` [R, ..., n]."""
        t = self.terms[name][:, index]
        return t.reshape(t.shape[0], *([1] * (like.ndim - 2)), *t.shape[1:])

    def dynamics(self, x: Tensor, u: Tensor, k: int) -> Tensor:
        def linear():  # f0 + A (x - x_nom) + B (u - u_nom) at depth d
            d = k - self.start
            dx = (x - self._term("x", d, x)).unsqueeze(-1)
            du = (u - self._term("u", d, x)).unsqueeze(-1)
            return self._term("f0", d, x) + (self._term("A", d, x) @ dx + self._term("B", d, x) @ du).squeeze(-1)
        return self._blend(lambda: self.base.dynamics(x, u, k), linear)

    def measure(self, x: Tensor, k: int) -> Tensor:
        def linear():  # h0 + H (x - x_nom) for the state after d steps, linearized at nominal index d
            d = k - self.start
            dx = (x - self._term("x", d, x)).unsqueeze(-1)
            return self._term("h0", d - 1, x) + (self._term("H", d - 1, x) @ dx).squeeze(-1)
        return self._blend(lambda: self.base.measure(x, k), linear)


def nominal_rollout(system: System, mean: Tensor, controls: Tensor, start: int) -> Tensor:
    """Noise-free trajectory from mean [R, n] under controls [R, N, m] -> [R, N+1, n]."""
    states = [mean]
    with torch.no_grad():
        for d in range(controls.shape[1]):
            states.append(system.dynamics(states[-1], controls[:, d], start + d))
    return torch.stack(states, dim=1)


def linearize_along(system: System, states: Tensor, controls: Tensor, start: int,
                    measurement: bool = True) -> dict[str, Tensor]:
    """A, B, f0 at (x_d, u_d) and (if ``measurement``) H, h0 at x_{d+1}, d = 0..N-1,
    for states [R, N+1, n] and controls [R, N, m]."""
    names = ("f0", "A", "B", "h0", "H") if measurement else ("f0", "A", "B")
    terms: dict[str, list] = {name: [] for name in names}
    for d in range(controls.shape[1]):
        values = linearize_dynamics(system, states[:, d], controls[:, d], start + d)
        if measurement:
            values = (*values, *linearize_measurement(system, states[:, d + 1], start + d + 1))
        for name, value in zip(names, values):
            terms[name].append(value)
    stacked = {name: torch.stack(values, dim=1) for name, values in terms.items()}
    return {"x": states, "u": controls, **stacked}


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


def sequence_to_tree(sequence: Tensor, branches: int) -> Tensor:
    """[R, N, m] -> per-node controls [R, T, m]: every node at depth d gets u_d."""
    return torch.cat([sequence[:, d:d + 1].expand(-1, branches**d, -1) for d in range(sequence.shape[1])], dim=1)


def tree_to_sequence(controls: Tensor, horizon: int, branches: int) -> Tensor:
    """Per-node controls [R, T, m] -> [R, N, m], the mean control of each depth (the warm start)."""
    if controls.shape[1] == horizon:
        return controls
    parts = controls.split([branches**d for d in range(horizon)], dim=1)
    return torch.stack([part.mean(1) for part in parts], dim=1)


def _take(value, rows: Tensor):
    """Rows [r] of a belief batch [R] or of a linearization dict (None stays None)."""
    if value is None:
        return None
    if isinstance(value, dict):
        return {name: t[rows] for name, t in value.items()}
    return value[rows]


class ApproxCLF(Planner):
    """Approximate closed-loop feedback control (Chlebek & Hanebeck, Sec. III)."""

    name = "ApproxCLF"
    models_the_filter = True

    def __init__(self, system: System, settings: ApproxCLFSettings | None = None, estimator: UKF | None = None,
                 components: int = 1):
        self.system = system
        self.settings = settings or ApproxCLFSettings()
        require_quadratic_cost(system, type(self).__name__)
        self.ukf = estimator.with_system(system) if estimator is not None else UKF(system)
        self.components = self.expected_components(components)
        self._branches = self.settings.measurement_rule.branches(system.measurement_dim, self.components)
        self._warm: Tensor | None = None  # [B, N, m] previous solution as a sequence
        self._check_newton_size(self._branches)
        s = self.settings
        if s.chance_epsilon is not None and system.state_constraints is None:
            raise ValueError(f"{type(self).__name__}: chance_epsilon = {s.chance_epsilon} needs a system with "
                             "state_constraints (A x <= b)")
        self._chance = None if s.chance_epsilon is None else ChancePenalty(
            system.state_constraints, s.chance_epsilon, s.constraint_weight, s.constraint_method, s.constraint_bound)
        self._multipliers: tuple[Tensor, ...] | None = None  # the augmented Lagrangian's, per depth, of this plan call
        self._compiling = s.compile is True
        self._step: CompiledDepthStep | None = None

    def prepare(self, calls: int) -> None:
        """With ``compile = "auto"``: compile the tree's depth steps if ``calls`` plans are coming (at least
        ``AUTO_COMPILE_CALLS``)."""
        if self.settings.compile == "auto":
            self._compiling = calls >= AUTO_COMPILE_CALLS
            log.info("%s: %d plan calls announced; the belief tree runs %s", self.name, calls,
                     "compiled" if self._compiling else f"eagerly (compile = \"auto\" compiles from {AUTO_COMPILE_CALLS})")

    @property
    def compiles(self) -> bool:
        """Whether the exact model's evaluations run compiled (``compile``, and for "auto" the last ``prepare``)."""
        return self._compiling

    @property
    def compiled_step(self) -> CompiledDepthStep | None:
        """The compiled depth step of the exact model (None until the first compiled evaluation)."""
        return self._step

    def _variables(self, branches: int) -> int:
        """T*m, the controls of one candidate's tree."""
        per_node = self.settings.horizon if self.settings.policy == "sequence" else \
            tree_control_count(self.settings.horizon, branches)
        return per_node * self.system.input_dim

    def optimizer(self, branches: int | None = None) -> str:
        """The optimizer that plans with ``branches`` (default: the planner's) per node: "gradient", "newton" or
        "newton-cg"."""
        s = self.settings
        if s.optimizer != "auto":
            return s.optimizer
        fits = self._variables(self._branches if branches is None else branches) <= s.newton_max_variables
        return "newton" if fits else "newton-cg"

    def _check_newton_size(self, branches: int) -> None:
        s = self.settings
        if s.optimizer == "newton" and self._variables(branches) > s.newton_max_variables:
            raise ValueError(f"ApproxCLFSettings: optimizer = \"newton\" needs a {self._variables(branches)} x "
                             f"{self._variables(branches)} Hessian per candidate here (horizon {s.horizon}, {branches} "
                             f"branches), more than newton_max_variables = {s.newton_max_variables}; use optimizer = "
                             "\"gradient\", a smaller tree, or raise the limit")

    def reset(self) -> None:
        self._warm = None

    @property
    def dual(self) -> bool:
        """Dual unless it anticipates no measurement (OLF, or ``measurement_rule=NoMeasurement()``)."""
        return not isinstance(self.settings.measurement_rule, NoMeasurement)

    def branches(self) -> int | None:
        return self._branches if self.dual else None

    def tree_nodes(self) -> int:
        return sum(tree_nodes(self.settings.horizon, self._branches))

    def check_size(self, batch: int) -> None:
        optimizer = self.optimizer()  # the stencil's copies of every candidate:
        copies = stencil_size(self._variables(self._branches), self.settings.hessian_differences) + 2 \
            if optimizer == "newton" else 3 if optimizer == "newton-cg" else 1
        check_tree_size(self.settings.horizon, self._branches, batch * self.settings.candidates * copies,
                        self.system.state_dim, self.system.dtype, device=self.system.device, components=self.components)

    @property
    def warm_start(self) -> Tensor | None:
        """[B, N, m] the previous solution shifted by one step (as a sequence), or None."""
        return self._warm

    # ------------------------------------------------------------------ pieces
    def _controls_for(self, sequence: Tensor, branches: int) -> Tensor:
        if self.settings.policy == "sequence":
            return sequence
        return sequence_to_tree(sequence, branches)

    def _candidates(self, mean: Tensor, k: int) -> Tensor:
        """Candidate sequences [B, K, N, m]."""
        s, system = self.settings, self.system
        batch, horizon, m = mean.shape[0], s.horizon, system.input_dim
        zeros = system.clip_input(torch.zeros(batch, horizon, m, dtype=mean.dtype, device=mean.device))
        warm = self._warm if self._warm is not None and self._warm.shape[0] == batch else None
        lqg = successive_lqg(system, mean, zeros if warm is None else warm, k, s.linearization_passes)
        warm = lqg if warm is None else warm
        half_range = 0.5 * (system.input_upper - system.input_lower).nan_to_num(posinf=1.0)
        kinds = {"lqg": lqg, "warm": warm, "mirrored": system.clip_input(-warm),
                 "probe+": system.clip_input(zeros + half_range), "probe-": system.clip_input(zeros - half_range)}
        return torch.stack([kinds[name] for name in CANDIDATE_KINDS[:s.candidates]], dim=1)

    def _penalty(self, rows: Tensor | None = None, copies: int = 1) -> ChancePenalty | None:
        """The chance-constraint penalty for the candidate ``rows`` [r] (all: None), each repeated ``copies``
        times, with their multipliers; None without a chance constraint."""
        if self._chance is None or self._multipliers is None:
            return self._chance
        chosen = [m if rows is None else m[rows] for m in self._multipliers]
        return replace(self._chance, multipliers=tuple(m.repeat_interleave(copies, 0) for m in chosen))

    def _evaluate(self, ukf: UKF, roots: Gaussian | GaussianMixture, controls: Tensor, k: int, gradient: bool,
                  penalty: ChancePenalty | None = None):
        """Expected cost [R] (with the chance-constraint ``penalty``, if any), its gradient [R, T, m] (or None),
        validity [R] and the tree."""
        s = self.settings
        with torch.enable_grad() if gradient else torch.no_grad():
            leaf = controls.detach().requires_grad_(gradient)
            step = None
            if self._compiling and ukf is self.ukf:  # the blended models of gamma < 1 are new per plan: eager
                if self._step is None:
                    self._step = CompiledDepthStep.shared(self.ukf, s.measurement_rule)
                step = self._step
            tree = expand_tree(ukf, s.measurement_rule, roots, s.horizon, controls=leaf, start_step=k,
                               aggregation=s.aggregation, stage_penalty=penalty, step=step)
            cost = tree.expected_cost
            ok = tree.valid & torch.isfinite(cost)
            grad = torch.autograd.grad(cost.sum(), leaf)[0] if gradient else None
        if grad is not None:
            ok = ok & torch.isfinite(grad).flatten(1).all(-1)
            grad = torch.where(ok[:, None, None], grad, torch.zeros_like(grad))
        return cost.detach(), grad, ok, tree

    def _control_weights(self, tree) -> Tensor:
        """[R, T, 1] path probability of the node each control belongs to ([N, 1] ones for a shared sequence).

        A node's control only acts on its own subtree, so its gradient carries
        the node's path probability as a factor. Dividing it out (a diagonal
        preconditioner) gives every node's control the same scale and keeps
        deep, unlikely branches from converging orders of magnitude slower.
        """
        if self.settings.policy == "sequence":
            return torch.ones(self.settings.horizon, 1, dtype=tree.expected_cost.dtype, device=tree.expected_cost.device)
        rows = tree.expected_cost.shape[0]
        weights = [w.detach().expand(rows, -1) for w in tree.path_weights[:-1]]  # per root where they vary per node
        return torch.cat(weights, dim=-1).unsqueeze(-1).clamp_min(1e-12)

    def _descend(self, ukf: UKF, roots: Gaussian | GaussianMixture, controls: Tensor, k: int, history: list[Tensor],
                 penalty: ChancePenalty | None = None):
        """Projected gradient descent on one blended model (``ukf``). Appends one [R] cost per
        iteration to ``history`` (NaN for elements that did not iterate).
        Returns controls, cost, ok, iterations, converged."""
        s, system = self.settings, self.system
        lower, upper = system.input_lower, system.input_upper
        project = lambda u: torch.maximum(torch.minimum(u, upper), lower)  # noqa: E731
        cost, grad, ok, tree = self._evaluate(ukf, roots, controls, k, gradient=s.iterations > 0, penalty=penalty)
        # the preconditioner of this gamma: on a mixture the path weights depend on the controls and the model
        node_weights = self._control_weights(tree)
        step = torch.full_like(cost, s.step_size)
        active = ok.clone()
        iterations = torch.zeros_like(cost, dtype=torch.int64)
        for _ in range(s.iterations):
            if not bool(active.any()):
                break
            trial = project(controls - step[:, None, None] * grad / node_weights)
            trial_cost, trial_grad, trial_ok, _ = self._evaluate(ukf, roots, trial, k, gradient=True, penalty=penalty)
            predicted = (grad * (trial - controls)).flatten(1).sum(-1)  # <= 0 for a projected descent step
            accept = active & trial_ok & (trial_cost <= cost + s.armijo * predicted)
            controls = torch.where(accept[:, None, None], trial, controls)
            cost = torch.where(accept, trial_cost, cost)
            grad = torch.where(accept[:, None, None], trial_grad, grad)
            step = torch.where(accept, 2.0 * step, 0.5 * step)
            iterations = iterations + active.long()
            history.append(torch.where(active, cost, torch.full_like(cost, float("nan"))))
            projected_step = (controls - project(controls - grad / node_weights)).flatten(1).norm(dim=-1)
            active = active & (projected_step > s.tolerance) & (step > s.tolerance)
        converged = ok & ~active
        return controls, cost, ok, iterations, converged

    def _model_ukf(self, terms: dict | None, k: int, gamma: float | Tensor, copies: int) -> UKF:
        """The filter on the blended model for roots repeated ``copies`` times each (the exact one at gamma = 1)."""
        if not isinstance(gamma, Tensor) and gamma == 1.0:
            return self.ukf
        if terms is None:
            raise ValueError("ApproxCLF: a gamma below 1 needs the homotopy's linearization (terms), none was given")
        if copies > 1:
            terms = {name: value.repeat_interleave(copies, 0) for name, value in terms.items()}
        return self.ukf.with_system(HomotopyModel(self.system, terms, k, gamma).system())

    def _newton(self, roots, start: Tensor, k: int, terms: dict | None, schedule: list[float], optimizer: str):
        """``newton_continuation`` on the kernel, from the start controls [R, T, m]; ``optimizer`` "newton" (a
        Hessian per evaluation) or "newton-cg" (Hessian-vector products)."""
        s, system = self.settings, self.system
        products = optimizer == "newton-cg"
        evaluate, evaluate_cost = self.second_order_problem(roots, k, terms, hessian=not products)
        robots = torch.arange(start.shape[0], device=start.device) // s.candidates
        per_robot = start.view(-1, s.candidates, *start.shape[1:])
        same = (per_robot.unsqueeze(1) == per_robot.unsqueeze(2)).flatten(3).all(-1)  # [B, K, K]
        duplicate = (same & torch.ones_like(same).tril(-1)).any(-1).reshape(-1)  # equals an earlier candidate
        return newton_continuation(evaluate, evaluate_cost, start, schedule, s.newton_iterations, s.tolerance,
                                   s.armijo, system.input_lower, system.input_upper, s.predictor, robots,
                                   s.dominance_margin, skip=duplicate, cg_iterations=s.cg_iterations,
                                   product=self.hessian_product(roots, k, terms) if products else None)

    def _hessian_step(self, differences: str | None = None) -> float:
        """The finite-difference step of ``differences`` ("forward" or "central"; None: the setting's), in input
        units: of the Hessian, its products (always forward) and d/dgamma."""
        step, differences = self.settings.hessian_step, differences or self.settings.hessian_differences
        if step is not None:
            return step
        return 1e-5 if self.system.dtype == torch.float64 else (3e-4 if differences == "forward" else 3e-3)

    def _gradients(self, roots, k: int, terms: dict | None, points: Tensor, gammas: Tensor | float, rows: Tensor):
        """Cost [r, A], gradient [r, A, T, m] and validity [r, A] at the controls ``points`` [r, A, T, m] of the
        candidate ``rows`` [r], at ``gammas`` ([r, A], or one float for all), and the path probability of each
        control's node at the first copy [r, T, m] (``_control_weights``)."""
        R, copies, T, m = points.shape
        gamma = gammas.reshape(-1) if isinstance(gammas, Tensor) else gammas
        ukf = self._model_ukf(_take(terms, rows), k, gamma, copies)
        cost, grad, ok, tree = self._evaluate(ukf, _take(roots, rows).repeat_interleave(copies),
                                              points.reshape(R * copies, T, m), k, gradient=True,
                                              penalty=self._penalty(rows, copies))
        scale = self._control_weights(tree).expand(R * copies, T, m).reshape(R, copies, T, m)[:, 0]
        return cost.view(R, copies), grad.view(R, copies, T, m), ok.view(R, copies), scale

    def second_order_problem(self, roots, k: int, terms: dict | None, hessian: bool = True):
        """The two evaluations the Newton optimizer needs, for R roots (repeated per candidate) at step k:
        ``evaluate(controls [r, T, m], gamma, tangent, rows [r]) -> SecondOrder`` (with ``hessian``, a stencil of
        2 T m + 1 or T m + 1 copies, else the controls alone; plus two copies at gamma +- step for d/dgamma if
        ``tangent``) and ``evaluate_cost(controls [r, A, T, m], gamma, rows [r]) -> cost, ok [r, A]``, for the
        candidate rows ``rows`` (indices into the R rows; their roots, linearization and chance-constraint
        multipliers are taken).
        ``terms`` is the homotopy's linearization (``linearize_along``); None if only gamma = 1 is asked."""
        step, differences = self._hessian_step(), self.settings.hessian_differences

        def evaluate(controls: Tensor, gamma: float, tangent: bool, rows: Tensor) -> SecondOrder:
            R, T, m = controls.shape
            points = stencil(controls, step, differences) if hessian else controls.unsqueeze(1)  # [R, S, T, m]
            gammas = torch.full(points.shape[:2], gamma, dtype=controls.dtype, device=controls.device)
            if tangent:  # two more copies at the controls themselves, at gamma +- step
                points = torch.cat([points, controls.unsqueeze(1).expand(-1, 2, -1, -1)], 1)
                gammas = torch.cat([gammas, gamma + step * torch.tensor([[1.0, -1.0]], dtype=controls.dtype,
                                                                        device=controls.device).expand(R, -1)], 1)
            cost, grad, ok, scale = self._gradients(roots, k, terms, points, gammas if tangent or gamma != 1.0 else 1.0,
                                                    rows)
            size = stencil_size(T * m, differences) if hessian else 1
            return SecondOrder(cost=cost[:, 0], grad=grad[:, 0],
                               hess=hessian_from_stencil(grad[:, :size], step, differences) if hessian else None,
                               ok=ok[:, 0], hess_ok=ok.all(-1),
                               grad_gamma=(grad[:, -2] - grad[:, -1]) / (2 * step) if tangent else None,
                               scale=None if hessian else scale)

        def evaluate_cost(controls: Tensor, gamma: float, rows: Tensor):
            R, A, T, m = controls.shape
            ukf = self._model_ukf(_take(terms, rows), k, gamma, A)
            cost, _, ok, _ = self._evaluate(ukf, _take(roots, rows).repeat_interleave(A), controls.reshape(R * A, T, m),
                                            k, gradient=False, penalty=self._penalty(rows, A))
            return cost.view(R, A), ok.view(R, A)

        return evaluate, evaluate_cost

    def hessian_product(self, roots, k: int, terms: dict | None):
        """Newton-CG's Hessian-vector products, for the roots and step of ``second_order_problem``:
        ``product(controls [r, T, m], grad [r, T, m], vectors [r, T, m], gamma, rows [r]) -> H p [r, T, m]``: per row,
        the forward difference of the exact gradient along the row's vector normalized to length 1, scaled back (one
        gradient evaluation of the r rows). A row whose shifted tree does not evaluate gets 0 (no curvature: the CG
        solve stops there)."""
        step = self._hessian_step("forward")

        def product(controls: Tensor, grad: Tensor, vectors: Tensor, gamma: float, rows: Tensor) -> Tensor:
            size = vectors.flatten(1).norm(dim=-1).clamp_min(torch.finfo(vectors.dtype).tiny)[:, None, None]
            _, shifted, ok, _ = self._gradients(roots, k, terms, (controls + step * vectors / size).unsqueeze(1),
                                             gamma, rows)
            hp = (shifted[:, 0] - grad) * (size / step)
            return torch.where(ok[:, 0, None, None], hp, torch.zeros_like(hp))

        return product

    def _augmented_lagrangian(self, roots, controls: Tensor, k: int, history: list, history_gamma: list,
                              optimizer: str):
        """``constraint_iterations`` multiplier updates lambda <- max(0, lambda + rho g) at the node excesses g of
        the current controls [R, T, m], each followed by a solve at gamma = 1. Returns controls, cost, ok,
        converged and the iterations taken."""
        s = self.settings
        total = torch.zeros(controls.shape[0], dtype=torch.int64, device=controls.device)
        for _ in range(s.constraint_iterations):
            penalty = self._penalty()
            tree = self._evaluate(self.ukf, roots, controls, k, gradient=False, penalty=penalty)[3]
            excess = [penalty.excess(belief, k + d + 1) for d, belief in enumerate(tree.predicted)]
            self._multipliers = penalty.updated_multipliers(excess)
            if optimizer in SECOND_ORDER:
                controls, cost, ok, iterations, converged, more, more_gamma = self._newton(roots, controls, k, None,
                                                                                           [1.0], optimizer)
                history += more
                history_gamma += more_gamma
            else:
                columns = len(history)
                controls, cost, ok, iterations, converged = self._descend(self.ukf, roots, controls, k, history,
                                                                          self._penalty())
                history_gamma += [1.0] * (len(history) - columns)
            total = total + iterations
        return controls, cost, ok, converged, total

    def violation_probabilities(self, belief, controls: Tensor, k: int) -> list[Tensor]:
        """P(violation) of every node's predicted belief [B, nodes_d] (d = 0..N-1) under the tree controls
        [B, T, m] (or a sequence [B, N, m]) from ``belief`` [B] at step k; needs a chance constraint."""
        if self._chance is None:
            raise ValueError(f"{type(self).__name__}: violation_probabilities needs chance_epsilon")
        tree = self._evaluate(self.ukf, belief, controls, k, gradient=False)[3]
        return [self._chance.probability(p, k + d + 1).squeeze(-1) for d, p in enumerate(tree.predicted)]

    # -------------------------------------------------------------------- plan
    def _plan(self, belief: Gaussian | GaussianMixture, k: int) -> PlanResult:
        s, system = self.settings, self.system
        batch = check_belief_batch(belief, system.state_dim)
        belief = belief.detach()
        mixture = isinstance(belief, GaussianMixture)
        anchor = belief.dominant().mean if mixture else belief.mean  # where the LQG start is linearized
        branches = s.measurement_rule.branches(system.measurement_dim, belief.components if mixture else 1)
        self._check_newton_size(branches)
        optimizer = self.optimizer(branches)
        K = s.candidates
        sequences = self._candidates(anchor, k)  # [B, K, N, m]
        rows = batch * K
        flat_sequences = sequences.reshape(rows, s.horizon, system.input_dim)
        roots = belief.repeat_interleave(K)
        terms = None  # the homotopy's linearization, needed only for gamma < 1
        schedule = s.schedule(mixture, optimizer)
        if any(gamma != 1.0 for gamma in schedule):
            states = nominal_rollout(system, anchor.repeat_interleave(K, 0), flat_sequences, k)
            terms = linearize_along(system, states, flat_sequences, k)

        start = self._controls_for(flat_sequences, branches)
        self._multipliers = None
        start_cost, _, start_ok, _ = self._evaluate(self.ukf, roots, start, k, gradient=False, penalty=self._penalty())

        if optimizer in SECOND_ORDER:
            controls, cost, ok, total_iterations, converged, history, history_gamma = self._newton(
                roots, start, k, terms, schedule, optimizer)
        else:
            controls, history, history_gamma = start, [], []
            total_iterations = torch.zeros(rows, dtype=torch.int64, device=belief.device)
            for gamma in schedule:
                model = HomotopyModel(system, terms, k, gamma)
                ukf = self.ukf if gamma == 1.0 else self.ukf.with_system(model.system())
                columns = len(history)
                controls, cost, ok, iterations, converged = self._descend(ukf, roots, controls, k, history,
                                                                          self._penalty())
                history_gamma += [gamma] * (len(history) - columns)
                total_iterations = total_iterations + iterations
        if self._chance is not None and s.constraint_method == "augmented-lagrangian" and s.constraint_iterations:
            controls, cost, ok, converged, more = self._augmented_lagrangian(roots, controls, k, history, history_gamma,
                                                                             optimizer)
            total_iterations = total_iterations + more
            # rank and report on one objective for every candidate: each candidate's multipliers are its own, and
            # -lambda^2 / (2 rho) would reward the ones that violated before; so the plain penalty (lambda = 0)
            self._multipliers = None
            cost, _, ok, _ = self._evaluate(self.ukf, roots, controls, k, gradient=False, penalty=self._penalty())
            start_cost, _, start_ok, _ = self._evaluate(self.ukf, roots, start, k, gradient=False,
                                                        penalty=self._penalty())
        final_cost, final_ok = cost, ok
        if schedule[-1] == 1.0:  # safeguard; with gamma < 1 the optimized model is a different one
            keep_start = start_ok & (~final_ok | (start_cost < final_cost))
            controls = torch.where(keep_start[:, None, None], start, controls)
            final_cost = torch.where(keep_start, start_cost, final_cost)
            final_ok = final_ok | start_ok

        # the cheapest valid candidate of each root wins
        ranked = torch.where(final_ok, final_cost, torch.full_like(final_cost, float("inf"))).view(batch, K)
        best = ranked.argmin(-1)
        pick = torch.arange(batch, device=best.device) * K + best
        chosen = controls[pick]
        failed = ~final_ok.view(batch, K).any(-1)
        lqg_input = sequences[:, 0, 0]
        u = torch.where(failed[:, None], lqg_input, chosen[:, 0])
        sequence = tree_to_sequence(chosen, s.horizon, branches)
        self._warm = torch.cat([sequence[:, 1:], sequence[:, -1:]], dim=1).detach()  # shifted by one step

        status = torch.where(converged[pick], int(PlanStatus.CONVERGED), int(PlanStatus.MAX_ITERATIONS))
        status = torch.where(failed, int(PlanStatus.NUMERICAL_FAILURE), status)
        history_tensor = torch.stack(history, dim=1)[pick] if history else None
        gamma_tensor = torch.tensor(history_gamma, dtype=torch.float64) if history else None
        return PlanResult(input=system.clip_input(u), status=status, iterations=total_iterations[pick],
                          expected_cost=final_cost[pick], history=history_tensor, history_gamma=gamma_tensor)


class OLF(ApproxCLF):
    """Open-loop feedback: ApproxCLF anticipating no future measurement (``NoMeasurement()``)."""

    name = "OLF"

    def __init__(self, system: System, settings: ApproxCLFSettings | None = None, estimator: UKF | None = None,
                 components: int = 1):
        settings = replace(settings or ApproxCLFSettings(), measurement_rule=NoMeasurement(), policy="sequence")
        super().__init__(system, settings, estimator, components)
