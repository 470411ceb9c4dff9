"""Sweep files: a base scenario file, axes of dotted config keys, seeds; expanded into cells and tasks.

A sweep file::

    base = "../tunnel.toml"                     # the scenario file it varies (relative to this file, or absolute)

    [experiment]                                # optional: runs, steps, methods of the base, overridden
    methods = ["ApproxCLF", "LQG"]

    [sweep]
    "planners.ApproxCLF.horizon" = [4, 6, 8]    # an axis: a dotted key of the scenario file -> its values
                                                # (no axis: one cell, the base's methods x seeds)
    seeds = [0, 1, 2]                           # default: the base's seeds
    mode = "grid"                               # "grid": every combination; "zip": the i-th values together
    reference = "LQG"                           # paired differences against this method (default: the last)

A cell is the base document with one value per axis written in; a task is one (cell, method, seed)
simulation. Every cell is validated as a scenario file before anything runs, with the scenario
files' errors (file, table, key), prefixed by the cell.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import os
from dataclasses import dataclass
from pathlib import Path

from ..config import ConfigError, config_from_dict, tomllib
from ..experiment import methods_of, slug
from ..provenance import digest, method_record, system_record

MODES = ("grid", "zip")
SWEEP_KEYS = ("seeds", "mode", "reference")
"""The [sweep] keys that are not axes."""
EXPERIMENT_KEYS = ("runs", "steps", "methods")
"""The [experiment] keys a sweep file may override."""
TABLES = ("experiment", "system", "estimator", "planners")
"""The scenario tables an axis may reach into."""


@dataclass(frozen=True)
class Cell:
    """One point of the sweep: its index, the value of every axis, and the scenario document it gives."""

    index: int
    values: dict
    """axis key -> value, in the order of the axes."""
    document: dict
    """The base scenario document with the values written in (and the sweep's [experiment] overrides)."""

    @property
    def name(self) -> str:
        """The cell's folder: ``cell-<index>``."""
        return f"cell-{self.index:03d}"

    def label(self) -> str:
        return ", ".join(f"{key} = {json.dumps(value)}" for key, value in self.values.items())


@dataclass(frozen=True)
class Task:
    """One simulation: a method of a cell on one seed. Picklable: it travels to Ray workers as it is."""

    cell: int
    values: dict
    method: str
    seed: int
    document: dict
    source: str
    """Where the document came from, for error messages and records: the sweep file and the cell."""

    @property
    def key(self) -> tuple:
        return self.cell, self.method, self.seed

    def relative_path(self, suffix: str = ".json") -> Path:
        """``tasks/cell-<i>/<method>/seed-<s><suffix>`` inside the sweep folder."""
        return Path("tasks") / f"cell-{self.cell:03d}" / slug(self.method) / f"seed-{self.seed}{suffix}"

    def provenance(self) -> dict:
        """What identifies the task's result: resume and the report accept a file only if all of it matches. Besides
        the cell's document it holds what the document resolves to (``resolved``): the system with its defaults
        and behaviour, and the method's every setting, so a default changed in the code is a different task."""
        from ... import __version__
        from ..store import SCHEMA_VERSION

        digest = hashlib.sha256(json.dumps(self.document, sort_keys=True).encode()).hexdigest()
        return {"schema": SCHEMA_VERSION, "document_hash": digest, "cell": self.cell, "values": self.values,
                "method": self.method, "seed": self.seed, "torchclf": __version__,
                **resolved(self.document, self.source, self.method)}


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file."""

    path: str
    base: str
    axes: dict
    """axis key -> list of values."""
    mode: str
    seeds: tuple[int, ...]
    methods: tuple[str, ...]
    reference: str
    cells: tuple[Cell, ...]

    def tasks(self) -> list[Task]:
        """Every (cell, method, seed), cell by cell, then method, then seed: the order of the reports."""
        name = Path(self.path).name  # not the path as typed: the records must not depend on where the file lies
        return [Task(cell.index, cell.values, method, seed, cell.document, f"{name} {cell.name} ({cell.label()})")
                for cell in self.cells for method in self.methods for seed in self.seeds]

    def to_dict(self) -> dict:
        """The definition recorded in sweep.json (resume compares it), with the digest of every task's provenance
        (the report pools a task file only if its provenance has that digest)."""
        return {"path": self.path, "base": self.base, "axes": self.axes, "mode": self.mode, "seeds": list(self.seeds),
                "methods": list(self.methods), "reference": self.reference,
                "cells": [{"index": c.index, "name": c.name, "values": c.values} for c in self.cells],
                "documents": hashlib.sha256(json.dumps([c.document for c in self.cells], sort_keys=True).encode()
                                            ).hexdigest(),
                "task_provenance": {task_key(t.cell, t.method, t.seed): digest(json.loads(json.dumps(t.provenance())))
                                    for t in self.tasks()}}


def task_key(cell: int, method: str, seed: int) -> str:
    """A task's key in sweep.json's ``task_provenance``: "<cell>/<method>/<seed>"."""
    return f"{cell}/{method}/{seed}"


_RESOLVED: dict = {}


def resolved(document: dict, source: str, method: str) -> dict:
    """{"system": ``system_record``, "method_settings": ``method_record``} of ``method`` in a cell's document (cached
    per document and method)."""
    key = (hashlib.sha256(json.dumps(document, sort_keys=True).encode()).hexdigest(), method)
    if key not in _RESOLVED:
        config = config_from_dict(document, source)
        chosen = next(m for m in methods_of(config) if m.label == method)
        _RESOLVED[key] = {"system": system_record(config), "method_settings": method_record(config, chosen)}
    return _RESOLVED[key]


def _read_toml(path: Path, what: str) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a {what}") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML ({error})") from None


def key_parts(key: str, document: dict) -> list[str]:
    """A dotted axis key split into its tables and key. A method name may hold dots (``"ApproxCLF eps=0.05"``):
    after "planners." the longest name of a [planners.NAME] table of ``document`` that the key continues is one part."""
    parts = key.split(".")
    if parts[0] == "planners" and len(parts) > 2:
        names = sorted(document.get("planners", {}), key=len, reverse=True)
        rest = key[len("planners."):]
        name = next((n for n in names if rest.startswith(n + ".") and "." in n), None)
        if name is not None:
            return ["planners", name, *rest[len(name) + 1:].split(".")]
    return parts


def _set(document: dict, key: str, value, where: str) -> None:
    """Write ``value`` at the dotted ``key`` of ``document``, creating the tables on the way."""
    parts = key_parts(key, document)
    table = document
    for depth, part in enumerate(parts[:-1]):
        if part == "optimizer" and isinstance(table.get(part), str):  # optimizer = "gradient": its table
            table[part] = {"type": table[part]}
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: {'.'.join(parts[:depth + 1])!r} is a value in the base, not a table")
    table[parts[-1]] = value


def _check_axis(key: str, values, where: str) -> None:
    parts = key.split(".")
    if len(parts) < 2 or any(not part for part in parts):
        raise ConfigError(f"{where} {key!r}: an axis is a dotted config key such as \"planners.ApproxCLF.horizon\" "
                          f"(or one of {', '.join(SWEEP_KEYS)})")
    if parts[0] not in TABLES:
        raise ConfigError(f"{where} {key!r}: an axis reaches into one of the tables {', '.join(TABLES)}, "
                          f"not [{parts[0]}]")
    if parts[0] == "experiment" and parts[1] not in ("runs", "steps"):
        raise ConfigError(f"{where} {key!r}: of [experiment], only runs and steps can be axes (seeds go in [sweep] "
                          "seeds, methods in [experiment] methods; dtype and device are the same for a whole sweep)")
    if not isinstance(values, list) or not values:
        raise ConfigError(f"{where} {key!r}: expected a non-empty list of values, got {values!r}")
    if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
        raise ConfigError(f"{where} {key!r}: values repeat: {values!r}")


def load_sweep(path: str | Path, runs: int | None = None, steps: int | None = None,
               seeds: tuple[int, ...] | None = None, dtype: str | None = None, device: str | None = None,
               system: dict | None = None) -> Sweep:
    """Read and validate a sweep file (``runs``, ``steps``, ``seeds``, ``dtype``, ``device`` and [system] keywords
    ``system``: command-line overrides of the whole sweep).

    Every cell is checked as a scenario file, and every method of every cell is built and size-checked,
    so a bad value fails here, naming the cell, not in the middle of the sweep."""
    path = Path(path)
    data = _read_toml(path, "sweep file")
    where = str(path)
    unknown = sorted(set(data) - {"base", "experiment", "sweep"})
    if unknown:
        raise ConfigError(f"{where}: unknown key or table {unknown[0]!r} (allowed: base, [experiment], [sweep])")
    if not isinstance(data.get("base"), str):
        raise ConfigError(f"{where}: base: expected the path of a scenario file, got {data.get('base')!r}")
    base = Path(os.path.normpath(path.parent / data["base"]))  # an absolute base stays as it is
    document = _read_toml(base, "scenario file (the sweep's base)")
    experiment = dict(data.get("experiment", {}))
    unknown = sorted(set(experiment) - set(EXPERIMENT_KEYS))
    if unknown:
        hint = "; seeds go in [sweep] seeds" if unknown[0] in ("seed", "seeds") else ""
        raise ConfigError(f"{where}: [experiment]: unknown key {unknown[0]!r} (allowed: {', '.join(EXPERIMENT_KEYS)})"
                          + hint)
    for name, value in (("runs", runs), ("steps", steps)):
        if value is not None and f"experiment.{name}" in data.get("sweep", {}):
            raise ConfigError(f"{where}: --{name} {value} and the axis \"experiment.{name}\" contradict each other; "
                              "drop one")
    experiment.update({k: v for k, v in {"runs": runs, "steps": steps, "dtype": dtype, "device": device}.items()
                       if v is not None})
    for key in system or {}:
        if f"system.{key}" in data.get("sweep", {}):
            raise ConfigError(f"{where}: the [system] override {key} and the axis \"system.{key}\" contradict each "
                              "other; drop one")
    document.setdefault("system", {}).update(system or {})
    table = dict(data.get("sweep", {}))
    if not table:
        raise ConfigError(f"{where}: no [sweep] table (it names the axes, e.g. \"planners.ApproxCLF.horizon\" = [4, 8])")
    mode = table.pop("mode", "grid")
    if mode not in MODES:
        raise ConfigError(f"{where}: [sweep] mode: expected one of {MODES}, got {mode!r}")
    seed_list = table.pop("seeds", None)
    reference = table.pop("reference", None)
    axes = table  # none: one cell, the base itself (its methods x seeds, spread over the backend)
    for key, values in axes.items():
        _check_axis(key, values, f"{where}: [sweep]")
    if mode == "zip" and len({len(v) for v in axes.values()}) > 1:
        lengths = ", ".join(f"{k}: {len(v)}" for k, v in axes.items())
        raise ConfigError(f"{where}: [sweep] mode = \"zip\" needs axes of one length, got {lengths}")

    base_document = copy.deepcopy(document)
    base_document.setdefault("experiment", {}).update(experiment)
    base_config = config_from_dict(base_document, str(base))
    seed_list = tuple(seeds) if seeds is not None else (tuple(seed_list) if seed_list is not None
                                                        else base_config.experiment.seed_list)
    try:
        dataclasses.replace(base_config.experiment, seeds=seed_list)  # the seeds' checks
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{where}: [sweep] seeds: {error}") from None
    methods = base_config.experiment.methods
    reference = methods[-1] if reference is None else reference
    if reference not in methods:
        raise ConfigError(f"{where}: [sweep] reference: {reference!r} is not one of the methods {list(methods)}")

    # no axis: one cell, the base itself, in either mode (zip of nothing would be no cell at all)
    combos = itertools.product(*axes.values()) if mode == "grid" or not axes else zip(*axes.values())
    cells = []
    for index, combo in enumerate(combos):
        values = dict(zip(axes, combo))
        cell_document = copy.deepcopy(base_document)
        cell_document["experiment"].pop("seeds", None)
        cell_document["experiment"]["seed"] = seed_list[0]
        label = f"{where} cell-{index:03d} ({', '.join(f'{k} = {json.dumps(v)}' for k, v in values.items())})"
        for key, value in values.items():
            _set(cell_document, key, value, label)
        cells.append(Cell(index, values, cell_document))
        _validate_cell(cell_document, label)
    _check_cells_differ(cells, methods, where)
    return Sweep(str(path), str(base), {k: list(v) for k, v in axes.items()}, mode, seed_list, tuple(methods),
                 reference, tuple(cells))


def _check_cells_differ(cells: list[Cell], methods, where: str) -> None:
    """Refuse two cells that resolve to the same system and the same settings for every method: the axes whose
    values tell them apart change nothing any method runs (a key of a method that is not run, a value equal to
    another, e.g. 1 and 1.0)."""
    seen = {}
    for cell in cells:
        resolution = digest([resolved(cell.document, where, method) for method in methods])
        if resolution in seen:
            other = seen[resolution]
            axes = [key for key in cell.values if json.dumps(cell.values[key]) != json.dumps(other.values[key])]
            raise ConfigError(
                f"{where}: [sweep] cells {other.index} and {cell.index} run exactly the same: the axis "
                f"{', '.join(repr(a) for a in axes)} ({', '.join(f'{json.dumps(other.values[a])} vs {json.dumps(cell.values[a])}' for a in axes)}) "
                f"changes nothing that the methods {list(methods)} run (a key of a method that is not among them, "
                "one its planner or filter does not read, or equal values)")
        seen[resolution] = cell


def _validate_cell(document: dict, label: str) -> None:
    """The cell as a scenario file, and every method built on its system, as ``run_experiment`` would."""
    config = config_from_dict(document, label)
    system = config.make_system()
    model = system.model
    for method in methods_of(config):
        try:
            method.build(model).check_size(config.experiment.runs)
            estimator = method.build_estimator(model)
            if hasattr(estimator, "check_size"):
                estimator.check_size(config.experiment.runs)
            for checked in (system, model):
                checked.check_constraints(config.experiment.steps + (getattr(method.settings, "horizon", 0) or 0))
        except (ValueError, ImportError) as error:
            raise ConfigError(f"{label}: [planners.{method.label}] {error}") from None
