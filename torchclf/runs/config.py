"""TOML scenario files. Keys map one-to-one onto the settings dataclasses.

A file has these tables::

    [experiment]          # ExperimentSettings: runs, steps, seed, methods, dtype, device
    [system]              # name = a key of torchclf.models.systems.SYSTEMS, and any keyword of that factory
    [estimator]           # UnscentedSettings of the simulator's UKF and every planner's: alpha, beta, kappa
    [planners.NAME]       # the settings dataclass of the planner NAME (or of `type`)
    [planners.NAME.estimator]  # this method's own UnscentedSettings (filter and planner model)

Measurement rules are written as strings: "expected", "sigma-points",
"gauss-hermite-Q" (Q points per dimension) and "none". An unknown key or a
bad value raises ``ConfigError`` naming the file, the table and the key.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from ..beliefs.chance import ChanceConstraint
from ..filters.estimator import FILTERS, FilterSettings, SingleUKF, filter_keys, filter_record
from ..filters.ukf import UnscentedSettings
from ..models.systems import DEFAULT_SYSTEM, SYSTEMS
from ..optimizers.gradient import GradientDescent
from ..optimizers.newton import NewtonCG, ProjectedNewton
from ..planners import LQG, OLF, ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings, LQGSettings, Oracle
from ..planners.peers import MPPI, NMPC, MPPISettings, NMPCSettings
from ..tree.rules import Expected, FirstDepths, GaussHermite, Hypotheses, MeasurementRule, NoMeasurement, SigmaPoints

PLANNER_TYPES = {"LQG": (LQG, LQGSettings), "ApproxCLF": (ApproxCLF, ApproxCLFSettings),
                 "DiscreteCLF": (DiscreteCLF, DiscreteCLFSettings), "OLF": (OLF, ApproxCLFSettings),
                 "Oracle": (Oracle, LQGSettings), "MPPI": (MPPI, MPPISettings), "NMPC": (NMPC, NMPCSettings)}
"""The planner types scenario files name; MPPI and NMPC need the peers extra (imported when one is built)."""
DTYPES = ("float64", "float32")
OPTIMIZERS = {"gradient": GradientDescent, "newton": ProjectedNewton, "newton-cg": NewtonCG}
"""The optimizer types as scenario files name them; "auto" is ProjectedNewton with its NewtonCG fallback."""
OPTIMIZER_NAMES = ("auto", *OPTIMIZERS)
MOVED_KEYS = {
    "iterations": ("optimizer", "gradient", "iterations"), "step_size": ("optimizer", "gradient", "step_size"),
    "armijo": ("optimizer", None, "armijo"), "tolerance": ("optimizer", None, "tolerance"),
    "newton_iterations": ("optimizer", "auto", "iterations"), "hessian_step": ("optimizer", "auto", "hessian_step"),
    "predictor": ("optimizer", "auto", "predictor"), "hessian_differences": ("optimizer", "newton", "differences"),
    "newton_max_variables": ("optimizer", "auto", "max_variables"), "cg_iterations": ("optimizer", "auto", "cg_iterations"),
    "dominance_margin": ("optimizer", "auto", "dominance_margin"),
    "chance_epsilon": ("chance", None, "epsilon"), "constraint_method": ("chance", None, "method"),
    "constraint_weight": ("chance", None, "weight"), "constraint_bound": ("chance", None, "bound"),
    "constraint_iterations": ("chance", None, "iterations")}
"""Planner keys of older scenario files -> (the table that holds them now, the optimizer type they belonged to
(None: any), their name there)."""


def check_device(device: str) -> None:
    """Raise ValueError unless ``device`` names a torch device that exists on this machine."""
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(f"{device!r} is not a torch device ({error})") from None
    available = {"cpu": True, "cuda": torch.cuda.is_available(),
                 "mps": getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()}
    if not available.get(parsed.type, False):
        raise ValueError(f"{device!r} is not available on this machine")
    if parsed.type == "cuda" and parsed.index is not None and parsed.index >= torch.cuda.device_count():
        raise ValueError(f"{device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")


def _kind_of(default):
    """The annotation a factory keyword's default implies: numbers, strings, booleans or lists."""
    if isinstance(default, bool):
        return bool
    if isinstance(default, (int, float)):
        return float
    if isinstance(default, str):
        return str
    if isinstance(default, (tuple, list)):
        return tuple[object, ...]
    return None


class ConfigError(ValueError):
    """A scenario file (or an override) that cannot be used; the message names the file and key."""


def parse_rule(text: str) -> MeasurementRule:
    """"expected" | "hypotheses" | "hypotheses-D" | "sigma-points" | "sigma-points-D" | "gauss-hermite-Q" | "none"
    -> a MeasurementRule ("hypotheses-D": ``FirstDepths(Hypotheses(), D)``, the hypotheses at the first D depths,
    then the expected measurement; "sigma-points-D" likewise with ``SigmaPoints()``)."""
    if isinstance(text, MeasurementRule):
        return text
    fixed = {"expected": Expected(), "hypotheses": Hypotheses(), "sigma-points": SigmaPoints(), "none": NoMeasurement()}
    if text in fixed:
        return fixed[text]
    match = re.fullmatch(r"gauss-hermite-(\d+)", str(text))
    if match:
        return GaussHermite(int(match.group(1)))
    match = re.fullmatch(r"(hypotheses|sigma-points)-(\d+)", str(text))
    if match:
        return FirstDepths(fixed[match.group(1)], int(match.group(2)), Expected())
    raise ValueError(f"unknown measurement rule {text!r}; use 'expected', 'hypotheses', 'hypotheses-D', 'sigma-points', "
                     "'sigma-points-D', 'gauss-hermite-Q' or 'none'")


def rule_name(rule: MeasurementRule) -> str:
    """The config spelling of a rule (inverse of ``parse_rule``)."""
    if isinstance(rule, GaussHermite):
        return f"gauss-hermite-{rule.points_per_dim}"
    if isinstance(rule, FirstDepths):
        if rule.rule not in (Hypotheses(), SigmaPoints()) or rule.then != Expected():
            raise ValueError(f"{rule!r}: a scenario file spells only FirstDepths(Hypotheses() or SigmaPoints(), D, "
                             "Expected()), as \"hypotheses-D\" or \"sigma-points-D\"")
        return f"{rule_name(rule.rule)}-{rule.depths}"
    return {Expected: "expected", Hypotheses: "hypotheses", SigmaPoints: "sigma-points", NoMeasurement: "none"}[type(rule)]


@dataclass(frozen=True)
class ExperimentSettings:
    """The Monte Carlo experiment."""

    runs: int = 10
    """Monte Carlo runs, simulated as one batch."""
    steps: int = 50
    """Time steps per run."""
    seed: int = 0
    """Seed of the common random numbers (the same for every method)."""
    seeds: tuple[int, ...] | None = None
    """Several seeds: the scenario runs once per seed and the tables pool them (overrides ``seed``)."""
    methods: tuple[str, ...] = ("LQG", "DiscreteCLF", "ApproxCLF", "OLF")
    """Names of [planners.NAME] tables (or planner types) to compare, in order."""
    dtype: str = "float64"
    """"float64" or "float32"."""
    device: str = "cpu"
    """Torch device of the simulation."""

    def __post_init__(self) -> None:
        for name in ("runs", "steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be an integer in [0, 2**63), got {self.seed!r}")
        if self.seeds is not None:
            if (len(self.seeds) == 0 or any(not isinstance(v, int) or isinstance(v, bool) or not 0 <= v < 2**63
                                            for v in self.seeds) or len(set(self.seeds)) != len(self.seeds)):
                raise ValueError(f"seeds must be a non-empty list of distinct integers in [0, 2**63), got {self.seeds!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")
        check_device(self.device)
        if len(self.methods) == 0:
            raise ValueError("methods must name at least one planner")

    @property
    def seed_list(self) -> tuple[int, ...]:
        """The seeds to run: ``seeds``, or ``(seed,)``."""
        return tuple(self.seeds) if self.seeds is not None else (self.seed,)


@dataclass(frozen=True)
class Config:
    """A whole scenario: experiment, system, estimator and planners."""

    experiment: ExperimentSettings = ExperimentSettings()
    system: dict = field(default_factory=lambda: {"name": DEFAULT_SYSTEM})
    planners: dict = field(default_factory=dict)
    """NAME -> (type name, settings dataclass instance)."""
    estimator: UnscentedSettings = UnscentedSettings()
    """The UKF of the simulator and of every planner ([estimator])."""
    planner_estimators: dict = field(default_factory=dict)
    """NAME -> UnscentedSettings overriding ``estimator`` for that method ([planners.NAME.estimator])."""
    filter: FilterSettings = SingleUKF()
    """The filter of the simulator ([estimator] type = ... and its keys)."""
    planner_filters: dict = field(default_factory=dict)
    """NAME -> FilterSettings overriding ``filter`` for that method."""
    source: str = "<defaults>"

    def planner_spec(self, name: str):
        """(type name, settings) of a method: its [planners.NAME] table, or the type's defaults."""
        if name in self.planners:
            return self.planners[name]
        if name in PLANNER_TYPES:
            return name, PLANNER_TYPES[name][1]()
        raise ConfigError(f"{self.source}: [experiment] methods: unknown method {name!r}; "
                          f"define [planners.{name}] or use one of {sorted(PLANNER_TYPES)}")

    def make_system(self):
        options = dict(self.system)
        name = options.pop("name", DEFAULT_SYSTEM)
        import torch
        try:
            return SYSTEMS[name](**options, dtype=getattr(torch, self.experiment.dtype), device=self.experiment.device)
        except (TypeError, ValueError) as error:
            raise ConfigError(f"{self.source}: [system] {error}") from None

    def make_model_system(self):
        """The planners' and estimator's model: the system's ``model`` (its scenario's planning model, if any)."""
        return self.make_system().model

    def estimator_of(self, name: str) -> UnscentedSettings:
        """The unscented settings of a method: its [planners.NAME.estimator], else [estimator]."""
        return self.planner_estimators.get(name, self.estimator)

    def filter_of(self, name: str) -> FilterSettings:
        """The filter of a method: its [planners.NAME.estimator] type, else [estimator]'s."""
        return self.planner_filters.get(name, self.filter)

    def to_dict(self) -> dict:
        """A JSON-ready record of the whole configuration (rules spelled as in the file)."""
        return {"source": self.source, "experiment": dataclasses.asdict(self.experiment), "system": dict(self.system),
                "estimator": {**dataclasses.asdict(self.estimator), **_filter_record(self.filter)},
                "planners": {name: {"type": kind, **settings_record(settings),
                                    **({"estimator": {**dataclasses.asdict(self.planner_estimators[name]),
                                                      **_filter_record(self.planner_filters[name])}}
                                       if name in self.planner_estimators else {})}
                             for name, (kind, settings) in self.planners.items()}}


def optimizer_name(optimizer) -> str:
    """The scenario-file type of an optimizer object: "gradient", "newton" or "newton-cg"."""
    return next(name for name, cls in OPTIMIZERS.items() if isinstance(optimizer, cls))


def optimizer_label(optimizer) -> str:
    """The name a scenario file would use: as ``optimizer_name``, and "auto" for ProjectedNewton with a fallback."""
    return "auto" if isinstance(optimizer, ProjectedNewton) and optimizer.fallback is not None else \
        optimizer_name(optimizer)


def settings_record(settings) -> dict:
    """A planner's settings as a plain record: rules spelled as in scenario files, the optimizer and the chance
    constraint as tables with their type (``{"type": "gradient", "iterations": 10, ...}``), tuples as lists."""
    def plain(value):
        if isinstance(value, MeasurementRule):
            return rule_name(value)
        if isinstance(value, ChanceConstraint):  # the fields its method reads
            return {name: getattr(value, name) for name in value.fields_read()}
        if isinstance(value, (GradientDescent, ProjectedNewton, NewtonCG)):
            return {"type": optimizer_name(value), **{f.name: plain(getattr(value, f.name))
                                                      for f in dataclasses.fields(value)}}
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        return value
    return {f.name: plain(getattr(settings, f.name)) for f in dataclasses.fields(settings)}


def _describe(hint) -> str:
    """A type annotation in words, for error messages."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is tuple:
        return f"a list of {_plural(args[0])}"
    return {bool: "true or false", int: "an integer", float: "a finite number", str: "a string",
            type(None): "none"}.get(hint, getattr(hint, "__name__", str(hint)))


def _plural(hint) -> str:
    if typing.get_origin(hint) is tuple:
        return f"lists of {_plural(typing.get_args(hint)[0])}"
    return {bool: "booleans", int: "integers", float: "finite numbers", str: "strings"}.get(hint, "values")


def _type_problem(value, hint) -> str | None:
    """None if a TOML value fits the annotation, else what was expected. Unknown annotations pass."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        problems = [_type_problem(value, a) for a in args if a is not type(None)]
        return None if (value is None and type(None) in args) or None in problems else f"expected {_describe(hint)}"
    if hint is bool:
        return None if isinstance(value, bool) else f"expected {_describe(hint)}"
    if hint is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else f"expected {_describe(hint)}"
    if hint is float:
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        return None if number and math.isfinite(value) else f"expected {_describe(hint)}"
    if hint is str:
        return None if isinstance(value, str) else f"expected {_describe(hint)}"
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        if not isinstance(value, (list, tuple)):
            return f"expected {_describe(hint)}"
        inner = [_type_problem(v, args[0]) for v in value]
        return next((f"expected {_describe(hint)}" for problem in inner if problem), None)
    return None


def _build(cls, table: dict, where: str):
    """Instantiate a settings dataclass from a TOML table, naming any bad key or value."""
    known = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - known)
    moved = [key for key in unknown if key in MOVED_KEYS and MOVED_KEYS[key][0] in known]
    if moved:
        key = moved[0]
        table_name, kind, name = MOVED_KEYS[key]
        if table_name == "optimizer":
            given = table.get("optimizer")
            kind = kind or (given if isinstance(given, str) else "auto")
            write = f'optimizer = {{ type = "{kind}", {name} = ... }}'
        else:
            write = f"chance = {{ epsilon = ..., {name} = ... }}" if name != "epsilon" else "chance = { epsilon = ... }"
        raise ConfigError(f"{where}: {key} moved into the {table_name} table: write {write} instead "
                          "(docs/changelog.md)")
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(known))})")
    hints = typing.get_type_hints(cls)
    values = {}
    for key, value in table.items():
        if key == "optimizer" and cls is ApproxCLFSettings:
            values[key] = optimizer_of(value, f"{where} optimizer" if isinstance(value, str) else f"{where[:-1]}.optimizer]")
            continue
        if key == "chance" and cls in (ApproxCLFSettings, DiscreteCLFSettings, LQGSettings):
            values[key] = _chance(value, f"{where[:-1]}.chance]")
            continue
        problem = None if key == "measurement_rule" else _type_problem(value, hints.get(key))
        if problem:
            raise ConfigError(f"{where} {key}: {problem}, got {value!r}")
        if key == "measurement_rule":
            try:
                value = parse_rule(value)
            except ValueError as error:
                raise ConfigError(f"{where} measurement_rule: {error}") from None
        elif isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        values[key] = value
    try:
        return cls(**values)
    except (TypeError, ValueError) as error:
        message = str(error)
        key = next((k for k in values if k in message), None)
        raise ConfigError(f"{where}{' ' + key if key else ''}: {message}") from None


def optimizer_of(value, where: str = "optimizer"):
    """``optimizer = "NAME"`` or a table ``{type = "NAME", ...fields}`` -> an optimizer object. "newton" alone is
    ProjectedNewton without a fallback; "auto" (the default) is ProjectedNewton with a NewtonCG fallback, which
    takes the shared fields and ``cg_iterations``."""
    if isinstance(value, str):
        value = {"type": value}
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected one of {OPTIMIZER_NAMES} or a table with type = ..., got {value!r}")
    table = dict(value)
    kind = table.pop("type", "auto")  # a table without a type: the default optimizer with these fields
    if kind not in OPTIMIZER_NAMES:
        raise ConfigError(f"{where} type: expected one of {OPTIMIZER_NAMES}, got {kind!r}")
    if kind == "auto":
        newton = {f.name for f in dataclasses.fields(ProjectedNewton)} - {"fallback"}
        cg = {f.name for f in dataclasses.fields(NewtonCG)}
        unknown = sorted(set(table) - newton - cg)
        if unknown:
            raise ConfigError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(newton | cg))})")
        fallback = _build(NewtonCG, {k: v for k, v in table.items() if k in cg}, where)
        newton_settings = _build(ProjectedNewton, {k: v for k, v in table.items() if k in newton}, where)
        return dataclasses.replace(newton_settings, fallback=fallback)
    if kind == "newton":
        fallback = table.pop("fallback", None)
        built = _build(ProjectedNewton, table, where)
        if fallback is None:
            return dataclasses.replace(built, fallback=None)
        fallback = _table_of(fallback, f"{where[:-1]}.fallback]")
        if fallback.pop("type", "newton-cg") != "newton-cg":  # a record names it; only NewtonCG can be one
            raise ConfigError(f"{where[:-1]}.fallback] type: the fallback is a NewtonCG (\"newton-cg\")")
        return dataclasses.replace(built, fallback=_build(NewtonCG, fallback, f"{where[:-1]}.fallback]"))
    return _build(OPTIMIZERS[kind], table, where)


def _table_of(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a table, got {value!r}")
    return dict(value)


def _chance(value, where: str) -> ChanceConstraint:
    """``[planners.NAME.chance]`` -> a ChanceConstraint."""
    table = _table_of(value, where)
    if "epsilon" not in table:
        raise ConfigError(f"{where}: epsilon is missing (the allowed violation probability)")
    return _build(ChanceConstraint, table, where)


def _refuse_unused(settings, table: dict, where: str) -> None:
    """A chance-constraint key the planner's method does not read must not look like it changed anything."""
    chance = getattr(settings, "chance", None)
    if chance is None or not isinstance(table.get("chance"), dict):
        return
    unused = [key for key in table["chance"] if key not in chance.fields_read()]
    if "floor_at" in unused and "hypothesis_floor" in chance.fields_read():
        raise ConfigError(f"{where[:-1]}.chance] floor_at: it says where the hypothesis floor applies, and there is "
                          "none; set hypothesis_floor or remove floor_at")
    if unused:
        raise ConfigError(f"{where[:-1]}.chance] {unused[0]}: method {chance.method!r} does not read it (it reads "
                          f"{', '.join(chance.fields_read())}); remove it")


def _filter_record(settings: FilterSettings) -> dict:
    """The filter keys of a config record: none for the plain UKF (so UKF records read as before)."""
    return {} if isinstance(settings, SingleUKF) else {"filter": filter_record(settings)}


def _estimator(table, where: str, base: UnscentedSettings, base_filter: FilterSettings | None = None
               ) -> tuple[UnscentedSettings, FilterSettings]:
    """[estimator]: the unscented transform (``preset = "isas" | "julier" | "merwe"`` and/or alpha, beta, kappa;
    keys override the preset) and the filter (``type = "ukf" | "gaussian-sum" | "particle"`` and its keys,
    see ``FilterSettings``). Keys left out keep ``base`` / ``base_filter``."""
    base_filter = base_filter or SingleUKF()
    if table is None:
        return base, base_filter
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {table!r}")
    table = dict(table)
    every_filter_key = {"type", *(key for kind in FILTERS for key in filter_keys(kind))}
    filter_table = {key: table.pop(key) for key in list(table) if key in every_filter_key}
    kind = filter_table.pop("type", base_filter.type)
    if kind not in FILTERS:
        raise ConfigError(f"{where} type: expected one of {tuple(FILTERS)}, got {kind!r}")
    unused = [key for key in filter_table if key not in filter_keys(kind)]
    if unused:  # a key the filter would ignore must not look like it changed anything
        raise ConfigError(f"{where} {unused[0]}: the filter type {kind!r} does not use it "
                          f"(its keys: {', '.join(filter_keys(kind)) or 'none besides type'})")
    inherited = dataclasses.asdict(base_filter) if base_filter.type == kind else {}
    chosen_filter = _build(FILTERS[kind], {**inherited, **filter_table}, where)
    if "preset" in table:
        try:
            base = UnscentedSettings.preset(table.pop("preset"))
        except ValueError as error:
            raise ConfigError(f"{where} preset: {error}") from None
    if table.get("kappa") == "3-n":  # TOML has no None: the Merwe/Julier default kappa = 3 - n
        table["kappa"] = None
    merged = {**dataclasses.asdict(base), **table}
    try:
        return _build(UnscentedSettings, merged, where), chosen_filter
    except ConfigError as error:
        if "unknown key" in str(error):  # name every key the table allows
            key = str(error).split("unknown key ")[1].split(" ")[0]
            allowed = sorted({f.name for f in dataclasses.fields(UnscentedSettings)} | every_filter_key | {"preset"})
            raise ConfigError(f"{where}: unknown key {key} (allowed: {', '.join(allowed)})") from None
        raise


def config_from_dict(data: dict, source: str = "<dict>", overrides: dict | None = None) -> Config:
    """Validate a parsed TOML document (plus command-line overrides of [experiment])."""
    allowed = {"experiment", "system", "planners", "estimator"}
    unknown = sorted(set(data) - allowed)
    if "branching" in unknown:
        raise ConfigError(f"{source}: [branching] is gone: the measurement-branching comparison is a sweep now "
                          "(configs/branching.toml names its methods; torchclf sweep configs/sweeps/branching.toml, or "
                          "scripts/benchmark.py --branching)")
    if "estimator_sweep" in unknown:
        raise ConfigError(f"{source}: [estimator_sweep] is gone: the unscented-transform comparison is a sweep now "
                          "(torchclf sweep configs/sweeps/ut.toml)")
    if unknown:
        raise ConfigError(f"{source}: unknown table [{unknown[0]}] (allowed: {', '.join(sorted(allowed))})")
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    system_overrides = overrides.pop("system", None) or {}
    experiment_table = dict(data.get("experiment", {}))
    if "seed" in overrides and "seeds" not in overrides:
        experiment_table.pop("seeds", None)  # --seed S on the command line means that one seed
    experiment_table.update(overrides)
    experiment = _build(ExperimentSettings, experiment_table, f"{source}: [experiment]")
    system = dict(data.get("system", {}))
    system.setdefault("name", DEFAULT_SYSTEM)
    system.update(system_overrides)
    if system["name"] not in SYSTEMS:
        raise ConfigError(f"{source}: [system] name: unknown system {system.get('name')!r} (known: {sorted(SYSTEMS)})")
    signature = inspect.signature(SYSTEMS[system["name"]]).parameters
    parameters = set(signature) - {"dtype", "device"}
    unknown = sorted(set(system) - parameters - {"name"})
    if unknown:
        origin = " (set on the command line)" if unknown[0] in system_overrides else ""
        raise ConfigError(f"{source}: [system]: unknown key {unknown[0]!r}{origin} for system {system['name']!r} "
                          f"(allowed: name, {', '.join(sorted(parameters))})")
    for key, value in system.items():  # a value of the wrong kind is named here, not deep in the factory
        default = signature[key].default if key in signature else None
        problem = _type_problem(value, _kind_of(default)) if default is not None else None
        if problem:
            raise ConfigError(f"{source}: [system] {key}: {problem}, got {value!r}")
    estimator, filter_settings = _estimator(data.get("estimator"), f"{source}: [estimator]", UnscentedSettings())
    planners, planner_estimators, planner_filters = {}, {}, {}
    for name, table in data.get("planners", {}).items():
        table = dict(table)
        if "estimator" in table:
            planner_estimators[name], planner_filters[name] = _estimator(
                table.pop("estimator"), f"{source}: [planners.{name}.estimator]", estimator, filter_settings)
        kind = table.pop("type", name)
        if kind not in PLANNER_TYPES:
            raise ConfigError(f"{source}: [planners.{name}] type: unknown planner {kind!r} (known: {sorted(PLANNER_TYPES)})")
        planners[name] = (kind, _build(PLANNER_TYPES[kind][1], table, f"{source}: [planners.{name}]"))
        _refuse_unused(planners[name][1], table, f"{source}: [planners.{name}]")
    config = Config(experiment=experiment, system=system, planners=planners, source=source,
                    estimator=estimator, planner_estimators=planner_estimators,
                    filter=filter_settings, planner_filters=planner_filters)
    for method in experiment.methods:
        config.planner_spec(method)
    return config


def load_config(path: str | Path, overrides: dict | None = None) -> Config:
    """Read and validate a TOML scenario file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a config file") from None
    except (NotADirectoryError, PermissionError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot be read as a config file ({error})") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML ({error})") from None
    return config_from_dict(data, str(path), overrides)


FILTER_KEYS_ADDED = {"gaussian-sum": {"split_check": "prior", "split_library": "three-way"}}
"""Filter settings added after results were first recorded, per filter type, with the value that does what the
filter did before the key existed: a record without the key is read as that value (and only a record without it)."""
CHANCE_KEYS_ADDED = {"prediction": "tree", "floor_at": "node"}
"""Chance-constraint keys added since, likewise: ``prediction`` for a recorded chance table of a tree planner (every
method but LQG's "back-off"), ``floor_at`` for one with a ``hypothesis_floor`` (the only tables that record them)."""


def with_added_keys(record: dict) -> dict:
    """A copy of a resolved config record whose filter tables hold every ``FILTER_KEYS_ADDED`` key, and whose chance
    tables hold the ``CHANCE_KEYS_ADDED`` keys they record: ``prediction`` in every table but LQG's "back-off",
    ``floor_at`` in those with a hypothesis floor."""
    record = json.loads(json.dumps(record))
    planners = [p or {} for p in (record.get("planners") or {}).values()]
    tables = [record.get("estimator") or {}, *[p.get("estimator") or {} for p in planners]]
    for table in tables:
        kind = table.get("filter")
        if isinstance(kind, dict):
            for key, value in FILTER_KEYS_ADDED.get(kind.get("type"), {}).items():
                kind.setdefault(key, value)
    for planner in planners:
        chance = planner.get("chance")
        if isinstance(chance, dict) and chance.get("method") != "back-off":
            chance.setdefault("prediction", CHANCE_KEYS_ADDED["prediction"])
            if chance.get("hypothesis_floor") is not None:
                chance.setdefault("floor_at", CHANCE_KEYS_ADDED["floor_at"])
    return record
