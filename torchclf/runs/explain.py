"""``torchclf explain DIR --method M --seed S --run R [--steps a:b]``: what one run's planner anticipated.

A seed file records what a simulation did, not the trees its plans built. ``explain`` simulates that seed again
from its recorded config, up to the last chosen step and with the same batch of runs (a plan's rounding depends on
the batch it is computed in, and its warm start on every earlier step), keeping the plans' trees at the chosen
steps. It checks that the replanned inputs and estimates of every run equal the recorded ones bit for bit (else the
code or the machine has changed since the file was written, and it says so), and writes into OUT:

- ``step-KKK.png``: the plan figure of each chosen step (``report.figures.plan_figure``);
- ``step-KKK.md``: the winning candidate, the expected cost, the belief's hypotheses with their weights and
  P(violation), and, with ``particles``, the particle-filter reference's P(true side) (as ``torchclf audit``);
- ``run.gif`` (and ``run.mp4`` where ffmpeg exists): the true state, the belief and the planned tree, step by step.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..report.figures import _decorate, _figure, plan_figure
from ..sim.closed_loop import SimulationResult, simulate
from ..sim.replay import HalfSpace
from .audit import audit_seed, own_files, seed_files
from .check import config_from_record
from .config import ConfigError
from .experiment import methods_of
from .provenance import check_seal
from .store import ResultsError

WINDOW = 10
"""Steps explained by default: the last ``WINDOW`` before a run's stop, else its first ``WINDOW``."""


@dataclass(frozen=True)
class Explained:
    """What ``explain_run`` wrote and replanned."""

    steps: list[int]
    figures: list[Path]
    notes: list[Path]
    animation: Path | None
    video: Path | None
    result: SimulationResult
    """The simulation again, up to the last chosen step, with the trees of the chosen steps (``result.trees``)."""


def parse_steps(text: str) -> tuple[int, int]:
    """"a:b" -> (a, b), the steps a..b-1 (Python's slice); "k" -> (k, k + 1). ConfigError on anything else."""
    try:
        if ":" in text:
            a, b = (int(part) for part in text.split(":"))
        else:
            a = int(text)
            b = a + 1
    except ValueError:
        raise ConfigError(f"--steps: expected a:b (steps a to b-1) or one step k, got {text!r}") from None
    if not 0 <= a < b:
        raise ConfigError(f"--steps: expected 0 <= a < b, got {text!r}")
    return a, b


def default_window(result: SimulationResult, run: int) -> tuple[int, int]:
    """The last ``WINDOW`` steps before the run's safety stop, else its first ``WINDOW`` steps."""
    stop = int(result.stop_step[run])
    end = stop if stop > 0 else min(WINDOW, result.steps)
    return max(0, end - WINDOW), end


def explain_run(folder: Path, method: str, seed: int, run: int, out: Path, steps: tuple[int, int] | None = None,
                particles: int | None = None, animate: bool = True) -> Explained:
    """Replan steps ``steps`` (a, b: a..b-1; default ``default_window``) of ``run`` of ``method``'s seed file in the
    results ``folder`` and write the plan figures, notes and animation into ``out`` (module docstring). Refuses
    (ConfigError) before writing anything: a missing folder, method, seed or run, steps the run did not plan, a
    planner without trees, and an ``out`` that is not an empty or new folder. ``particles``: also the particle-filter
    reference's P(true side), from a filter of that many particles."""
    return explain_seed(folder, method, seed, {run: steps}, {run: out}, particles=particles, animate=animate)[run]


def explain_seed(folder: Path, method: str, seed: int, windows: dict, outs: dict, particles: int | None = None,
                 animate: bool = True, reference=None) -> dict[int, Explained]:
    """``explain_run`` for several runs of one seed file at once (one simulation): ``windows`` {run: (a, b) or None
    for ``default_window``}, ``outs`` {run: folder}. ``reference``: the particle filter's (P(event) [R, T+1], event)
    where the caller has it (``torchclf audit``), else computed with ``particles`` (None: none)."""
    folder = Path(folder)
    files = {int(p.stem.split("-")[1]): p for p in seed_files(folder, method)}
    if seed not in files:
        raise ConfigError(f"{folder}: {method} has no simulation file of seed {seed} (seeds: {sorted(files)})")
    own, others = own_files(folder, method, [files[seed]])
    if not own:
        raise ConfigError(f"{folder}: the file of seed {seed} was not produced by this folder's results.json: "
                          f"{'; '.join(others)}")
    path = files[seed]
    record = json.loads(path.read_text())
    check_seal(record, path, ResultsError)
    recorded = SimulationResult.from_dict(record["result"])
    if not recorded.complete:
        raise ResultsError(f"{path}: an interrupted simulation; resume the run before explaining it")
    config = config_from_record(record["config"], str(path))
    entry = next((m for m in methods_of(config) if m.label == record["label"]), None)
    if entry is None:
        raise ResultsError(f"{path}: its method {record['label']!r} is not among its config's methods")
    chosen = {}
    for run, steps in windows.items():
        if isinstance(run, bool) or not isinstance(run, int) or not 0 <= run < recorded.runs:
            raise ConfigError(f"--run: expected a run in 0..{recorded.runs - 1}, got {run!r}")
        a, b = steps if steps is not None else default_window(recorded, run)
        planned = int(torch.isfinite(recorded.inputs[run]).all(-1).cumprod(0).sum())  # the steps before any gap
        if b > planned or a >= b:
            raise ConfigError(f"--steps {a}:{b}: run {run} of seed {seed} planned steps 0..{planned - 1}"
                              + (" (it stopped at step 0)" if planned == 0 else ""))
        out = Path(outs[run])
        if out.is_symlink():
            raise ConfigError(f"{out}: a link; explain writes only into a new or empty folder")
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise ConfigError(f"{out}: exists and is not an empty folder; explain writes only into a new or empty one")
        above = next(parent for parent in out.absolute().parents if parent.exists())
        if not above.is_dir():
            raise ConfigError(f"{out}: {above} is a file, not a folder")
        chosen[run] = (a, b, out)
    system = config.make_system()
    planner = entry.build(system.model)
    if not getattr(planner, "keeps_trees", False):
        raise ConfigError(f"{method}: {planner.name} builds no belief tree, so there is no plan to explain")
    ex = config.experiment
    last = max(b for _, b, _ in chosen.values())
    kept = sorted({k for a, b, _ in chosen.values() for k in range(a, b)})
    again = simulate(system, planner, ex.runs, ex.steps, seed, estimator=entry.build_estimator(system.model),
                     keep_trees=kept, stop_after=last)
    _check_same(again, recorded, last, path)
    if reference is None and particles is not None:
        audit = audit_seed(path, particles)
        reference = (audit.reference, audit.event)
    explained = {}
    for run, (a, b, out) in chosen.items():
        # written into a new folder beside ``out`` and renamed at the end: a cut-off explanation leaves no half folder
        out.parent.mkdir(parents=True, exist_ok=True)
        partial = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
        try:
            for k in range(a, b):
                tree = again.trees[k][run]
                title = (f"{method}, seed {seed}, run {run}: the plan at step {k} (expected cost "
                         f"{tree.expected_cost:.3f})")
                plan_figure(tree, system, partial / f"step-{k:03d}.png", title=title)
                (partial / f"step-{k:03d}.md").write_text(step_markdown(tree, system, recorded, run, k, method, seed,
                                                                        reference))
            written = write_animation(again, recorded, system, run, range(a, b), partial) if animate else (None, None)
            if out.is_dir():
                out.rmdir()  # empty (checked above); a file put there since makes this fail, and nothing is lost
            partial.rename(out)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
        figures = [out / f"step-{k:03d}.png" for k in range(a, b)]
        notes = [out / f"step-{k:03d}.md" for k in range(a, b)]
        animation, video = (None if path is None else out / path.name for path in written)
        explained[run] = Explained(list(range(a, b)), figures, notes, animation, video, again)
    return explained


def _check_same(again: SimulationResult, recorded: SimulationResult, steps: int, path: Path) -> None:
    """ResultsError unless the replanned inputs and the estimates of every run equal the recorded ones bit for bit
    over the first ``steps`` steps (NaN where both are NaN)."""
    for name, mine, theirs in (("inputs", again.inputs, recorded.inputs[:, :steps]),
                               ("estimate means", again.means[:, :steps], recorded.means[:, :steps]),
                               ("true states", again.true_states[:, :steps], recorded.true_states[:, :steps])):
        mine, theirs = mine.cpu().to(torch.float64), theirs.cpu().to(torch.float64)
        same = torch.equal(torch.isnan(mine), torch.isnan(theirs)) and torch.equal(mine.nan_to_num(0),
                                                                                   theirs.nan_to_num(0))
        if not same:
            worst = float((mine - theirs).abs().nan_to_num(math.inf).max())
            raise ResultsError(f"{path}: replanned, the {name} of the first {steps} steps differ from the recorded ones "
                               f"(by up to {worst:.3g}): the code, torch or the machine has changed since the file was "
                               "written, so the trees shown would not be the ones the run planned with")


def step_markdown(tree, system, recorded: SimulationResult, run: int, k: int, method: str, seed: int,
                  reference=None) -> str:
    """The note of one explained step (module docstring)."""
    lines = [f"# {method}, seed {seed}, run {run}, step {k}", ""]
    x = recorded.true_states[run, k].tolist()
    u = recorded.inputs[run, k].tolist()
    lines += [f"- true state: {', '.join(f'{v:.4g}' for v in x)}; applied input (recorded = replanned): "
              f"{', '.join(f'{v:.4g}' for v in u)}",
              f"- expected cost of the plan: {tree.expected_cost:.4f} ({tree.nodes} nodes, horizon {tree.horizon})",
              f"- winning candidate: '{tree.candidate_names[tree.chosen]}' of {len(tree.candidate_costs)}"
              + (" (the plan failed numerically: the robot got the planner's fallback input, not this tree's root "
                 "control)" if tree.failed else "")]
    lines += ["", "| candidate | expected cost |", "|---|---|"]
    lines += [f"| {name}{' (chosen)' if i == tree.chosen else ''} | {float(cost):.4f} |"
              for i, (name, cost) in enumerate(zip(tree.candidate_names, tree.candidate_costs))]
    lines += ["", "## The belief planned on and its hypotheses", "",
              "| hypothesis | weight | mean | P(violation) after this input | largest P(violation) over the plan |",
              "|---|---|---|---|---|"]
    weights = tree.weights[0]
    for c in range(weights.shape[0]):
        if float(weights[c]) <= 0:
            continue
        now = largest = "-"
        if tree.violation is not None:
            now = f"{float(tree.violation[0, c]):.3g}"
            reachable = (tree.path_probability > 0) & torch.isfinite(tree.violation[:, c])
            largest = f"{float(tree.violation[reachable, c].max()):.3g}" if bool(reachable.any()) else "-"
        held = "" if tree.held is None else (" (held)" if bool(tree.held[0, c]) else " (released)")
        mean = ", ".join(f"{v:.3g}" for v in tree.means[0, c].tolist())
        lines.append(f"| {c}{held} | {float(weights[c]):.4f} | {mean} | {now} | {largest} |")
    lines += ["", "P(violation) is that of the belief a node's control leads to (the next step's prediction, or the "
              "belief the chance constraint is evaluated on, whose components are the root's); 'after this input' is "
              "the root's, at step k + 1, the largest over every node the plan can reach." + (" Held: the chance constraint holds that hypothesis on its own." if tree.held
                                   is not None else "")]
    if reference is not None:
        probability, event = reference
        side = bool(event.holds(recorded.true_states[run, k].to(torch.float64)))
        p = float(probability[run, k])
        exact = p if side else 1.0 - p
        belief = _belief_side(tree, event, side)
        lines += ["", f"- P(true side), the particle-filter reference: {exact:.4f}; the belief planned on: "
                      f"{belief:.4f} (event a = {list(event.normal)}, b = {event.offset:g})"]
    else:
        lines += ["", "- P(true side) under the particle-filter reference: not computed (pass --particles)"]
    lines += ["", f"![the plan at step {k}](step-{k:03d}.png)", ""]
    return "\n".join(lines)


def _belief_side(tree, event: HalfSpace, side: bool) -> float:
    """The root belief's weight on the true state's side of the event (its components' probabilities, weighted)."""
    from ..beliefs.mixture import GaussianMixture

    weights = tree.weights[0]
    mixture = GaussianMixture(torch.where(weights > 0, weights.log(), -math.inf)[None], tree.means[:1], tree.covs[:1])
    p = float(event.probability(mixture)[0])
    return p if side else 1.0 - p


def write_animation(again: SimulationResult, recorded: SimulationResult, system, run: int, steps, out: Path):
    """``run.gif`` (Pillow) and, where ffmpeg exists, ``run.mp4``: at each step the true state so far, the belief
    (mean and 2 sigma of the plotted state, its components) and the planned tree's predicted means. Returns the
    paths (None for a video not written)."""
    from matplotlib.animation import FFMpegWriter, PillowWriter
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    i = system.scenario.plotted_state if system.scenario else 0
    steps = list(steps)
    true_x = recorded.true_states[run, :, i].numpy()
    fig = _figure(figsize=(8, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    paths = [out / "run.gif"]
    writers = [PillowWriter(fps=2)]
    if FFMpegWriter.isAvailable():
        paths.append(out / "run.mp4")
        writers.append(FFMpegWriter(fps=2))
    last = steps[-1] + max(again.trees[steps[-1]][run].horizon, 1)
    for writer, path in zip(writers, paths):
        with writer.saving(fig, str(path), dpi=100):
            for k in steps:
                _draw_frame(ax, again.trees[k][run], system, true_x, k, i, last, run)
                writer.grab_frame()
    return paths[0], paths[1] if len(paths) > 1 else None


def _draw_frame(ax, tree, system, true_x: np.ndarray, k: int, i: int, last: int, run: int) -> None:
    ax.clear()
    scenario = system.scenario
    _decorate(ax, {} if scenario is None else {"walls": scenario.walls, "safety_limits": scenario.safety_limits,
                                               "state_label": scenario.state_label}, line="--")
    steps = tree.step + tree.depth.numpy()
    parent = tree.parent.numpy()
    path_p = tree.path_probability.numpy()
    means, covs, weights = tree.means.numpy(), tree.covs.numpy(), tree.weights.numpy()
    for node in range(1, tree.nodes):  # the planned tree: every component's mean along each branch
        up = parent[node]
        for c in range(weights.shape[1]):
            if weights[node, c] > 1e-3:
                ax.plot(steps[[up, node]], means[[up, node], c, i], color=f"C{c}",
                        alpha=0.15 + 0.85 * float(path_p[node] * weights[node, c]), lw=0.8)
    for c in range(weights.shape[1]):
        if weights[0, c] > 1e-3:
            std = math.sqrt(max(float(covs[0, c, i, i]), 0.0))
            ax.errorbar(k, means[0, c, i], yerr=2 * std, fmt="o", color=f"C{c}", alpha=max(float(weights[0, c]), 0.2),
                        capsize=3, label=f"belief component {c} (w = {weights[0, c]:.2f}), 2 sigma")
    ax.plot(np.arange(k + 1), true_x[:k + 1], "k-", lw=1.5, label="true state")
    ax.plot(k, true_x[k], "k*", ms=10)
    ax.set_xlim(-0.5, last + 0.5)
    ax.set_xlabel("time step k")
    if scenario is None:
        ax.set_ylabel(f"x_{i}")
    ax.set_title(f"run {run}, step {k}: the true state, the belief and the planned tree (expected cost "
                 f"{tree.expected_cost:.3f})", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    ax.figure.tight_layout()
