"""The second-order optimizers of the tree controls: projected Newton steps with a predictor-corrector along gamma.

``ProjectedNewton``: the tree controls are few (T*m = 8 at N = 8, L = 1), so a full Hessian per candidate is
affordable. It comes from finite differences (forward by default, or central) of the exact (autograd)
gradient: the T*m (or 2*T*m) perturbed copies of every candidate ride along as one more batch dimension,
so one batched forward + backward pass of the kernel gives the cost, the gradient and the Hessian of every
candidate at once (eager PyTorch at this size is bound by the number of ops, not their width). With the
gamma-perturbed copies it also gives d(gradient)/d(gamma).

``NewtonCG``, for trees whose Hessian is too large (Gauss-Hermite 3 at N = 5: 121 controls): the same
iteration, but each step is a truncated conjugate-gradient solve (``truncated_cg``) whose Hessian-vector
products are forward differences of the exact gradient along the CG direction, one gradient evaluation
each. (Double backward would give exact products, but it does not run through the compiled depth step.)

One Newton iteration, for all candidates at once:

1. the free variables: those not held at a bound by their gradient
   (Bertsekas' projected Newton, with an exact active set at the bounds);
2. "newton": the step d minimizing the quadratic model g'd + d'|H|d/2 over the box,
   on them (|H| takes the absolute value of each eigenvalue and floors the
   small ones, so an indefinite Hessian still gives a descent direction; a
   small primal active set holds the variables the step would push across
   a bound; the held variables do not move); "newton-cg": the truncated CG
   step on them, stopped at the first direction of non-positive curvature;
3. the full step u + d (projected on the box) is evaluated; where it fails
   the Armijo test, a batched backtracking line search on the projected path
   u(alpha) = P(u + alpha d), alpha in ``LINE_SEARCH``, takes one forward pass.

Between gammas the tangent of the solution path, du/dgamma = -H^-1 dg/dgamma
(on the free variables), predicts the next solution; the prediction is kept
only where it lowers the next gamma's cost, and Newton corrects it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from .base import ContinuationProblem, OptimizerResult, check_armijo, check_integer, check_positive

LINE_SEARCH = (1.0, 0.5, 0.25, 0.1, 0.025)
"""Step lengths tried along the projected Newton path, in one batched forward pass."""

EIGENVALUE_FLOOR = 1e-8
"""Eigenvalues of |H| below this times the largest are raised to it (a Levenberg-Marquardt-like floor)."""


@dataclass(frozen=True, eq=False)
class SecondOrder:
    """What one stencil evaluation returns for R candidates."""

    cost: Tensor
    """[R] expected cost at the controls."""
    grad: Tensor
    """[R, T, m] its exact gradient."""
    hess: Tensor | None
    """[R, D, D] Hessian, D = T*m (finite differences of the gradient, symmetrized); None for Newton-CG."""
    ok: Tensor
    """[R] bool: the candidate itself (the stencil's centre) evaluated to finite numbers."""
    grad_gamma: Tensor | None = None
    """[R, T, m] d(gradient)/d(gamma), if asked for."""
    hess_ok: Tensor | None = None
    """[R] bool: every copy of the stencil evaluated to finite numbers (the Hessian is usable); None: as ``ok``."""
    scale: Tensor | None = None
    """[R, T, m] Newton-CG's diagonal preconditioner at the controls (positive), if any."""


DIFFERENCES = ("central", "forward")


FIELDS = ("cost", "grad", "hess", "ok", "grad_gamma", "hess_ok", "scale")


def stencil(controls: Tensor, step: float, differences: str = "central") -> Tensor:
    """The controls [R, T, m] and their perturbations by +step (and, for central differences, -step) along each
    coordinate -> [R, 1 + 2D, T, m] (central) or [R, 1 + D, T, m] (forward)."""
    R, T, m = controls.shape
    eye = step * torch.eye(T * m, dtype=controls.dtype, device=controls.device).view(T * m, T, m)
    parts = [torch.zeros_like(eye[:1]), eye] + ([-eye] if differences == "central" else [])
    return controls.unsqueeze(1) + torch.cat(parts)


def stencil_size(variables: int, differences: str = "central") -> int:
    """Copies per candidate of ``stencil``: 1 + 2D or 1 + D."""
    return 1 + (2 if differences == "central" else 1) * variables


def hessian_from_stencil(grads: Tensor, step: float, differences: str = "central") -> Tensor:
    """Gradients at the stencil points [R, stencil_size, T, m] -> symmetric Hessian [R, D, D]: central differences
    (error O(step^2)) or forward differences (O(step), half the copies)."""
    R, S, T, m = grads.shape
    D = T * m
    plus = grads[:, 1:D + 1].reshape(R, D, D)
    if differences == "central":
        hess = (plus - grads[:, D + 1:2 * D + 1].reshape(R, D, D)) / (2.0 * step)  # row j: d(grad)/d(u_j)
    else:
        hess = (plus - grads[:, :1].reshape(R, 1, D)) / step
    return 0.5 * (hess + hess.mT)


def free_variables(controls: Tensor, grad: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """[R, T, m] bool: False where a variable sits at a bound and its gradient pushes it outward."""
    at_lower = (controls <= lower) & (grad > 0)
    at_upper = (controls >= upper) & (grad < 0)
    return ~(at_lower | at_upper)


def absolute_hessian(hess: Tensor) -> Tensor:
    """|H| [R, D, D]: H with each eigenvalue replaced by its absolute value, the small ones floored; positive definite."""
    values, vectors = torch.linalg.eigh(hess)
    size = values.abs()
    size = size.clamp_min(EIGENVALUE_FLOOR * size.amax(-1, keepdim=True).clamp_min(torch.finfo(hess.dtype).tiny))
    return (vectors * size.unsqueeze(-2)) @ vectors.mT


def _solve_free(vector: Tensor, matrix: Tensor, free: Tensor) -> Tensor:
    """-M_FF^-1 v_F on the free variables, 0 elsewhere; vector, free [R, D], matrix [R, D, D] positive definite."""
    v = torch.where(free, vector, torch.zeros_like(vector))
    both = free.unsqueeze(-1) & free.unsqueeze(-2)
    reduced = torch.where(both, matrix, torch.zeros_like(matrix)) + torch.diag_embed((~free).to(matrix.dtype))
    factor, _ = torch.linalg.cholesky_ex(reduced)
    direction = -torch.cholesky_solve(v.unsqueeze(-1), factor).squeeze(-1)
    return torch.where(free, direction, torch.zeros_like(direction))


FACE_PASSES = 8
"""Active-set passes of the step's box-constrained quadratic model (hold crossing variables, release held ones)."""


def newton_direction(vector: Tensor, hess: Tensor, free: Tensor, controls: Tensor | None = None,
                     lower: Tensor | None = None, upper: Tensor | None = None) -> Tensor:
    """The Newton step on the free variables, 0 on the others. vector, free [R, T, m], hess [R, D, D].

    Without bounds: -|H_FF|^-1 v_F. With ``controls`` and the bounds, the step minimizes the quadratic
    model v'd + d'|H|d/2 over the box by a primal active set (up to ``FACE_PASSES`` passes): variables
    whose step would cross a bound are held at it, and a held variable whose model gradient points back
    inside is released. So the projection does not spoil the step where bounds couple the variables.
    """
    shape, R = vector.shape, vector.shape[0]
    v, f = vector.reshape(R, -1), free.reshape(R, -1)
    matrix = absolute_hessian(hess)
    direction = _solve_free(v, matrix, f)
    if controls is None:
        return direction.view(shape)
    u = controls.reshape(R, -1)
    low, up = lower.expand_as(controls).reshape(R, -1) - u, upper.expand_as(controls).reshape(R, -1) - u
    at_low, at_up = torch.zeros_like(f), torch.zeros_like(f)  # variables held at their lower / upper bound
    for _ in range(FACE_PASSES):
        crossing_low = f & ~at_low & ~at_up & (direction < low)
        crossing_up = f & ~at_low & ~at_up & (direction > up)
        slope = v + (matrix @ direction.unsqueeze(-1)).squeeze(-1)  # the model's gradient at the step
        release = (at_low & (slope < 0)) | (at_up & (slope > 0))  # it pushes the variable back inside
        if not bool((crossing_low | crossing_up | release).any()):
            break
        at_low, at_up = (at_low | crossing_low) & ~release, (at_up | crossing_up) & ~release
        held = at_low | at_up
        held_step = torch.where(at_low, low, torch.where(at_up, up, torch.zeros_like(u)))
        coupled = (matrix @ held_step.unsqueeze(-1)).squeeze(-1)
        direction = torch.where(held, held_step, _solve_free(v + coupled, matrix, f & ~held))
    # the passes may not settle (they add every crossing variable at once): keep the step inside the box, and
    # never worse on the model than the plain projected step
    def model(d):
        return (v * d).sum(-1) + 0.5 * (d * (matrix @ d.unsqueeze(-1)).squeeze(-1)).sum(-1)
    inside = torch.maximum(torch.minimum(direction, up), low)
    projected = torch.maximum(torch.minimum(_solve_free(v, matrix, f), up), low)
    direction = torch.where((model(inside) <= model(projected)).unsqueeze(-1), inside, projected)
    return direction.view(shape)


FORCING_CAP = 0.5
"""The largest forcing term eta of ``truncated_cg``: the first Newton step's CG solve cuts the residual by at least this."""
CURVATURE_FLOOR = 1e-12
"""Truncated CG stops where the curvature p'Hp of its direction is at most this times |p|^2 (not positive)."""


def truncated_cg(vector: Tensor, product: Callable[[Tensor], Tensor], free: Tensor, iterations: int,
                 scale: Tensor | None = None, reference: Tensor | None = None) -> Tensor:
    """The Newton-CG step on the free variables, 0 on the others: preconditioned conjugate gradients on
    H_FF d = -v_F for every row at once, truncated (Nocedal & Wright, Algorithm 7.1) where

    - the residual falls below eta |v_F|, eta = min(FORCING_CAP, sqrt(|v_F| / reference)) (an inexact Newton step,
      superlinear near the optimum; relative to ``reference`` [R], e.g. the gradient's size where the solve
      started, so that it does not depend on the units of the cost; None: eta = min(0.5, sqrt|v_F|), the
      textbook form),
    - a direction of non-positive curvature appears (the step so far is kept; on the first CG step the
      preconditioned steepest descent step -v_F / scale is taken, so the result is always a descent direction), or
    - ``iterations`` products were spent.

    vector, free [R, T, m]; ``product(p [R, T, m]) -> H p [R, T, m]`` (one Hessian-vector product per row);
    ``scale`` (broadcasting to [R, T, m], positive): a diagonal preconditioner, the expected size of H's diagonal
    (ApproxCLF: each node's path probability, by which its control's curvature is scaled); None: the identity.
    """
    if iterations < 1:
        raise ValueError(f"truncated_cg: iterations must be >= 1, got {iterations}")
    shape, R = vector.shape, vector.shape[0]
    mask = free.reshape(R, -1)
    masked = lambda t: torch.where(mask, t, torch.zeros_like(t))  # noqa: E731
    inverse = torch.ones_like(vector) if scale is None else 1.0 / scale.expand(shape)
    inverse = inverse.reshape(R, -1)
    g = masked(vector.reshape(R, -1))
    norm = g.norm(dim=-1)
    relative = norm if reference is None else norm / reference.clamp_min(torch.finfo(g.dtype).tiny)
    tolerance = torch.minimum(torch.full_like(norm, FORCING_CAP), relative.sqrt()) * norm
    step = torch.zeros_like(g)
    residual = -g  # of H d = -g at d = 0
    preconditioned = inverse * residual
    direction = preconditioned.clone()
    inner = (residual * preconditioned).sum(-1)
    active = norm > 0
    for index in range(iterations):
        curved = masked(product(direction.view(shape)).reshape(R, -1))
        curvature = (direction * curved).sum(-1)
        flat = active & (curvature <= CURVATURE_FLOOR * (direction * direction).sum(-1))
        if index == 0:
            step = torch.where(flat.unsqueeze(-1), direction, step)
        active = active & ~flat
        alpha = torch.where(active, inner / torch.where(active, curvature, torch.ones_like(curvature)),
                            torch.zeros_like(curvature))
        step = step + alpha.unsqueeze(-1) * direction
        residual = residual - alpha.unsqueeze(-1) * curved
        active = active & (residual.norm(dim=-1) > tolerance)
        if not bool(active.any()):
            break
        preconditioned = inverse * residual
        new_inner = (residual * preconditioned).sum(-1)
        beta = new_inner / inner.clamp_min(torch.finfo(g.dtype).tiny)
        direction = preconditioned + beta.unsqueeze(-1) * direction
        inner = new_inner
    return step.view(shape)


def projected_gradient_norm(controls: Tensor, grad: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """[R] ||u - P(u - g)||: zero exactly at a KKT point of the box-constrained problem."""
    projected = torch.maximum(torch.minimum(controls - grad, upper), lower)
    return (controls - projected).flatten(1).norm(dim=-1)


Evaluate = Callable[[Tensor, float, bool, Tensor], SecondOrder]
"""(controls [r, T, m], gamma, with d/dgamma, rows [r]) -> SecondOrder of those rows."""
EvaluateCost = Callable[[Tensor, float, Tensor], tuple[Tensor, Tensor]]
"""(controls [r, A, T, m], gamma, rows [r]) -> cost [r, A], ok [r, A] (forward only)."""
Product = Callable[[Tensor, Tensor, Tensor, float, Tensor], Tensor]
"""(controls [r, T, m], their gradient [r, T, m], vectors p [r, T, m], gamma, rows [r]) -> H p [r, T, m]."""


def _scatter(full: SecondOrder, rows: Tensor, part: SecondOrder) -> SecondOrder:
    """``full`` with the evaluation of ``rows`` [r] (indices) replaced by ``part``."""
    def put(x, y):
        if x is None or y is None:
            return None
        x = x.clone()
        x[rows] = y
        return x
    return SecondOrder(*(put(getattr(full, f), getattr(part, f)) for f in FIELDS))


def newton_continuation(evaluate: Evaluate, evaluate_cost: EvaluateCost, controls: Tensor, schedule: list[float],
                        lower: Tensor, upper: Tensor, *, iterations: int, tolerance: float, armijo: float,
                        predictor: bool = True, groups: Tensor | None = None, margin: float | None = None,
                        skip: Tensor | None = None, product: Product | None = None,
                        cg_iterations: int = 20, expired: Callable[[], bool] | None = None) -> OptimizerResult:
    """Projected Newton at each gamma of ``schedule``, with the tangent predictor between gammas.

    Only the rows still iterating are evaluated. With ``groups [R]`` (the robot of each candidate row) and a
    ``margin``, a candidate whose cost exceeds its robot's best by more than ``margin`` times that cost stops
    iterating after each iteration (multi-start candidates that are dominated drop out). Rows marked in
    ``skip [R]`` (e.g. a candidate that duplicates another) never iterate. Each iteration evaluates the stencil at the full Newton
    step u + d; the rows where that step fails the Armijo test try the shorter steps of ``LINE_SEARCH``
    in one forward pass and are evaluated again where they land.

    ``evaluate(controls [r, T, m], gamma, tangent, rows [r])`` and ``evaluate_cost(controls [r, A, T, m], gamma,
    rows [r])`` evaluate the candidates ``rows`` (indices into the R rows). With ``product`` (Newton-CG) the
    evaluations carry no Hessian: every Newton step (and the tangent) is a ``truncated_cg`` solve of at most
    ``cg_iterations`` Hessian-vector products. ``expired()`` (the plan's deadline) is asked before every
    iteration; once it is true the optimizer stops where it is. The result's cost is at the last gamma reached,
    its iterations are Newton iterations.
    """
    project = lambda u: torch.maximum(torch.minimum(u, upper), lower)  # noqa: E731
    R = controls.shape[0]
    everyone = torch.arange(R, device=controls.device)
    shorter = torch.tensor(LINE_SEARCH[1:], dtype=controls.dtype, device=controls.device)
    total = torch.zeros(R, dtype=torch.int64, device=controls.device)
    history, history_gamma = [], []
    last, stopped = None, False
    for index, gamma in enumerate(schedule):
        next_gamma = schedule[index + 1] if index + 1 < len(schedule) else None
        tangent = predictor and next_gamma is not None and next_gamma != gamma
        last = evaluate(controls, gamma, tangent, everyone)
        active = last.ok.clone() if skip is None else last.ok & ~skip
        start_free = free_variables(controls, last.grad, lower, upper)  # the CG forcing term's unit: [R]
        start_norm = torch.where(start_free, last.grad, torch.zeros_like(last.grad)).flatten(1).norm(dim=-1)
        for _ in range(iterations):
            hess_ok = last.ok if last.hess_ok is None else last.hess_ok
            active = active & last.ok & hess_ok & (projected_gradient_norm(controls, last.grad, lower, upper) > tolerance)
            if not bool(active.any()):
                break
            if expired is not None and expired():
                stopped = True
                break
            rows = torch.nonzero(active).flatten()
            u, grad, cost = controls[rows], last.grad[rows], last.cost[rows]
            free = free_variables(u, grad, lower, upper)
            if product is None:
                direction = newton_direction(grad, last.hess[rows], free, u, lower, upper)
            else:
                scale = None if last.scale is None else last.scale[rows]
                direction = truncated_cg(grad, lambda p: product(u, grad, p, gamma, rows), free, cg_iterations, scale,
                                         start_norm[rows])
            full = project(u + direction)
            trial = evaluate(full, gamma, tangent, rows)
            predicted = (grad * (full - u)).flatten(1).sum(-1)
            accept = trial.ok & (predicted < 0) & (trial.cost <= cost + armijo * predicted)
            new = torch.where(accept[:, None, None], full, u)
            moved = accept.clone()
            if not bool(accept.all()):  # backtrack along the projected path for the rows that failed
                back = torch.nonzero(~accept).flatten()
                trials = project(u[back].unsqueeze(1) + shorter[:, None, None] * direction[back].unsqueeze(1))
                trial_cost, trial_ok = evaluate_cost(trials, gamma, rows[back])
                decrease = (grad[back].unsqueeze(1) * (trials - u[back].unsqueeze(1))).flatten(2).sum(-1)
                short = trial_ok & (decrease < 0) & (trial_cost <= cost[back].unsqueeze(1) + armijo * decrease)
                took = short.any(-1)
                if bool(took.any()):
                    landed = back[took]
                    new[landed] = trials[took, short[took].to(torch.int64).argmax(-1)]
                    moved[landed] = True
                    trial = _scatter(trial, landed, evaluate(new[landed], gamma, tangent, rows[landed]))
            stepped = rows[moved]
            last = _scatter(last, stepped, SecondOrder(*(None if getattr(trial, f) is None else getattr(trial, f)[moved]
                                                         for f in FIELDS)))
            controls = controls.clone()
            controls[stepped] = new[moved]
            total = total + active.long()
            history.append(torch.where(active, last.cost, torch.full_like(last.cost, float("nan"))))
            history_gamma.append(gamma)
            active[rows[~moved]] = False  # a row that found no descent stops
            if groups is not None and margin is not None:
                best = torch.full((int(groups.max()) + 1,), float("inf"), dtype=last.cost.dtype, device=groups.device)
                best = best.scatter_reduce(0, groups, torch.where(last.ok, last.cost, torch.inf), "amin")
                active = active & (last.cost <= best[groups] + margin * best[groups].abs())
        if stopped:
            break
        if tangent:  # predict the solution at the next gamma; keep it where it lowers that gamma's cost
            free = free_variables(controls, last.grad, lower, upper)
            if product is None:
                slope = newton_direction(last.grad_gamma, last.hess, free)
            else:
                slope = truncated_cg(last.grad_gamma, lambda p: product(controls, last.grad, p, gamma, everyone), free,
                                     cg_iterations, last.scale,  # a prediction: half the right-hand side's residual
                                     last.grad_gamma.flatten(1).norm(dim=-1))
            predicted = project(controls + (next_gamma - gamma) * slope)
            pair_cost, pair_ok = evaluate_cost(torch.stack([controls, predicted], 1), next_gamma, everyone)
            better = pair_ok[:, 1] & (~pair_ok[:, 0] | (pair_cost[:, 1] < pair_cost[:, 0]))
            controls = torch.where(better[:, None, None], predicted, controls)
    converged = last.ok & (projected_gradient_norm(controls, last.grad, lower, upper) <= tolerance)
    if stopped and index + 1 < len(schedule):  # stopped before the last gamma: nothing has converged on that model
        converged = torch.zeros_like(converged)
    return OptimizerResult(controls, last.cost, last.ok, total, converged, tuple(history), tuple(history_gamma),
                           expired=stopped)


def _check_newton(owner: str, settings) -> None:
    check_integer(owner, "iterations", settings.iterations, 0)
    check_positive(owner, "tolerance", settings.tolerance)
    check_armijo(owner, settings.armijo)
    if settings.hessian_step is not None:
        check_positive(owner, "hessian_step", settings.hessian_step)
    if not isinstance(settings.predictor, bool):
        raise ValueError(f"{owner}.predictor: must be true or false, got {settings.predictor!r}")
    if settings.dominance_margin is not None and (isinstance(settings.dominance_margin, bool)
                                                  or not settings.dominance_margin >= 0):
        raise ValueError(f"{owner}.dominance_margin: must be >= 0 or None, got {settings.dominance_margin!r}")
    if settings.continuation_steps is not None:
        check_integer(owner, "continuation_steps", settings.continuation_steps, 0)


def _newton_steps(settings, mixture: bool) -> int:
    if settings.continuation_steps is not None:
        return settings.continuation_steps
    return 1 if mixture else 0


@dataclass(frozen=True)
class NewtonCG:
    """Projected Newton whose steps are truncated conjugate-gradient solves on Hessian-vector products (forward
    differences of the exact gradient, one gradient evaluation each), for trees too large for a Hessian."""

    iterations: int = 6
    """Newton iterations per gamma."""
    cg_iterations: int = 20
    """The most conjugate-gradient steps (Hessian-vector products) per Newton step."""
    tolerance: float = 1e-7
    """A row stops when its projected gradient is shorter than this."""
    armijo: float = 1e-4
    """Sufficient-decrease constant of the line search."""
    hessian_step: float | None = None
    """The forward-difference step of the products and of d/dgamma, in input units; None: 1e-5 in float64, 3e-4
    in float32."""
    predictor: bool = True
    """Predict the next gamma's solution along the tangent du/dgamma."""
    dominance_margin: float | None = None
    """A candidate more than this fraction above its robot's best candidate stops iterating (None: never)."""
    continuation_steps: int | None = None
    """Gamma steps where the planner's settings leave the schedule open; None: 0 (gamma = 1 alone) on a Gaussian
    belief, 1 (gamma 0, then 1) on a mixture, where gamma = 1 alone more often ends in a worse local optimum."""

    def __post_init__(self) -> None:
        _check_newton("NewtonCG", self)
        check_integer("NewtonCG", "cg_iterations", self.cg_iterations, 1)

    def default_continuation_steps(self, mixture: bool) -> int:
        return _newton_steps(self, mixture)

    def for_variables(self, variables: int) -> NewtonCG:
        """The optimizer of a tree with ``variables`` controls per candidate: this one, for any size."""
        return self

    def copies(self, variables: int) -> int:
        return 3  # the controls, and the tangent's two gamma copies

    def step(self, dtype: torch.dtype) -> float:
        """The finite-difference step in input units."""
        if self.hessian_step is not None:
            return self.hessian_step
        return 1e-5 if dtype == torch.float64 else 3e-4

    def minimize(self, problem: ContinuationProblem, controls: Tensor, schedule: list[float]) -> OptimizerResult:
        step = self.step(problem.dtype)
        evaluate, evaluate_cost = problem.second_order(step, None)
        return newton_continuation(evaluate, evaluate_cost, controls, schedule, problem.lower, problem.upper,
                                   iterations=self.iterations, tolerance=self.tolerance, armijo=self.armijo,
                                   predictor=self.predictor, groups=problem.groups, margin=self.dominance_margin,
                                   skip=problem.duplicates, product=problem.hessian_product(step),
                                   cg_iterations=self.cg_iterations, expired=problem.expired)


class _Shared:
    """The default of ``ProjectedNewton.fallback``: a NewtonCG with the ProjectedNewton's shared fields."""

    def __repr__(self) -> str:
        return "NewtonCG(<the shared fields>)"


SHARED = _Shared()
SHARED_FIELDS = ("iterations", "tolerance", "armijo", "hessian_step", "predictor", "dominance_margin",
                 "continuation_steps")
"""The fields a ProjectedNewton passes on to the NewtonCG fallback it builds."""


@dataclass(frozen=True)
class ProjectedNewton:
    """Projected Newton with a finite-difference Hessian per candidate and the tangent predictor between gammas;
    above ``max_variables`` tree controls it hands the plan to ``fallback``."""

    iterations: int = 6
    """Newton iterations per gamma."""
    tolerance: float = 1e-7
    """A row stops when its projected gradient is shorter than this."""
    armijo: float = 1e-4
    """Sufficient-decrease constant of the line search."""
    hessian_step: float | None = None
    """The finite-difference step of the Hessian and of d/dgamma, in input units; None: 1e-5 in float64, and in
    float32 3e-4 (forward differences) or 3e-3 (central)."""
    differences: str = "forward"
    """"forward" (T*m + 1 copies of every candidate's tree) or "central" (2 T*m + 1, error O(step^2))."""
    predictor: bool = True
    """Predict the next gamma's solution along the tangent du/dgamma."""
    max_variables: int = 64
    """The most tree controls T*m per candidate (the Hessian is T*m x T*m, the stencil T*m + 1 or 2 T*m + 1
    copies of the tree)."""
    dominance_margin: float | None = None
    """A candidate more than this fraction above its robot's best candidate stops iterating (None: never)."""
    continuation_steps: int | None = None
    """Gamma steps where the planner's settings leave the schedule open; None: 0 (gamma = 1 alone) on a Gaussian
    belief, 1 (gamma 0, then 1) on a mixture, where gamma = 1 alone more often ends in a worse local optimum."""
    fallback: NewtonCG | None = SHARED
    """The optimizer of trees above ``max_variables``; None: such a tree is refused. Left out: ``NewtonCG`` with this
    optimizer's iterations, tolerance, armijo, hessian_step, predictor, dominance_margin and continuation_steps."""

    def __post_init__(self) -> None:
        _check_newton("ProjectedNewton", self)
        check_integer("ProjectedNewton", "max_variables", self.max_variables, 1)
        if self.differences not in DIFFERENCES:
            raise ValueError(f"ProjectedNewton.differences: expected one of {DIFFERENCES}, got {self.differences!r}")
        if self.fallback is SHARED:
            object.__setattr__(self, "fallback", NewtonCG(**{name: getattr(self, name) for name in SHARED_FIELDS}))
        if self.fallback is not None and not isinstance(self.fallback, NewtonCG):
            raise ValueError(f"ProjectedNewton.fallback: expected NewtonCG(...) or None, got {self.fallback!r}")

    def for_variables(self, variables: int):
        """The optimizer of a tree with ``variables`` controls per candidate: this one, or its fallback."""
        if variables <= self.max_variables:
            return self
        if self.fallback is None:
            raise ValueError(f"ProjectedNewton needs a {variables} x {variables} Hessian per candidate here, more "
                             f"than max_variables = {self.max_variables}; give it a fallback (NewtonCG), use "
                             "GradientDescent, a smaller tree, or raise the limit")
        return self.fallback

    def default_continuation_steps(self, mixture: bool) -> int:
        return _newton_steps(self, mixture)

    def copies(self, variables: int) -> int:
        return stencil_size(variables, self.differences) + 2  # the stencil, and the tangent's two gamma copies

    def step(self, dtype: torch.dtype) -> float:
        """The finite-difference step in input units."""
        if self.hessian_step is not None:
            return self.hessian_step
        return 1e-5 if dtype == torch.float64 else (3e-4 if self.differences == "forward" else 3e-3)

    def minimize(self, problem: ContinuationProblem, controls: Tensor, schedule: list[float]) -> OptimizerResult:
        evaluate, evaluate_cost = problem.second_order(self.step(problem.dtype), self.differences)
        return newton_continuation(evaluate, evaluate_cost, controls, schedule, problem.lower, problem.upper,
                                   iterations=self.iterations, tolerance=self.tolerance, armijo=self.armijo,
                                   predictor=self.predictor, groups=problem.groups, margin=self.dominance_margin,
                                   skip=problem.duplicates, expired=problem.expired)
