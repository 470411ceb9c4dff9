"""Figures from a results.json: Figs. 3-5 (sample runs, one run with its estimate, det P).

matplotlib is imported lazily and only through ``matplotlib.figure.Figure``
(no pyplot, no global backend switch), so importing torchclf never touches a
display or another program's matplotlib state.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .tables import FIG3_RUNS, partial_label

COLORS = {"ApproxCLF": "tab:green", "DiscreteCLF": "tab:blue", "LQG": "tab:red", "OLF": "tab:orange",
          "Oracle": "black"}


def _figure(**kwargs):
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def _array(nested) -> np.ndarray:
    return np.array([[np.nan if v is None else v for v in row] for row in nested], dtype=float)


def _color(label: str, index: int) -> str:
    """The planner family's colour for its plain label (e.g. "LQG"); variants ("LQG-GM") and others get C0-C9."""
    label = label.split(" (partial:")[0]
    if label in COLORS:
        return COLORS[label]
    palette = [f"C{i}" for i in range(10) if f"C{i}" not in ("C0", "C1", "C2", "C3")] + ["C0", "C1", "C2", "C3"]
    return palette[index % len(palette)]


def _main(results: dict) -> dict:
    """The main methods by their shown label (an interrupted method's marked with the seeds it holds)."""
    seeds = results.get("seeds", [results.get("seed")])
    return {partial_label(k, v, seeds): v for k, v in results["methods"].items()}


def _scenario(results: dict) -> dict:
    return results.get("scenario") or {}


def _decorate(ax, scenario: dict, line=":") -> None:
    """Grey bands beyond the walls and dashed safety limits of the plotted state, from the scenario."""
    walls, limits = scenario.get("walls"), scenario.get("safety_limits")
    if walls:
        span = 0.15 * (walls[1] - walls[0])
        ax.axhspan(walls[1], walls[1] + span, color="0.6"), ax.axhspan(walls[0] - span, walls[0], color="0.6")
        ax.set_ylim(walls[0] - span, walls[1] + span)
    if limits:
        for value in limits:
            ax.axhline(value, color="k", ls=line, lw=0.8)
    ax.set_ylabel(scenario.get("state_label", "x"))


def fig3_runs(results: dict, path: Path, runs_shown: int = FIG3_RUNS) -> Path:
    """Sample true trajectories of each method, with the scenario's walls and safety limits."""
    methods = _main(results)
    scenario = _scenario(results)
    fig = _figure(figsize=(9, 2.2 * len(methods)))
    axes = fig.subplots(len(methods), 1, sharex=True, squeeze=False)
    for i, (label, record) in enumerate(methods.items()):
        ax = axes[i, 0]
        true_x = _array(record["trajectories"]["true_state"])
        steps = np.arange(true_x.shape[1])
        _decorate(ax, scenario, line="--")
        runs = min(runs_shown, true_x.shape[0])
        for run in range(runs):
            ax.plot(steps, true_x[run], color=_color(label, i), lw=0.9, alpha=0.8)
            stop = record["stop_steps"][run]  # the first seed's runs come first
            if stop is not None and stop >= 0:  # the state that crossed the limit
                ax.plot(stop, true_x[run, stop], "kx", ms=7)
        ax.set_title(f"{label}: {record['summary']['safety_stops']} safety stops of {record['summary']['runs']} runs "
                     f"(first {runs} runs of seed {record['trajectories'].get('seed')} shown, x marks a stop)", fontsize=9)
    axes[-1, 0].set_xlabel("time step k")
    fig.suptitle("Fig. 3: sample true trajectories (walls grey, safety limits dashed)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def fig4_trajectories(results: dict, path: Path, run: int = 0) -> Path:
    """One run per method (same seed): (a) the true trajectory, (b) the estimate with +-3 sigma bands."""
    methods = _main(results)
    scenario = _scenario(results)
    fig = _figure(figsize=(9, 6.5))
    top, bottom = fig.subplots(2, 1, sharex=True)
    for i, (label, record) in enumerate(methods.items()):
        t = record["trajectories"]
        true_x, mean, std = (_array(t[key])[run] for key in ("true_state", "estimate", "estimate_std"))
        steps = np.arange(len(true_x))
        color = _color(label, i)
        top.plot(steps, true_x, color=color, label=label)
        if record.get("perfect_information"):
            continue  # the Oracle plans on the true state: it has no estimate to show (see the caption)
        bottom.plot(steps, mean, color=color, label=label)
        bottom.plot(steps, mean + 3 * std, color=color, ls="--", lw=0.7)
        bottom.plot(steps, mean - 3 * std, color=color, ls="--", lw=0.7)
        bottom.fill_between(steps, mean - 3 * std, mean + 3 * std, color=color, alpha=0.15)
        if "mixture" in t:
            _draw_components(bottom, t["mixture"], run, color)
    for ax in (top, bottom):
        _decorate(ax, scenario)
        ax.legend(fontsize=8, loc="upper right")
    top.set_title(f"(a) true system, run {run}", fontsize=9)
    mixtures = any("mixture" in record["trajectories"] for record in methods.values())
    bottom.set_title("(b) state estimate: mean, +-3 sigma" + ("\ndots: mixture components (opacity = weight, "
                                                               "bars +-1 sigma)" if mixtures else "")
                     + "; the Oracle uses the true state, so it has none", fontsize=9)
    bottom.set_xlabel("time step k")
    fig.suptitle("Fig. 4: one example run per method, common random numbers", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path

def _draw_components(ax, mixture: dict, run: int, color: str) -> None:
    """The mixture's components of one run over time: a dot at each component mean with +-1 sigma bars,
    opacity its weight (unused slots, of weight 0, are invisible)."""
    from matplotlib.colors import to_rgba

    weights, means, stds = (np.array(mixture[key][run], dtype=float) for key in ("weights", "means", "stds"))
    steps = np.broadcast_to(np.arange(weights.shape[0])[:, None], weights.shape)
    shown = np.isfinite(weights) & (weights > 1e-3)
    rgba = np.array([to_rgba(color, float(w)) for w in weights[shown]]).reshape(-1, 4)
    ax.scatter(steps[shown], means[shown], s=9, c=rgba, edgecolors="none")
    ax.vlines(steps[shown], means[shown] - stds[shown], means[shown] + stds[shown], colors=rgba, lw=0.8)


def fig5_covariance(results: dict, path: Path) -> Path:
    """Mean det(estimate covariance) over time, per method, log scale."""
    fig = _figure(figsize=(8, 4))
    ax = fig.subplots()
    for i, (label, record) in enumerate(_main(results).items()):
        det = np.array([np.nan if v is None else v for v in record["summary"]["mean_det_cov_per_step"]])
        if record.get("perfect_information"):  # a filter run beside the Oracle, on its trajectory; it does not use it
            ax.semilogy(np.arange(len(det)), det, color=_color(label, i), ls="--", label=f"{label} (filter unused)")
            continue
        ax.semilogy(np.arange(len(det)), det, color=_color(label, i), label=label)
    ax.set_xlabel("time step k")
    ax.set_ylabel("mean det(P_k)")
    ax.set_title("Fig. 5: estimation quality, mean determinant of the UKF covariance over the runs", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def all_figures(results: dict, out: Path) -> list[Path]:
    out = Path(out)
    paths = [fig3_runs(results, out / "fig3_runs.png"), fig4_trajectories(results, out / "fig4_trajectories.png"),
             fig5_covariance(results, out / "fig5_covariance.png")]
    return paths


def _ellipse(ax, mean: np.ndarray, cov: np.ndarray, color, alpha: float, sigmas: float = 2.0) -> None:
    """The ``sigmas``-sigma ellipse of a 2-D Gaussian (mean [2], cov [2, 2])."""
    from matplotlib.patches import Ellipse

    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    values = np.clip(values, 0.0, None)
    angle = np.degrees(np.arctan2(vectors[1, 1], vectors[0, 1]))
    ax.add_patch(Ellipse(mean, 2 * sigmas * np.sqrt(values[1]), 2 * sigmas * np.sqrt(values[0]), angle=angle,
                         facecolor="none", edgecolor=color, alpha=alpha, lw=0.8))


def _state_axes(system) -> tuple[int, int]:
    """The two states a plan's state-space panel shows: the plotted state and the next one."""
    first = system.scenario.plotted_state if system.scenario else 0
    return first, (first + 1) % system.state_dim


def _constraint_lines(ax, system, k: int, axes: tuple[int, int], vertical: bool = True) -> None:
    """The state constraints a'x <= b that involve only the panel's first state, as dashed lines (red)."""
    constraints = system.state_constraints
    if constraints is None:
        return
    A, b = (t.detach().cpu().numpy() for t in constraints.at(k))
    others = [i for i in range(A.shape[1]) if i != axes[0]]
    for row, offset in zip(A, b):
        if row[axes[0]] != 0 and not np.any(row[others]):
            value = offset / row[axes[0]]
            (ax.axvline if vertical else ax.axhline)(value, color="tab:red", ls="--", lw=0.9)


def plan_figure(tree, system, path: Path | None = None, title: str | None = None):
    """Three panels of one plan's ``PlanTree`` (``plan(keep_tree=True)``) on ``system``: (a) the nodes' means in
    state space (the plotted state and the next one) with 2-sigma ellipses, the branches' opacity their path
    probability, the state constraints dashed red; (b) the anticipated measurement of every branch against the
    step; (c) the controls against the step, with the input bounds. A Gaussian tree is coloured by path probability;
    a mixture's components get one colour each (C0, C1, ...), their ellipses' opacity the component weight. Returns
    the matplotlib Figure; with ``path`` it is also saved there (PNG, 130 dpi)."""
    from matplotlib import cm
    from matplotlib.colors import Normalize

    fig = _figure(figsize=(13, 4.3))
    space, measured, controls = fig.subplots(1, 3)
    i, j = _state_axes(system)
    to = lambda t: t.detach().cpu().numpy()  # noqa: E731
    depth, parent, path_p = to(tree.depth), to(tree.parent), to(tree.path_probability)
    means, covs, weights = to(tree.means), to(tree.covs), to(tree.weights)
    mean = to(tree.mean)
    steps = tree.step + depth
    components = weights.shape[1]
    norm = Normalize(0.0, 1.0)
    from matplotlib import colormaps

    colormap = colormaps["viridis"]
    shade = lambda p: colormap(norm(p))  # noqa: E731
    for node in range(tree.nodes):  # edges first, under the nodes
        up = parent[node]
        if up < 0:
            continue
        alpha = 0.25 + 0.75 * float(path_p[node])
        space.plot(mean[[up, node], i], mean[[up, node], j], color="0.45", lw=0.5 + 1.5 * path_p[node], alpha=alpha)
    for node in range(tree.nodes):
        for c in range(components):
            w = float(weights[node, c])
            if w <= 1e-3:
                continue
            color = shade(path_p[node]) if components == 1 else f"C{c}"
            alpha = 0.35 + 0.65 * (float(path_p[node]) if components == 1 else w)
            block = np.ix_([i, j], [i, j])
            _ellipse(space, means[node, c, [i, j]], covs[node, c][block], color, alpha)
            space.plot(*means[node, c, [i, j]], "o", ms=2.5, color=color, alpha=alpha)
    space.plot(*mean[0, [i, j]], "k*", ms=9, label=f"root (step {tree.step})")
    _constraint_lines(space, system, tree.step, (i, j))
    labels = _state_labels(system)
    space.set_xlabel(labels[i])
    space.set_ylabel(labels[j])
    space.autoscale_view()
    if components == 1:
        fig.colorbar(cm.ScalarMappable(norm=norm, cmap=colormap), ax=space, label="path probability")
        space.set_title("(a) anticipated beliefs: means, 2-sigma ellipses", fontsize=9)
    else:
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], color=f"C{c}", marker="o", ls="", label=f"hypothesis {c}") for c in range(components)]
        space.legend(handles=handles + [Line2D([], [], color="k", marker="*", ls="", label=f"root (step {tree.step})")],
                     fontsize=7, loc="best")
        space.set_title("(a) anticipated beliefs per hypothesis (opacity: weight)", fontsize=9)
    if components == 1:
        space.legend(fontsize=7, loc="best")
    y = to(tree.measurement)[:, 0]
    u = to(tree.control)[:, system.scenario.plotted_input if system.scenario else 0]
    for node in range(1, tree.nodes):
        up = parent[node]
        color = shade(path_p[node])
        if up > 0 and np.isfinite(y[up]) and np.isfinite(y[node]):
            measured.plot(steps[[up, node]], y[[up, node]], color="0.6", lw=0.6)
        if np.isfinite(u[node]) and np.isfinite(u[up]):
            controls.plot(steps[[up, node]], u[[up, node]], color="0.6", lw=0.6)
    finite = np.isfinite(y)
    if finite.any():
        measured.scatter(steps[finite], y[finite], c=[shade(p) for p in path_p[finite]], s=14, edgecolors="none")
    else:
        measured.text(0.5, 0.5, "this rule anticipates no measurement", ha="center", transform=measured.transAxes)
    measured.set_xlabel("time step k")
    measured.set_ylabel("anticipated measurement y" + (" (first)" if tree.measurement.shape[1] > 1 else ""))
    measured.set_title("(b) the representative measurement of each branch", fontsize=9)
    inner = np.isfinite(u)
    controls.scatter(steps[inner], u[inner], c=[shade(p) for p in path_p[inner]], s=14, edgecolors="none")
    for bound in (system.input_lower, system.input_upper):
        value = float(bound[system.scenario.plotted_input if system.scenario else 0])
        if math.isfinite(value):
            controls.axhline(value, color="k", ls=":", lw=0.9)
    controls.set_xlabel("time step k")
    controls.set_ylabel("control u (input bounds dotted)")
    controls.set_title("(c) the control of each node", fontsize=9)
    for ax in (measured, controls):
        ax.set_xticks(np.arange(tree.step, tree.step + tree.horizon + 1))
    chosen = tree.candidate_names[tree.chosen] if tree.candidate_names else str(tree.chosen)
    fig.suptitle(title or f"plan at step {tree.step}: expected cost {tree.expected_cost:.3f}, candidate "
                          f"'{chosen}' of {len(tree.candidate_costs)}, {tree.nodes} nodes", fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=130)
    return fig


def _state_labels(system) -> list[str]:
    """Axis labels of the states: the scenario's for the plotted one, x_i for the others."""
    labels = [f"x_{index}" for index in range(system.state_dim)]
    if system.scenario is not None:
        labels[system.scenario.plotted_state] = system.scenario.state_label
    return labels
