"""The system model x_{k+1} = f(x_k, u_k, k) + w_k,  y_k = h(x_k, k) + v_k."""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from typing import Callable, Union

import torch
from torch import Tensor

from .._validate import as_tensor, check_finite, check_shape, check_spd
from .cost import Cost

Dynamics = Callable[[Tensor, Tensor, int], Tensor]     # (x [..., n], u [..., m], k) -> [..., n]
Measurement = Callable[[Tensor, int], Tensor]          # (x [..., n], k) -> [..., p]
NoiseModel = Callable[[Tensor, int], Tensor]           # (mean [..., n], k) -> cov [..., d, d]
Noise = Union[Tensor, NoiseModel]


@dataclass(frozen=True)
class ReferenceResults:
    """Published numbers to print beside ours (e.g. a paper's table)."""

    source: str
    """Where they come from, e.g. "Chlebek & Hanebeck, Table I"."""
    runs: int
    """Monte Carlo runs behind the published stop counts."""
    costs: dict
    """method label prefix -> published cost."""
    stops: dict
    """method label prefix -> published safety stops (of ``runs``)."""
    baseline: str
    """The method the published ratios are taken against."""


@dataclass(frozen=True)
class Scenario:
    """What the reports need to know about a system besides its model.

    Experiment, results and plotting code read only this, so they never name
    a particular system.
    """

    plotted_state: int = 0
    """Index of the state component drawn in the trajectory figures."""
    state_label: str = "x"
    """Axis label of that component (with its unit)."""
    plotted_input: int = 0
    """Index of the input component kept in the result files' trajectories."""
    safety_limits: tuple[float, float] | None = None
    """(lower, upper) of the plotted state, drawn dashed; runs beyond them are counted as limit stops."""
    walls: tuple[float, float] | None = None
    """(lower, upper) obstacles of the plotted state, drawn as grey bands."""
    limit_stop_label: str | None = None
    """If set, tables list the runs that passed ``safety_limits`` under this heading beside the
    system's own safety stops (useful when ``is_safe`` checks something else, e.g. a footprint)."""
    cost_description: str = ""
    """How the realized cost is defined, in words, for the tables."""
    notes: tuple[str, ...] = ()
    """Paragraphs printed under Table I."""
    reference: ReferenceResults | None = None
    """Published numbers to compare with, if any."""
    input_set: tuple[tuple[float, ...], ...] | None = None
    """The finite input set of discrete planners; None means 5 levels per input between the bounds."""
    probe_belief: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    """(mean [n], variances [n]) of the belief used to illustrate one measurement update; None: the initial belief."""
    planning_model: object | None = None
    """The System that planners and the estimator use instead of this one (an equivalent, faster model), or None."""

    def check(self, state_dim: int, input_dim: int) -> None:
        """Raise ValueError naming the field if the description does not fit an n-state, m-input system."""
        for name, index, size in [("plotted_state", self.plotted_state, state_dim), ("plotted_input", self.plotted_input, input_dim)]:
            if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < size:
                raise ValueError(f"Scenario.{name}: must be an index in 0..{size - 1}, got {index!r}")
        for name in ("safety_limits", "walls"):
            pair = getattr(self, name)
            if pair is not None and (len(pair) != 2 or not float(pair[0]) < float(pair[1])):
                raise ValueError(f"Scenario.{name}: must be (lower, upper) with lower < upper, got {pair!r}")
        if self.input_set is not None and (len(self.input_set) == 0 or any(len(u) != input_dim for u in self.input_set)):
            raise ValueError(f"Scenario.input_set: must be a non-empty list of inputs with {input_dim} values each, "
                             f"got {self.input_set!r}")
        if self.probe_belief is not None and (len(self.probe_belief) != 2 or any(len(v) != state_dim for v in self.probe_belief)):
            raise ValueError(f"Scenario.probe_belief: must be (mean [{state_dim}], variances [{state_dim}]), "
                             f"got {self.probe_belief!r}")
        if self.planning_model is not None and not isinstance(self.planning_model, System):
            raise ValueError(f"Scenario.planning_model: expected a System, got {type(self.planning_model).__name__}")
        if self.planning_model is not None and (self.planning_model.state_dim, self.planning_model.input_dim) != (
                state_dim, input_dim):
            raise ValueError("Scenario.planning_model: its state and input dimensions differ from the system's")

    def to_dict(self) -> dict:
        """A JSON-ready record (without the planning model)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "planning_model"}
        out["reference"] = None if self.reference is None else dataclasses.asdict(self.reference)
        return out


ConstraintFunction = Callable[[int], tuple]               # k -> (A [c, n], b [c])


FEASIBILITY_SUBSETS = 5000
"""``feasible`` enumerates at most this many row subsets; beyond, it does not decide."""


def feasible(A: Tensor, b: Tensor) -> bool | None:
    """Whether some x satisfies A x <= b (A [c, n], b [c]); None where there are too many rows to decide.

    Exact for small c: on the row space of A (rank r) the polyhedron has a vertex if it is not empty, and a
    vertex solves r of the rows with equality, so it is enough to try every such basic solution."""
    A, b = A.detach().double().cpu(), b.detach().double().cpu()
    _, singular, vh = torch.linalg.svd(A, full_matrices=False)
    rank = int((singular > 1e-12 * singular.max()).sum())
    reduced = A @ vh[:rank].mT  # [c, r], full column rank: the polyhedron in these coordinates is pointed
    if math.comb(A.shape[0], rank) > FEASIBILITY_SUBSETS:
        return None
    tolerance = 1e-9 * (1.0 + b.abs())
    for rows in itertools.combinations(range(A.shape[0]), rank):
        square = reduced[list(rows)]
        if abs(float(torch.linalg.det(square))) <= 1e-12 * float(square.norm(dim=-1).prod()):
            continue  # parallel rows: no vertex there
        z = torch.linalg.solve(square, b[list(rows)])
        if bool((reduced @ z <= b + tolerance).all()):
            return True
    return False


@dataclass(frozen=True, eq=False)
class StateConstraints:
    """Linear half-spaces on the state, ``A x <= b``: ``A [c, n]`` and ``b [c]``, fixed or time-variant.

    Give ``A`` and ``b``, or ``function(k) -> (A, b)`` (its shapes are checked at k = 0 when the system is
    built). ``System`` builds this from ``state_constraints=(A, b)`` or ``state_constraints=function``.
    """

    A: Tensor | None = None
    """[c, n] the half-spaces' normals (rows), for time-invariant constraints."""
    b: Tensor | None = None
    """[c] their offsets."""
    function: ConstraintFunction | None = None
    """k -> (A [c, n], b [c]), for time-variant constraints."""

    @classmethod
    def build(cls, value, n: int, dtype: torch.dtype, device=None) -> "StateConstraints":
        """From ``(A, b)``, a callable or a ``StateConstraints``, checked against the state dimension n."""
        if isinstance(value, StateConstraints):
            value = value.function or (value.A, value.b)
        if isinstance(value, dict):  # a scenario file's inline table {A = [[...]], b = [...]}
            if set(value) != {"A", "b"}:
                raise ValueError(f"System.state_constraints: a table needs exactly the keys A and b, got {sorted(value)}")
            value = (value["A"], value["b"])
        if callable(value):
            constraints = cls(function=value)
            constraints.at(0, n, dtype, device)  # the shapes, once, now
            return constraints
        if not isinstance(value, (tuple, list)) or len(value) != 2:
            raise ValueError("System.state_constraints: expected (A [c, n], b [c]) or a callable k -> (A, b), "
                             f"got {type(value).__name__}")
        A, b = cls._checked(*value, n, dtype, device, "System.state_constraints")
        return cls(A=A, b=b)

    @staticmethod
    def _checked(A, b, n: int, dtype, device, name: str) -> tuple[Tensor, Tensor]:
        A, b = as_tensor(A, f"{name} A", dtype, device), as_tensor(b, f"{name} b", dtype, device)
        if A.ndim != 2 or A.shape[1] != n or A.shape[0] < 1:
            raise ValueError(f"{name}: A must be [c, n={n}] with c >= 1, got {tuple(A.shape)}")
        check_shape(b, (A.shape[0],), f"{name} b")
        check_finite(A, f"{name} A")
        check_finite(b, f"{name} b")
        if (A.abs().sum(-1) == 0).any():
            raise ValueError(f"{name}: a row of A is zero (no half-space): {A.tolist()}")
        if feasible(A, b) is False:
            raise ValueError(f"{name}: no state satisfies A x <= b (A = {A.tolist()}, b = {b.tolist()}): every run "
                             "would violate it")
        return A, b

    def at(self, k: int, n: int | None = None, dtype=None, device=None) -> tuple[Tensor, Tensor]:
        """(A [c, n], b [c]) at step k (with ``n``: the function's output checked against the state dimension)."""
        if self.function is None:
            return self.A, self.b
        A, b = self.function(k)
        if n is not None:
            return self._checked(A, b, n, dtype, device, f"System.state_constraints({k})")
        A, b = torch.as_tensor(A, dtype=dtype or torch.float64), torch.as_tensor(b, dtype=dtype or torch.float64)
        if A.ndim != 2 or b.shape != A.shape[:1]:  # shapes only: this runs at every step of the planners
            raise ValueError(f"System.state_constraints({k}): expected A [c, n] and b [c], got {tuple(A.shape)} and "
                             f"{tuple(b.shape)}")
        return A, b

    def satisfied(self, x: Tensor, k: int) -> Tensor:
        """x [..., n] -> bool [...]: every half-space holds (A x <= b)."""
        A, b = self.at(k)
        A, b = A.to(dtype=x.dtype, device=x.device), b.to(dtype=x.dtype, device=x.device)
        return ((x @ A.mT) <= b).all(-1)


@dataclass(frozen=True, eq=False)
class System:
    """A stochastic nonlinear system with additive Gaussian noise.

    User functions are batched over leading dimensions and never loop over
    them. They must create any tensor on the device/dtype of their input.

    Validation runs at construction: shapes (``f`` and ``h`` are probed at the
    initial mean, unbatched and batched), symmetric positive definite noise
    and initial covariances, finite values, ``input_lower <= input_upper``.
    """

    dynamics: Dynamics
    """f(x [..., n], u [..., m], k) -> [..., n]; broadcasts x against u."""
    measure: Measurement
    """h(x [..., n], k) -> [..., p]."""
    process_noise: Noise
    """Q: covariance [n, n], or a callable (predicted mean [..., n], k) -> [..., n, n]."""
    measurement_noise: Noise
    """R: covariance [p, p] (a number for p = 1), or a callable (prior mean [..., n], k) -> [..., p, p]."""
    input_lower: Tensor
    """Lower input bounds [m]; -inf for none."""
    input_upper: Tensor
    """Upper input bounds [m]; +inf for none."""
    cost: Cost
    """Stage and terminal cost."""
    initial_mean: Tensor
    """Mean of the known initial density f_0 [n]; its dtype is the system's dtype."""
    initial_cov: Tensor
    """Covariance of f_0 [n, n]."""
    is_safe: Callable[[Tensor], Tensor] | None = None
    """Optional safety predicate on true states: x [..., n] -> bool [...]. None: the state constraints (if any)."""
    state_constraints: StateConstraints | tuple | ConstraintFunction | None = None
    """Linear half-spaces A x <= b that the state should keep: ``(A [c, n], b [c])``, a callable
    k -> (A, b), or a ``StateConstraints``. Chance-constrained planners keep P(violation) <= epsilon; the
    simulator records realized violations; ``safe`` falls back on them when ``is_safe`` is None."""
    name: str = "system"
    """Label used in results."""
    scenario: Scenario = Scenario()
    """What the reports need (plotted state, limits, walls, reference numbers, input set)."""
    symbolic_dynamics: Callable | None = None
    """Optional: the same dynamics as a CasADi expression, ``(x, u, k, ca) -> x_next`` for CasADi symbols x [n] and
    u [m] and the casadi module ``ca`` (so this stage does not import CasADi), for NMPC peers; None: none."""

    state_dim: int = field(init=False)
    input_dim: int = field(init=False)
    measurement_dim: int = field(init=False)

    def __post_init__(self) -> None:
        mean = self.initial_mean
        dtype = mean.dtype if isinstance(mean, Tensor) and mean.is_floating_point() else torch.float64
        device = mean.device if isinstance(mean, Tensor) else None
        convert = lambda value, name: as_tensor(value, f"System.{name}", dtype, device)  # noqa: E731
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731

        mean = convert(self.initial_mean, "initial_mean")
        if mean.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"System.initial_mean: dtype {mean.dtype} is not supported; use float32 or float64")
        if mean.ndim != 1:
            raise ValueError(f"System.initial_mean: expected shape [n], got {tuple(mean.shape)}")
        n = mean.shape[0]
        cov = convert(self.initial_cov, "initial_cov")
        check_finite(mean, "System.initial_mean")
        check_shape(cov, (n, n), "System.initial_cov")
        check_spd(cov, "System.initial_cov")

        lower = convert(self.input_lower, "input_lower").reshape(-1)
        upper = convert(self.input_upper, "input_upper").reshape(-1)
        m = lower.shape[0]
        check_shape(upper, (m,), "System.input_upper")
        check_finite(lower, "System.input_lower", allow_inf=True)
        check_finite(upper, "System.input_upper", allow_inf=True)
        if (lower > upper).any():
            raise ValueError(f"System.input_lower > System.input_upper: {lower.tolist()} > {upper.tolist()}")
        if (lower == math.inf).any() or (upper == -math.inf).any():
            raise ValueError(f"System.input_lower/input_upper: a bound at the wrong infinity leaves no input: "
                             f"lower {lower.tolist()}, upper {upper.tolist()}")

        for name, value in [("initial_mean", mean), ("initial_cov", cov), ("input_lower", lower),
                            ("input_upper", upper), ("state_dim", n), ("input_dim", m)]:
            set_(name, value)
        u0 = torch.zeros(m, dtype=dtype, device=device).clamp(lower, upper).nan_to_num(0.0)
        p = self._probe_functions(mean, u0)
        set_("measurement_dim", p)
        set_("process_noise", self._noise(self.process_noise, "process_noise", n, mean, convert))
        set_("measurement_noise", self._noise(self.measurement_noise, "measurement_noise", p, mean, convert))
        if not isinstance(self.scenario, Scenario):
            raise ValueError(f"System.scenario: expected a torchclf.Scenario, got {type(self.scenario).__name__}")
        self.scenario.check(n, m)
        if not isinstance(self.cost, Cost):
            raise ValueError(f"System.cost: expected a torchclf.Cost, got {type(self.cost).__name__}")
        self.cost.check_dimensions(n, m)
        self._probe_cost(mean, u0)
        if self.state_constraints is not None:
            set_("state_constraints", StateConstraints.build(self.state_constraints, n, dtype, device))
        if self.is_safe is not None:
            with torch.no_grad():
                safe = torch.as_tensor(self.is_safe(mean.expand(3, n)))
            if safe.shape != (3,) or safe.dtype != torch.bool:
                raise ValueError(f"System.is_safe: expected bool [...] for states [..., n], got "
                                 f"{safe.dtype} {tuple(safe.shape)} for [3, {n}]")

    def _probe_functions(self, x0: Tensor, u0: Tensor) -> int:
        """Evaluate f and h once unbatched and once batched; return p."""
        n = x0.shape[0]
        with torch.no_grad():
            x1 = self.dynamics(x0, u0, 0)
            xb = self.dynamics(x0.expand(3, n), u0.expand(3, -1), 0)
            y = self.measure(x0, 0)
            yb = self.measure(x0.expand(3, n), 0)
        for name, value, shape in [("dynamics", x1, (n,)), ("dynamics (batched)", xb, (3, n))]:
            if isinstance(value, Tensor) and value.dtype != x0.dtype:
                raise ValueError(f"System.{name}: f(x, u, k) returns {value.dtype} for x of {x0.dtype}; it must keep "
                                 "the state's dtype (the system's dtype is that of initial_mean)")
            if not isinstance(value, Tensor) or tuple(value.shape) != shape:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(f"System.{name}: f(x, u, k) must return shape {shape} for x of shape "
                                 f"{(n,) if len(shape) == 1 else (3, n)}, got {got}")
        if not isinstance(y, Tensor) or y.ndim != 1:
            raise ValueError(f"System.measure: h(x, k) must return shape [p] for x of shape [{n}], got "
                             f"{tuple(y.shape) if isinstance(y, Tensor) else type(y).__name__}")
        p = y.shape[0]
        if y.dtype != x0.dtype:
            raise ValueError(f"System.measure: h(x, k) returns {y.dtype} for x of {x0.dtype}; it must keep the "
                             "state's dtype (the system's dtype is that of initial_mean)")
        if not isinstance(yb, Tensor) or tuple(yb.shape) != (3, p):
            raise ValueError(f"System.measure (batched): expected shape (3, {p}) for x of shape (3, {n}), "
                             f"got {tuple(yb.shape) if isinstance(yb, Tensor) else type(yb).__name__}")
        check_finite(x1, "System.dynamics at the initial mean")
        check_finite(y, "System.measure at the initial mean")
        return p

    def _probe_cost(self, x0: Tensor, u0: Tensor) -> None:
        """The cost must work on the system's dtype and device (e.g. no float64 weights for a float32 system)."""
        try:
            with torch.no_grad():
                value = self.cost.stage(x0, u0, 0)
        except RuntimeError as error:
            raise ValueError(f"System.cost: fails on a {x0.dtype} state ({error}); build the cost with the "
                             f"system's dtype, e.g. QuadraticCost(..., dtype={x0.dtype})") from None
        if not isinstance(value, Tensor) or value.dtype != x0.dtype:
            got = value.dtype if isinstance(value, Tensor) else type(value).__name__
            raise ValueError(f"System.cost: stage cost is {got} for a {x0.dtype} state; build the cost with the "
                             f"system's dtype, e.g. QuadraticCost(..., dtype={x0.dtype})")

    @staticmethod
    def _noise(value, name: str, dim: int, mean: Tensor, convert) -> Noise:
        if callable(value) and not isinstance(value, Tensor):
            with torch.no_grad():
                probe = value(mean.expand(3, mean.shape[0]), 0)
            if isinstance(probe, Tensor) and probe.dtype != mean.dtype:
                raise ValueError(f"System.{name}(mean, k): returns {probe.dtype}, the system's dtype is {mean.dtype}")
            check_shape(probe, (3, dim, dim), f"System.{name}(mean [3, n], k)")
            check_spd(probe, f"System.{name}(mean, k)")
            return value
        cov = convert(value, name)
        if cov.ndim == 0:
            cov = cov.reshape(1, 1)
        check_shape(cov, (dim, dim), f"System.{name}")
        check_spd(cov, f"System.{name}")
        return cov

    # ----------------------------------------------------------------- helpers
    @property
    def dtype(self) -> torch.dtype:
        return self.initial_mean.dtype

    @property
    def device(self) -> torch.device:
        return self.initial_mean.device

    def process_cov(self, mean: Tensor, k: int) -> Tensor:
        """Q at the predicted mean [..., n] -> [..., n, n] (or [n, n] if constant)."""
        noise = self.process_noise
        return noise if isinstance(noise, Tensor) else noise(mean, k)

    def measurement_cov(self, mean: Tensor, k: int) -> Tensor:
        """R at the prior mean [..., n] -> [..., p, p] (or [p, p] if constant)."""
        noise = self.measurement_noise
        return noise if isinstance(noise, Tensor) else noise(mean, k)

    @property
    def model(self) -> "System":
        """The model planners and the estimator use: ``scenario.planning_model`` or this system."""
        return self.scenario.planning_model or self

    @property
    def has_safety_check(self) -> bool:
        """True if ``safe`` can say anything (an ``is_safe`` predicate or state constraints)."""
        return self.is_safe is not None or self.state_constraints is not None

    def safe(self, x: Tensor, k: int) -> Tensor:
        """x [..., n] -> bool [...]: ``is_safe(x)`` if given, else the state constraints at step k, else True."""
        if self.is_safe is not None:
            return self.is_safe(x)
        if self.state_constraints is not None:
            return self.state_constraints.satisfied(x, k)
        return torch.ones(x.shape[:-1], dtype=torch.bool, device=x.device)

    def check_constraints(self, last_step: int) -> None:
        """Time-variant state constraints checked at every step 0..last_step (A [c, n] and b [c], finite, no zero
        row of A), so a bad value is a clear ValueError before a run starts, not a safety stop in the middle of it.
        Time-invariant constraints were checked when the system was built."""
        constraints = self.state_constraints
        if constraints is None or constraints.function is None:
            return
        for k in range(last_step + 1):
            constraints.at(k, self.state_dim, self.dtype, self.device)

    def violates(self, x: Tensor, k: int) -> Tensor | None:
        """x [..., n] -> bool [...]: some state constraint fails at step k; None without constraints."""
        return None if self.state_constraints is None else ~self.state_constraints.satisfied(x, k)

    def clip_input(self, u: Tensor) -> Tensor:
        """Project u [..., m] onto the input bounds."""
        return torch.maximum(torch.minimum(u, self.input_upper), self.input_lower)

    def replace(self, **changes) -> "System":
        """A validated copy with some fields changed (``dataclasses.replace``). New ``dynamics`` without new
        ``symbolic_dynamics`` drop the old ones (they described the old f)."""
        if "dynamics" in changes and "symbolic_dynamics" not in changes:
            changes["symbolic_dynamics"] = None
        return dataclasses.replace(self, **changes)

    def with_functions(self, dynamics: Dynamics | None = None, measure: Measurement | None = None) -> "System":
        """A copy with f and/or h swapped *without* re-validation.

        For planners that wrap this validated model in a function tied to one
        batch of roots (ApproxCLF's homotopy blend), which the construction
        probe at the unbatched initial mean cannot call.
        """
        clone = object.__new__(System)
        clone.__dict__.update(self.__dict__)
        if dynamics is not None:
            object.__setattr__(clone, "dynamics", dynamics)
        if measure is not None:
            object.__setattr__(clone, "measure", measure)
        return clone

    def to(self, dtype: torch.dtype | None = None, device=None) -> "System":
        """A copy with all stored tensors (and the cost) on ``dtype``/``device``."""
        dtype = dtype or self.dtype
        move = lambda t: t.to(dtype=dtype, device=device) if isinstance(t, Tensor) else t  # noqa: E731
        scenario = self.scenario
        if scenario.planning_model is not None:
            scenario = dataclasses.replace(scenario, planning_model=scenario.planning_model.to(dtype, device))
        return dataclasses.replace(
            self, scenario=scenario, process_noise=move(self.process_noise), measurement_noise=move(self.measurement_noise),
            input_lower=move(self.input_lower), input_upper=move(self.input_upper),
            cost=self.cost.to(dtype=dtype, device=device), initial_mean=move(self.initial_mean),
            initial_cov=move(self.initial_cov), state_constraints=self._constraints_to(dtype, device))

    def _constraints_to(self, dtype, device):
        c = self.state_constraints
        if c is None or c.function is not None:
            return c
        return (c.A.to(dtype=dtype, device=device), c.b.to(dtype=dtype, device=device))
