"""The belief-tree kernel's timing (``scripts/benchmark.py --kernel``): the batched kernel against a per-node loop,
tensor ops per UKF call, the URDF measurement model against the closed form, and eager against compiled."""

from __future__ import annotations

import itertools
import logging
import statistics
import time
from pathlib import Path

import torch

import torchclf as tc
from ..runs.cli import default_out
from ..runs.config import optimizer_label
from ..runs.store import check_new_output, environment, write_json_atomic

MAX_NODES = 10**6          # skip trees with more nodes (all roots, all depths)
NAIVE_EXPANSIONS = 1500    # node expansions the per-node loop times before extrapolating

log = logging.getLogger(__name__)


def rule_for(branches: int) -> tc.MeasurementRule:
    """L = 1: the paper's expected measurement; otherwise Gauss-Hermite with L points (p = 1)."""
    return tc.Expected() if branches == 1 else tc.GaussHermite(branches)


def time_call(function, min_seconds: float = 0.3, min_repeats: int = 3) -> float:
    """Median wall time (s) of ``function()`` after one warm-up call."""
    function()
    times = []
    start = time.perf_counter()
    while len(times) < min_repeats or time.perf_counter() - start < min_seconds:
        tick = time.perf_counter()
        function()
        times.append(time.perf_counter() - tick)
    return statistics.median(times)


def naive_forward(ukf: tc.UKF, rule: tc.MeasurementRule, root: tc.Gaussian, controls: torch.Tensor,
                  horizon: int, budget: int) -> tuple[float, int]:
    """Per-node Python loop over single-node UKF steps; stops after ``budget`` expansions.

    Returns (seconds, expansions done). Node (root b, depth d, index i) uses
    the per-node control ``controls[b, offset_d + i]`` like the kernel.
    """
    branches = rule.branches(ukf.system.measurement_dim)
    offsets = [sum(branches**e for e in range(d)) for d in range(horizon)]
    expansions, total = 0, 0.0
    start = time.perf_counter()
    with torch.no_grad():
        stack = [(root[b], b, 0, 0, 1.0) for b in range(root.batch_shape[0])]
        while stack and expansions < budget:
            belief, b, depth, index, weight = stack.pop()
            if depth == horizon:
                total += weight * float(ukf.expected_terminal_cost(belief))
                continue
            u = controls[b, offsets[depth] + index]
            total += weight * float(ukf.expected_stage_cost(belief, u, depth))
            predicted = ukf.predict(belief, u, depth)
            if rule.updates:
                prediction = ukf.predict_measurement(predicted, depth + 1)
                ys, weights = rule.points(ukf, predicted, prediction, depth + 1)
                for j in range(branches):
                    child = ukf.correct(predicted, prediction, ys[j])
                    stack.append((child, b, depth + 1, index * branches + j, weight * float(weights[j])))
            else:
                stack.append((predicted, b, depth + 1, index, weight))
            expansions += 1
    return time.perf_counter() - start, expansions


def tree_inputs(system: tc.System, horizon: int, branches: int, batch: int):
    """Seeded root beliefs [B] around the initial mean and per-node controls [B, T, 1] (requiring grad)."""
    generator = torch.Generator().manual_seed(0)
    dtype = system.dtype
    means = system.initial_mean + torch.randn(batch, 2, generator=generator, dtype=dtype)
    root = tc.Gaussian(means, system.initial_cov.expand(batch, 2, 2))
    controls = 0.2 * torch.rand(batch, tc.tree_control_count(horizon, branches), 1, generator=generator, dtype=dtype) - 0.1
    return root, controls.requires_grad_(True)


def forward_backward(ukf: tc.UKF, rule: tc.MeasurementRule, root: tc.Gaussian, controls: torch.Tensor, horizon: int):
    """One forward + backward pass of the tree's expected cost."""
    controls.grad = None
    tc.expand_tree(ukf, rule, root, horizon, controls=controls).expected_cost.sum().backward()


def urdf_kernel_ratio(horizon: int = 5, branches: int = 3, batch: int = 50, dtype=torch.float64) -> dict:
    """The kernel with the URDF walker's measurement model (pytorch-kinematics) against the closed form."""
    times = {}
    for robot in ("closed-form", "urdf"):
        system = tc.systems.tunnel(robot=robot, dtype=dtype)
        ukf, rule = tc.UKF(system), rule_for(branches)
        root, controls = tree_inputs(system, horizon, branches, batch)
        times[robot] = time_call(lambda: forward_backward(ukf, rule, root, controls, horizon))  # noqa: B023 (called now)
    return {"horizon": horizon, "branches": branches, "batch": batch, "closed_form_ms": 1e3 * times["closed-form"],
            "urdf_ms": 1e3 * times["urdf"], "ratio": times["urdf"] / times["closed-form"]}


def kernel_timing(horizons, branch_counts, batches, dtype=torch.float64) -> list[dict]:
    system = tc.systems.tunnel(dtype=dtype)
    ukf = tc.UKF(system)
    rows = []
    for horizon, branches, batch in itertools.product(horizons, branch_counts, batches):
        nodes_per_root = sum(tc.tree_nodes(horizon, branches))
        if nodes_per_root * batch > MAX_NODES:
            log.info("skip N=%d L=%d B=%d: %d nodes > %d", horizon, branches, batch, nodes_per_root * batch, MAX_NODES)
            continue
        rule = rule_for(branches)
        root, controls = tree_inputs(system, horizon, branches, batch)
        kernel_s = time_call(lambda: forward_backward(ukf, rule, root, controls, horizon))  # noqa: B023 (called now)
        expansions_total = batch * tc.tree_control_count(horizon, branches)
        naive_s, done = naive_forward(ukf, rule, root, controls.detach(), horizon, NAIVE_EXPANSIONS)
        naive_total_s = naive_s * expansions_total / done
        rows.append({"horizon": horizon, "branches": branches, "batch": batch, "nodes": nodes_per_root * batch,
                     "kernel_fwd_bwd_ms": 1e3 * kernel_s, "naive_fwd_ms": 1e3 * naive_total_s,
                     "naive_extrapolated": done < expansions_total, "naive_expansions_timed": done,
                     "speedup_vs_naive_fwd": naive_total_s / kernel_s})
        log.info("N=%d L=%d B=%-3d nodes=%-7d kernel fwd+bwd %8.2f ms   naive fwd %10.1f ms   x%.0f",
                 horizon, branches, batch, nodes_per_root * batch, 1e3 * kernel_s, 1e3 * naive_total_s,
                 naive_total_s / kernel_s)
    return rows


def ops_per_ukf_step(dtype=torch.float64) -> dict:
    """Tensor ops dispatched by one UKF predict, predict_measurement and update (tunnel, warm caches)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Counter(TorchDispatchMode):
        count = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            Counter.count += 1
            return func(*args, **(kwargs or {}))

    system = tc.systems.tunnel(dtype=dtype)
    ukf = tc.UKF(system)
    belief = tc.Gaussian(system.initial_mean.expand(4, 2), system.initial_cov.expand(4, 2, 2))
    u = torch.zeros(4, 1, dtype=dtype)
    steps = {"predict": lambda b: ukf.predict(b, u, 0), "predict_measurement": lambda b: ukf.predict_measurement(b, 1),
             "update": lambda b: ukf.update(b, system.measure(b.mean, 1), 1)}
    counts = {}
    for name, step in steps.items():
        step(belief)  # fill the constant caches first
        Counter.count = 0
        with Counter():
            step(belief)
        counts[name] = Counter.count
    return counts


def kernel_table(rows: list[dict]) -> str:
    lines = ["| N | L | B | nodes | kernel fwd+bwd (ms) | per-node loop fwd (ms) | speed-up |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        star = "*" if r["naive_extrapolated"] else ""
        lines.append(f"| {r['horizon']} | {r['branches']} | {r['batch']} | {r['nodes']} | {r['kernel_fwd_bwd_ms']:.2f} "
                     f"| {r['naive_fwd_ms']:.1f}{star} | {r['speedup_vs_naive_fwd']:.0f}x |")
    lines.append("")
    lines.append(f"\\* extrapolated linearly from the first {NAIVE_EXPANSIONS} node expansions of the per-node loop.")
    return "\n".join(lines) + "\n"


COMPILED_CASES = (  # (label, horizon, rule, mixture components)
    ("ApproxCLF N=10, expected", 10, "expected", 1),
    ("ApproxCLF-GM N=10, expected, K=2", 10, "expected", 2),
    ("ApproxCLF N=5, Gauss-Hermite 3", 5, "gauss-hermite-3", 1),
)
PLAN_CALLS = 10   # plan calls timed per (case, batch, mode); the median is reported


def compiled_roots(system: tc.System, batch: int, components: int):
    """Seeded roots [B] near the initial belief: Gaussians, or K-component mirror mixtures."""
    generator = torch.Generator().manual_seed(1)
    means = system.initial_mean + 0.5 * torch.randn(batch, 2, generator=generator, dtype=system.dtype)
    if components == 1:
        return tc.Gaussian(means, system.initial_cov.expand(batch, 2, 2))
    mirrored = torch.stack([means, -means], dim=1)
    weights = torch.tensor([0.7, 0.3], dtype=system.dtype).log().expand(batch, 2)
    return tc.GaussianMixture(weights, mirrored, system.initial_cov.expand(batch, 2, 2, 2))


def compiled_timing(batches=(1, 50)) -> list[dict]:
    """Eager against compiled on the tunnel with the ISAS UKF, one run: the tree's forward, forward + backward and a
    whole ApproxCLF plan (its default optimizer), median times, each compile, and the compiled calls per plan. The
    compiled tree is what the planner runs: a chain in blocks (``CompiledChain``), any other tree a depth step at a
    time (``CompiledDepthStep``)."""
    from torchclf.runs.config import parse_rule
    from torchclf.planners import ApproxCLF, ApproxCLFSettings
    from torchclf.tree.kernel import CompiledChain, CompiledDepthStep

    system = tc.systems.tunnel()
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    rows = []
    for label, horizon, rule_name, components in COMPILED_CASES:
        rule = parse_rule(rule_name)
        chain = CompiledChain.applies(rule, horizon, components, system.measurement_dim)
        part = CompiledChain.shared(ukf, rule, horizon) if chain else CompiledDepthStep.shared(ukf, rule)
        for batch in batches:
            root = compiled_roots(system, batch, components)
            branches = rule.branches(system.measurement_dim, components)
            controls = (0.1 * torch.randn(batch, tc.tree_control_count(horizon, branches), 1, dtype=system.dtype,
                                          generator=torch.Generator().manual_seed(2))).requires_grad_(True)
            row = {"case": label, "batch": batch, "horizon": horizon, "rule": rule_name, "components": components,
                   "compiled": f"chain, {part.block} depths a call" if chain else "depth step"}

            def cost(compiled):
                if compiled is None or not chain:
                    return tc.expand_tree(ukf, rule, root, horizon, controls=controls, step=compiled).expected_cost  # noqa: B023
                return compiled(root, controls, 0).expected_cost  # noqa: B023

            def forward_backward(compiled):
                controls.grad = None  # noqa: B023
                cost(compiled).sum().backward()

            for mode, compiled in (("eager", None), ("compiled", part)):
                before = part.compile_seconds
                tick = time.perf_counter()
                with torch.no_grad():
                    cost(compiled)
                first_forward = time.perf_counter() - tick
                tick = time.perf_counter()
                forward_backward(compiled)
                first_backward = time.perf_counter() - tick
                if compiled is not None:
                    row["compile_s"] = part.compile_seconds - before + first_backward
                    row["first_forward_s"], row["first_backward_s"] = first_forward, first_backward

                def forward():
                    with torch.no_grad():
                        cost(compiled)  # noqa: B023
                row[f"{mode}_forward_ms"] = 1e3 * time_call(forward)
                row[f"{mode}_fwd_bwd_ms"] = 1e3 * time_call(lambda: forward_backward(compiled))  # noqa: B023
                planner = ApproxCLF(system, ApproxCLFSettings(horizon=horizon, measurement_rule=rule,
                                                              compile=compiled is not None), estimator=ukf,
                                    components=components)
                planner.plan(root, 0)  # warm-up (and, compiled, any shape not seen yet)
                times, calls = [], planner.compiled_calls
                for _ in range(PLAN_CALLS):
                    planner.reset()
                    tick = time.perf_counter()
                    planner.plan(root, 0)
                    times.append(time.perf_counter() - tick)
                row[f"{mode}_plan_ms"] = 1e3 * statistics.median(times)
                if compiled is not None:
                    row["compiled_calls_per_plan"] = (planner.compiled_calls - calls) / PLAN_CALLS
                row["optimizer"] = optimizer_label(planner.optimizer())
            rows.append(row)
            log.info("%s B=%d: fwd+bwd eager %.2f ms, compiled %.2f ms; plan eager %.1f ms, compiled %.1f ms "
                     "(compile %.1f s, %.0f compiled calls a plan)", label, batch, row["eager_fwd_bwd_ms"],
                     row["compiled_fwd_bwd_ms"], row["eager_plan_ms"], row["compiled_plan_ms"],
                     row.get("compile_s", 0.0), row["compiled_calls_per_plan"])
    return rows


def compiled_table(rows: list[dict]) -> str:
    lines = ["| case | robots | optimizer | compiled as | forward eager / compiled (ms) | fwd + bwd eager / compiled (ms) | "
             "whole plan eager / compiled (ms) | plan ratio | compiled calls a plan | compile (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['batch']} | {r['optimizer']} | {r['compiled']} | {r['eager_forward_ms']:.2f} / "
                     f"{r['compiled_forward_ms']:.2f} | {r['eager_fwd_bwd_ms']:.2f} / {r['compiled_fwd_bwd_ms']:.2f} | "
                     f"{r['eager_plan_ms']:.1f} / {r['compiled_plan_ms']:.1f} | "
                     f"{r['eager_plan_ms'] / r['compiled_plan_ms']:.2f}x | {r['compiled_calls_per_plan']:.0f} | "
                     f"{r['compile_s']:.1f}{'' if r['compile_s'] > 0.5 else ' (compiled before)'} |")
    lines.append("")
    lines.append("Compiled: a chain (one branch per node) runs in blocks of depths, one compiled call each "
                 "(``tree.CompiledChain``); any other tree one compiled depth step per depth (``tree.CompiledDepthStep``); "
                 "inductor, dynamic batch, autograd through them; the Newton loop, line search and LQG start stay eager. "
                 "The first call of a belief kind compiles its graphs and their backward; later rows reuse them. "
                 "Medians of repeated calls, one torch thread.")
    return "\n".join(lines) + "\n"


def kernel_job(args) -> int:
    out = args.out or default_out("kernel-")
    check_new_output(out, ("kernel.json", "kernel.md"))
    started = time.perf_counter()
    rows = kernel_timing(args.horizons, args.branches, args.batches, getattr(torch, args.dtype or "float64"))
    ops = ops_per_ukf_step(getattr(torch, args.dtype or "float64"))
    urdf = urdf_kernel_ratio(dtype=getattr(torch, args.dtype or "float64"))
    compiled = compiled_timing()
    table = kernel_table(rows) + "\nTensor ops per UKF call (forward): " + ", ".join(
        f"{name} {count}" for name, count in ops.items()) + "\n" + (
        f"\nURDF measurement model (pytorch-kinematics) at N={urdf['horizon']}, L={urdf['branches']}, B={urdf['batch']}: "
        f"{urdf['urdf_ms']:.1f} ms vs closed form {urdf['closed_form_ms']:.1f} ms, {urdf['ratio']:.1f}x\n") + (
        "\nEager against compiled (tunnel, ISAS UKF, float64):\n\n" + compiled_table(compiled))
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    result = {"job": "kernel", "config": config, "seed": 0, "environment": environment(),
              "wall_time_s": time.perf_counter() - started, "rows": rows, "ops_per_ukf_call": ops,
              "urdf_measurement": urdf, "compiled": compiled}
    write_json_atomic(out / "kernel.json", result)
    (out / "kernel.md").write_text(table)
    print(table)
    print(f"wrote {out / 'kernel.json'} and {out / 'kernel.md'} in {result['wall_time_s']:.0f} s")
    return 0


