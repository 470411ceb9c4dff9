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
   candidates at once; one forward + backward pass of the kernel per iteration (``GradientDescent``), or
   projected Newton steps (``ProjectedNewton``, ``NewtonCG``).
4. Safeguard: a candidate whose optimized gamma = 1 cost is above its own
   starting cost falls back to the start. The cheapest candidate wins.
5. The root control is applied.

With a ``chance`` constraint every evaluation adds the chance-constraint penalty of ``beliefs/chance.py`` at each
node's predicted belief (or the belief its ``prediction`` names: "open-loop", "hypothesis"); the augmented
Lagrangian then updates one multiplier per node ``chance.iterations`` times after step 3, each update followed by a
solve at gamma = 1. The chosen plan's tree is evaluated once more to report what it predicts it risks
(``PlanResult.violation``).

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
import time
from dataclasses import dataclass, replace
from typing import NamedTuple

import torch
from torch import Tensor

from ...beliefs.chance import ChancePenalty
from ...beliefs.gaussian import Gaussian
from ...beliefs.mixture import GaussianMixture
from ...filters.ukf import UKF
from ...models.system import System
from ...optimizers.base import Evaluation, OptimizerResult
from ...optimizers.newton import SecondOrder, hessian_from_stencil, stencil, stencil_size
from ...tree.kernel import (CompiledChain, CompiledDepthStep, check_tree_size, expand_tree, penalty_beliefs, spelled_branches,
                            tree_control_count, tree_nodes)
from ...tree.plan_tree import plan_trees
from ...tree.rules import NoMeasurement
from ..base import Planner, PlanResult, PlanStatus, check_belief_batch
from ..lqg import require_quadratic_cost
from .candidates import candidate_sequences, sequence_to_tree, tree_to_sequence
from .homotopy import HomotopyModel, linearize_along, nominal_rollout
from .settings import AUTO_COMPILE_CALLS, CANDIDATE_KINDS, ApproxCLFSettings

log = logging.getLogger(__name__)


class TreeEvaluation(NamedTuple):
    """The kernel's verdict on R rows of controls."""

    cost: Tensor
    """[R] expected cost (with the chance-constraint penalty, if any)."""
    grad: Tensor | None
    """[R, T, m] its gradient, 0 on rows that are not ``ok``; None if not asked for."""
    ok: Tensor
    """[R] bool: cost (and gradient) finite and the tree valid."""
    tree: object
    """The ``BeliefTree`` (a ``ChainSummary`` of it where the tree is a compiled chain, which only a tree without a
    chance penalty is)."""


def _take(value, rows: Tensor):
    """Rows [r] of a belief batch [R] or of a linearization dict (None stays None)."""
    if value is None:
        return None
    if isinstance(value, dict):
        return {name: t[rows] for name, t in value.items()}
    return value[rows]


def _duplicates(controls: Tensor, candidates: int) -> Tensor:
    """[R] bool: the row's controls [R, T, m] equal those of an earlier candidate of the same robot."""
    per_robot = controls.view(-1, candidates, *controls.shape[1:])
    same = (per_robot.unsqueeze(1) == per_robot.unsqueeze(2)).flatten(3).all(-1)  # [B, K, K]
    return (same & torch.ones_like(same).tril(-1)).any(-1).reshape(-1)


@dataclass(frozen=True, eq=False)
class TreeProblem:
    """One plan call's problem for the optimizers (``optimizers.base.ContinuationProblem``): R rows of tree
    controls, the roots [R] they start from at step k, the homotopy's linearization, and the chance-constraint
    penalty with its multipliers. Immutable: the augmented Lagrangian makes a new problem per multiplier update."""

    planner: ApproxCLF
    roots: Gaussian | GaussianMixture
    """[R] the root belief of every row (robots x candidates)."""
    k: int
    terms: dict | None
    """``linearize_along`` output of every row; None if only gamma = 1 is asked."""
    penalty: ChancePenalty | None
    """The chance-constraint penalty with the multipliers and held hypotheses of every row (None: no chance
    constraint)."""
    groups: Tensor
    """[R] the robot of each row."""
    duplicates: Tensor
    """[R] the row starts where an earlier candidate of its robot starts."""
    until: float | None = None
    """The plan's deadline as a ``time.perf_counter()`` reading; None: none."""

    def expired(self) -> bool:
        return self.until is not None and time.perf_counter() >= self.until

    @property
    def lower(self) -> Tensor:
        return self.planner.system.input_lower

    @property
    def upper(self) -> Tensor:
        return self.planner.system.input_upper

    @property
    def dtype(self) -> torch.dtype:
        return self.planner.system.dtype

    def with_penalty(self, penalty: ChancePenalty | None) -> TreeProblem:
        return replace(self, penalty=penalty)

    def _penalty(self, rows: Tensor | None = None, copies: int = 1) -> ChancePenalty | None:
        """The penalty of the rows [r] (all: None), each repeated ``copies`` times, with their multipliers and
        held hypotheses."""
        return None if self.penalty is None else self.penalty.for_rows(rows, copies)

    def evaluate(self, controls: Tensor, gradient: bool = False, gamma: float = 1.0) -> TreeEvaluation:
        """All rows at ``gamma``."""
        ukf = self.planner._model_ukf(self.terms, self.k, gamma, 1)
        return self.planner._evaluate(ukf, self.roots, controls, self.k, gradient, self.penalty)

    def objective(self, gamma: float):
        ukf = self.planner._model_ukf(self.terms, self.k, gamma, 1)

        def evaluate(controls: Tensor, gradient: bool) -> Evaluation:
            cost, grad, ok, tree = self.planner._evaluate(ukf, self.roots, controls, self.k, gradient, self.penalty)
            return Evaluation(cost, grad, ok, self.planner._control_weights(tree))

        return evaluate

    def _gradients(self, points: Tensor, gammas: Tensor | float, rows: Tensor):
        """Cost [r, A], gradient [r, A, T, m] and validity [r, A] at the controls ``points`` [r, A, T, m] of the
        rows ``rows`` [r], at ``gammas`` ([r, A], or one float for all), and the path probability of each
        control's node at the first copy [r, T, m] (``ApproxCLF._control_weights``)."""
        R, copies, T, m = points.shape
        gamma = gammas.reshape(-1) if isinstance(gammas, Tensor) else gammas
        planner = self.planner
        ukf = planner._model_ukf(_take(self.terms, rows), self.k, gamma, copies)
        cost, grad, ok, tree = planner._evaluate(ukf, _take(self.roots, rows).repeat_interleave(copies),
                                                 points.reshape(R * copies, T, m), self.k, gradient=True,
                                                 penalty=self._penalty(rows, copies))
        scale = planner._control_weights(tree).expand(R * copies, T, m).reshape(R, copies, T, m)[:, 0]
        return cost.view(R, copies), grad.view(R, copies, T, m), ok.view(R, copies), scale

    def second_order(self, step: float, differences: str | None):
        """``evaluate(controls [r, T, m], gamma, tangent, rows [r]) -> SecondOrder`` (with ``differences``, a
        stencil of 2 T m + 1 or T m + 1 copies; None: the controls alone; plus two copies at gamma +- step for
        d/dgamma if ``tangent``) and ``evaluate_cost(controls [r, A, T, m], gamma, rows [r]) -> cost, ok [r, A]``,
        for the rows ``rows`` (their roots, linearization and multipliers are taken)."""
        hessian = differences is not None

        def evaluate(controls: Tensor, gamma: float, tangent: bool, rows: Tensor) -> SecondOrder:
            R, T, m = controls.shape
            points = stencil(controls, step, differences) if hessian else controls.unsqueeze(1)  # [R, S, T, m]
            gammas = torch.full(points.shape[:2], gamma, dtype=controls.dtype, device=controls.device)
            if tangent:  # two more copies at the controls themselves, at gamma +- step
                points = torch.cat([points, controls.unsqueeze(1).expand(-1, 2, -1, -1)], 1)
                gammas = torch.cat([gammas, gamma + step * torch.tensor([[1.0, -1.0]], dtype=controls.dtype,
                                                                        device=controls.device).expand(R, -1)], 1)
            cost, grad, ok, scale = self._gradients(points, gammas if tangent or gamma != 1.0 else 1.0, rows)
            size = stencil_size(T * m, differences) if hessian else 1
            return SecondOrder(cost=cost[:, 0], grad=grad[:, 0],
                               hess=hessian_from_stencil(grad[:, :size], step, differences) if hessian else None,
                               ok=ok[:, 0], hess_ok=ok.all(-1),
                               grad_gamma=(grad[:, -2] - grad[:, -1]) / (2 * step) if tangent else None,
                               scale=None if hessian else scale)

        def evaluate_cost(controls: Tensor, gamma: float, rows: Tensor):
            R, A, T, m = controls.shape
            planner = self.planner
            ukf = planner._model_ukf(_take(self.terms, rows), self.k, gamma, A)
            cost, _, ok, _ = planner._evaluate(ukf, _take(self.roots, rows).repeat_interleave(A),
                                               controls.reshape(R * A, T, m), self.k, gradient=False,
                                               penalty=self._penalty(rows, A))
            return cost.view(R, A), ok.view(R, A)

        return evaluate, evaluate_cost

    def hessian_product(self, step: float):
        """Newton-CG's Hessian-vector products: ``product(controls [r, T, m], grad [r, T, m], vectors [r, T, m],
        gamma, rows [r]) -> H p [r, T, m]``: per row, the forward difference of the exact gradient along the row's
        vector normalized to length 1, scaled back (one gradient evaluation of the r rows). A row whose shifted
        tree does not evaluate gets 0 (no curvature: the CG solve stops there)."""
        def product(controls: Tensor, grad: Tensor, vectors: Tensor, gamma: float, rows: Tensor) -> Tensor:
            size = vectors.flatten(1).norm(dim=-1).clamp_min(torch.finfo(vectors.dtype).tiny)[:, None, None]
            _, shifted, ok, _ = self._gradients((controls + step * vectors / size).unsqueeze(1), gamma, rows)
            hp = (shifted[:, 0] - grad) * (size / step)
            return torch.where(ok[:, 0, None, None], hp, torch.zeros_like(hp))

        return product


class ApproxCLF(Planner):
    """Approximate closed-loop feedback control (Chlebek & Hanebeck, Sec. III)."""

    name = "ApproxCLF"
    models_the_filter = True
    keeps_trees = True

    def __init__(self, system: System, settings: ApproxCLFSettings | None = None, estimator: UKF | None = None,
                 components: int = 1):
        self.system = system
        self.settings = settings or ApproxCLFSettings()
        require_quadratic_cost(system, type(self).__name__)
        self.ukf = estimator.with_system(system) if estimator is not None else UKF(system)
        self.components = self.expected_components(components)
        self._branches = self.settings.measurement_rule.depth_branches(system.measurement_dim, self.components,
                                                                        self.settings.horizon)
        self._warm: Tensor | None = None  # [B, N, m] previous solution as a sequence
        self.optimizer(self._branches)  # refuses a tree too large for the optimizer
        chance = self.settings.chance
        if chance is not None and system.state_constraints is None:
            raise ValueError(f"{type(self).__name__}: a chance constraint (epsilon = {chance.epsilon}) needs a system "
                             "with state_constraints (A x <= b)")
        if chance is not None and chance.hypothesis_floor is not None and (
                self.components == 1 or self.settings.mixture == "dominant"):
            raise ValueError(f"{type(self).__name__}: chance.hypothesis_floor constrains the components of a mixture "
                             "belief, but this planner plans on a Gaussian (components = 1 or mixture = \"dominant\"); "
                             "leave it out")
        self._chance = None if chance is None else chance.penalty(system.state_constraints)
        self._compiling = self.settings.compile is True
        self._step: CompiledDepthStep | None = None
        self._chain: CompiledChain | None = None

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

    def _variables(self, branches) -> int:
        """T*m, the controls of one candidate's tree."""
        per_node = self.settings.horizon if self.settings.policy == "sequence" else \
            tree_control_count(self.settings.horizon, branches)
        return per_node * self.system.input_dim

    def optimizer(self, branches=None):
        """The optimizer object that plans with ``branches`` (default: the planner's) per node (L per depth): the setting's, or
        its fallback where the tree is too large for it. Raises where neither fits."""
        branches = self._branches if branches is None else branches
        try:
            return self.settings.optimizer.for_variables(self._variables(branches))
        except ValueError as error:
            raise ValueError(f"ApproxCLFSettings.optimizer: {error} (horizon {self.settings.horizon}, "
                             f"{spelled_branches(branches)} branches)") from None

    def reset(self) -> None:
        self._warm = None

    @property
    def dual(self) -> bool:
        """Dual unless it anticipates no measurement (OLF, or ``measurement_rule=NoMeasurement()``)."""
        return not isinstance(self.settings.measurement_rule, NoMeasurement)

    def branches(self) -> int | list[int] | None:
        """L per node, or L per depth where it varies (``FirstDepths``); None for a planner that does not branch."""
        return spelled_branches(self._branches) if self.dual else None

    def tree_nodes(self) -> int:
        return sum(tree_nodes(self.settings.horizon, self._branches))

    def check_size(self, batch: int) -> None:
        copies = self.optimizer().copies(self._variables(self._branches))  # e.g. Newton's stencil
        check_tree_size(self.settings.horizon, self._branches, batch * self.settings.candidates * copies,
                        self.system.state_dim, self.system.dtype, device=self.system.device, components=self.components,
                        penalty_beliefs=penalty_beliefs(getattr(self._chance, "prediction", None),
                                                        self.settings.measurement_rule, self.settings.horizon))

    @property
    def warm_start(self) -> Tensor | None:
        """[B, N, m] the previous solution shifted by one step (as a sequence), or None."""
        return self._warm

    # ------------------------------------------------------------------ pieces
    def _controls_for(self, sequence: Tensor, branches) -> Tensor:
        if self.settings.policy == "sequence":
            return sequence
        return sequence_to_tree(sequence, branches)

    def _evaluate(self, ukf: UKF, roots: Gaussian | GaussianMixture, controls: Tensor, k: int, gradient: bool,
                  penalty: ChancePenalty | None = None):
        """The ``TreeEvaluation`` of the controls [R, T, m] from the roots [R] at step k on ``ukf``'s model."""
        s = self.settings
        with torch.enable_grad() if gradient else torch.no_grad():
            leaf = controls.detach().requires_grad_(gradient)
            step = chain = None
            if self._compiling and ukf is self.ukf:  # the blended models of gamma < 1 are new per plan: eager
                chain = self._compiled_chain(roots, penalty)
                if chain is None and self._step is None:
                    self._step = CompiledDepthStep.shared(self.ukf, s.measurement_rule.at_depth(0))
                step = self._step
            if chain is not None:  # the tree in a compiled call per block of depths
                tree = chain(roots, leaf, k)
            else:
                tree = expand_tree(ukf, s.measurement_rule, roots, s.horizon, controls=leaf, start_step=k,
                                   aggregation=s.aggregation, stage_penalty=penalty, step=step)
            cost = tree.expected_cost
            ok = tree.valid & torch.isfinite(cost)
            grad = torch.autograd.grad(cost.sum(), leaf)[0] if gradient else None
        if grad is not None:
            ok = ok & torch.isfinite(grad).flatten(1).all(-1)
            grad = torch.where(ok[:, None, None], grad, torch.zeros_like(grad))
        return TreeEvaluation(cost.detach(), grad, ok, tree)

    def _compiled_chain(self, roots, penalty) -> CompiledChain | None:
        """The compiled chain that evaluates the exact model's trees from ``roots`` whole, where they are chains (one
        branch per node at every depth, no penalty); else None (the depth steps are compiled one by one)."""
        s = self.settings
        components = roots.components if isinstance(roots, GaussianMixture) else 1
        if penalty is not None or not CompiledChain.applies(s.measurement_rule, s.horizon, components,
                                                           self.system.measurement_dim):
            return None
        if self._chain is None:
            self._chain = CompiledChain.shared(self.ukf, s.measurement_rule, s.horizon, s.aggregation)
        return self._chain

    @property
    def compiled_parts(self) -> tuple:
        """What this planner has compiled so far: its ``CompiledChain`` and ``CompiledDepthStep``, where built."""
        return tuple(part for part in (self._chain, self._step) if part is not None)

    @property
    def compiled_calls(self) -> int:
        """Compiled calls of this planner's exact-model evaluations so far: N / block per chain evaluation
        (``CompiledChain``), one per depth of every other tree (``CompiledDepthStep``). Both are shared with the
        planners on the same system (and a chain's block with the chains of other horizons), whose calls count
        too: take differences."""
        return sum(part.calls for part in self.compiled_parts)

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

    def _model_ukf(self, terms: dict | None, k: int, gamma: float | Tensor, copies: int) -> UKF:
        """The filter on the blended model for roots repeated ``copies`` times each (the exact one at gamma = 1)."""
        if not isinstance(gamma, Tensor) and gamma == 1.0:
            return self.ukf
        if terms is None:
            raise ValueError("ApproxCLF: a gamma below 1 needs the homotopy's linearization (terms), none was given")
        if copies > 1:
            terms = {name: value.repeat_interleave(copies, 0) for name, value in terms.items()}
        return self.ukf.with_system(HomotopyModel(self.system, terms, k, gamma).system())

    def problem(self, roots, k: int, terms: dict | None = None, candidates: int | None = None,
                start: Tensor | None = None, until: float | None = None) -> TreeProblem:
        """The optimizers' problem for the roots [R] (``candidates`` consecutive rows per robot; default the
        setting) at step k, with the homotopy's linearization ``terms`` (None: gamma = 1 only). Rows whose
        ``start`` controls [R, T, m] equal an earlier candidate's of the same robot are marked duplicates."""
        K = candidates or self.settings.candidates
        R, device = roots.batch_shape[0], self.system.device
        groups = torch.arange(R, device=device) // K
        duplicates = torch.zeros(R, dtype=torch.bool, device=device) if start is None else \
            _duplicates(start, K)
        penalty = None if self._chance is None else self._chance.held_at(roots)
        return TreeProblem(self, roots, k, terms, penalty, groups, duplicates, until)

    def _augmented_lagrangian(self, problem: TreeProblem, controls: Tensor, optimizer):
        """``chance.iterations`` multiplier updates lambda <- max(0, lambda + rho g) at the node excesses g of the
        current controls [R, T, m], each followed by a solve at gamma = 1. Returns the last solve's result with
        the iterations of all solves, and the history of all."""
        total = torch.zeros(controls.shape[0], dtype=torch.int64, device=controls.device)
        history, gammas = (), ()
        result = None
        for _ in range(self.settings.chance.iterations):
            if problem.expired():  # the multiplier updates left are not done: no row has converged
                return None if result is None else replace(result, iterations=total, history=history,
                                                           history_gamma=gammas, expired=True,
                                                           converged=torch.zeros_like(result.converged))
            penalty = problem.penalty
            tree = problem.evaluate(controls).tree
            excess = [penalty.excess(belief, problem.k + d + 1) for d, belief in enumerate(tree.penalized)]
            problem = replace(problem, penalty=replace(penalty, multipliers=penalty.updated_multipliers(excess)),
                              duplicates=_duplicates(controls, self.settings.candidates))
            result = optimizer.minimize(problem, controls, [1.0])
            controls = result.controls
            total = total + result.iterations
            history, gammas = history + result.history, gammas + result.history_gamma
        return replace(result, iterations=total, history=history, history_gamma=gammas)

    def violation_probabilities(self, belief, controls: Tensor, k: int) -> list[Tensor]:
        """P(violation) [B, nodes_d] (d = 0..N-1) of every node's belief that the chance constraint is evaluated
        on (its predicted belief, or the belief its ``prediction`` names) under the tree
        controls [B, T, m] (or a sequence [B, N, m]) from ``belief`` [B] at step k; needs a chance constraint."""
        if self._chance is None:
            raise ValueError(f"{type(self).__name__}: violation_probabilities needs a chance constraint")
        tree = self._evaluate(self.ukf, belief, controls, k, gradient=False, penalty=self._chance.held_at(belief)).tree
        return [self._chance.probability(p, k + d + 1).squeeze(-1) for d, p in enumerate(tree.penalized)]

    # -------------------------------------------------------------------- plan
    def _plan(self, belief: Gaussian | GaussianMixture, k: int, until: float | None = None,
              keep_tree: bool = False) -> PlanResult:
        s, system = self.settings, self.system
        batch = check_belief_batch(belief, system.state_dim)
        belief = belief.detach()
        mixture = isinstance(belief, GaussianMixture)
        anchor = belief.dominant().mean if mixture else belief.mean  # where the LQG start is linearized
        branches = s.measurement_rule.depth_branches(system.measurement_dim, belief.components if mixture else 1,
                                                     s.horizon)
        optimizer = self.optimizer(branches)
        K = s.candidates
        sequences = candidate_sequences(system, anchor, k, s.horizon, K, s.linearization_passes, self._warm)
        rows = batch * K
        flat_sequences = sequences.reshape(rows, s.horizon, system.input_dim)
        roots = belief.repeat_interleave(K)
        terms = None  # the homotopy's linearization, needed only for gamma < 1
        schedule = s.schedule(mixture, optimizer)
        if any(gamma != 1.0 for gamma in schedule):
            states = nominal_rollout(system, anchor.repeat_interleave(K, 0), flat_sequences, k)
            terms = linearize_along(system, states, flat_sequences, k)

        start = self._controls_for(flat_sequences, branches)
        problem = self.problem(roots, k, terms, K, start, until)
        start_cost, _, start_ok, _ = problem.evaluate(start)
        result = optimizer.minimize(problem, start, schedule)
        more = None
        if self._chance is not None and s.chance.method == "augmented-lagrangian" and s.chance.iterations:
            more = self._augmented_lagrangian(problem, result.controls, optimizer)
            if more is None:  # the deadline came before the first multiplier update: the constraint is not solved
                result = replace(result, expired=True, converged=torch.zeros_like(result.converged))
        if more is not None:
            result = replace(more, iterations=result.iterations + more.iterations,
                             history=result.history + more.history,
                             history_gamma=result.history_gamma + more.history_gamma,
                             expired=result.expired or more.expired)
            # rank and report on one objective for every candidate: each candidate's multipliers are its own, and
            # -lambda^2 / (2 rho) would reward the ones that violated before; so the plain penalty (lambda = 0)
            cost, _, ok, _ = problem.evaluate(result.controls)
            result = replace(result, cost=cost, ok=ok)
            start_cost, _, start_ok, _ = problem.evaluate(start)
        elif result.expired and schedule[-1] == 1.0:  # stopped early, maybe below gamma = 1: the exact model
            cost, _, ok, _ = problem.evaluate(result.controls)    # ranks the candidates and guards the start
            result = replace(result, cost=cost, ok=ok)
        return self._choose(result, start, start_cost, start_ok, sequences, schedule, branches, belief, k, keep_tree)

    def _choose(self, result: OptimizerResult, start: Tensor, start_cost: Tensor, start_ok: Tensor,
                sequences: Tensor, schedule: list[float], branches, belief, k: int,
                keep_tree: bool = False) -> PlanResult:
        """The safeguard against a worse optimum than the start, then the cheapest valid candidate per robot
        (beliefs [B] at step k); with a chance constraint, what the chosen plan predicts it risks; with
        ``keep_tree``, each robot's ``PlanTree`` of the chosen controls on the exact model."""
        batch = belief.batch_shape[0]
        s, K = self.settings, self.settings.candidates
        controls, final_cost, final_ok = result.controls, result.cost, result.ok
        if schedule[-1] == 1.0:  # with gamma < 1 the optimized model is a different one
            keep_start = start_ok & (~final_ok | (start_cost < final_cost))
            controls = torch.where(keep_start[:, None, None], start, controls)
            final_cost = torch.where(keep_start, start_cost, final_cost)
            final_ok = final_ok | start_ok
        ranked = torch.where(final_ok, final_cost, torch.full_like(final_cost, float("inf"))).view(batch, K)
        best = ranked.argmin(-1)
        pick = torch.arange(batch, device=best.device) * K + best
        chosen = controls[pick]
        failed = ~final_ok.view(batch, K).any(-1)
        lqg_input = sequences[:, 0, 0]
        u = torch.where(failed[:, None], lqg_input, chosen[:, 0])
        sequence = tree_to_sequence(chosen, s.horizon, branches)
        self._warm = torch.cat([sequence[:, 1:], sequence[:, -1:]], dim=1).detach()  # shifted by one step

        status = torch.where(result.converged[pick], int(PlanStatus.CONVERGED), int(PlanStatus.MAX_ITERATIONS))
        if result.expired:
            status = torch.where(result.converged[pick], status, int(PlanStatus.DEADLINE))
        status = torch.where(failed, int(PlanStatus.NUMERICAL_FAILURE), status)
        history = torch.stack(result.history, dim=1)[pick] if result.history else None
        gammas = torch.tensor(result.history_gamma, dtype=torch.float64) if result.history else None
        violation = None
        if self._chance is not None:  # one more tree, of the chosen plans only, on the exact model
            evaluation = self._evaluate(self.ukf, belief, chosen, k, gradient=False, penalty=self._chance.held_at(belief))
            violation = self._chance.planned_violation(evaluation.tree, k)
            unknown = failed | ~evaluation.ok
            violation = torch.where(unknown[:, None], torch.full_like(violation, float("nan")), violation)
        trees = None
        if keep_tree:
            penalty = None if self._chance is None else self._chance.held_at(belief)
            with torch.no_grad():
                tree = expand_tree(self.ukf, s.measurement_rule, belief, s.horizon, controls=chosen, start_step=k,
                                   aggregation=s.aggregation, stage_penalty=penalty)
            trees = tuple(plan_trees(tree, self.ukf, s.measurement_rule, k, s.aggregation, ranked, best,
                                     CANDIDATE_KINDS[:K], controls=chosen, penalty=penalty, failed=failed))
        return PlanResult(input=self.system.clip_input(u), status=status, iterations=result.iterations[pick],
                          expected_cost=final_cost[pick], history=history, history_gamma=gammas, violation=violation,
                          trees=trees)


class OLF(ApproxCLF):
    """Open-loop feedback: ApproxCLF anticipating no future measurement (``NoMeasurement()``)."""

    name = "OLF"

    def __init__(self, system: System, settings: ApproxCLFSettings | None = None, estimator: UKF | None = None,
                 components: int = 1):
        settings = replace(settings or ApproxCLFSettings(), measurement_rule=NoMeasurement(), policy="sequence")
        super().__init__(system, settings, estimator, components)
