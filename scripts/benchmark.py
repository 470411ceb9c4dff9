#!/usr/bin/env python
"""torchclf's main job: reproduce the paper's Table I and Figs. 3-5, compare measurement branching.

    python scripts/benchmark.py                 # quick default: configs/tunnel_quick.toml (50 runs x 50 steps, seeds 0-2)
    python scripts/benchmark.py --paper         # configs/tunnel.toml: 50 x 50 on seed 0, all methods + branching
    python scripts/benchmark.py --paper --seeds 0 1 2   # the same on three seeds, pooled
    python scripts/benchmark.py --branching     # also run the branching sweep at the config's runs, steps, seeds
    python scripts/benchmark.py --peers         # configs/peers.toml: MPPI and NMPC beside LQG and ApproxCLF (peers extra)
    python scripts/benchmark.py --config FILE   # any scenario file
    python scripts/benchmark.py --resume DIR    # continue an interrupted run
    python scripts/benchmark.py --check DIR     # rerun DIR's recorded config into --out; are the numbers the same?
    python scripts/benchmark.py --kernel        # time the belief-tree kernel against a per-node loop
    python scripts/benchmark.py --planners      # latency and optimum quality of every planner (configs/planners.toml)
    python scripts/benchmark.py --planners --compiled   # the same, every variant eager and compiled side by side

Results go to --out (default results/<timestamp>): results.json (config, seeds,
versions, machine, pooled and per-seed summaries, per-run totals and stops),
table.md, fig3_runs.png, fig4_trajectories.png, fig5_covariance.png. Each (method, seed)
simulation is written as soon as it finishes. With --branching (and --paper) the
measurement-branching comparison, configs/sweeps/branching.toml, runs as a sweep into
OUT/branching/ (sweep.json, sweep.md, timing.md, sweep.png) with the one-step information accounting
information.md. Sweeps over settings and seeds: ``torchclf sweep`` (configs/sweeps/).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing

from torchclf.runs.cli import add_run_arguments, default_out, exit_code, overrides_of, run_from_args  # noqa: E402
from torchclf.runs.config import load_config  # noqa: E402

def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--paper", action="store_true", help="the paper's setup: configs/tunnel.toml with branching")
    parser.add_argument("--config", type=Path, help="a TOML scenario file (default configs/tunnel_quick.toml)")
    parser.add_argument("--kernel", action="store_true", help="time the rollout kernel instead")
    parser.add_argument("--planners", action="store_true",
                        help="time every planner of the config (default configs/planners.toml) and compare optimizers")
    parser.add_argument("--compiled", action="store_true",
                        help="--planners: measure every variant eager and compiled, side by side (compiles per method)")
    parser.add_argument("--horizons", type=int, nargs="+", default=[3, 5, 7], help="--kernel: horizons")
    parser.add_argument("--branches", type=int, nargs="+", default=[1, 3, 5], help="--kernel: branch counts")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 50], help="--kernel: root batches")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 on shared machines)")
    parser.add_argument("--peers", action="store_true",
                        help="the peers' comparison: configs/peers.toml (MPPI, NMPC; needs pip install -e \".[peers]\")")
    parser.add_argument("--branching", action="store_true",
                        help="also run the measurement-branching sweep (configs/sweeps/branching.toml) into OUT/branching")
    parser.add_argument("--check", type=Path, metavar="DIR",
                        help="rerun the configuration recorded in DIR/results.json into --out (default "
                             "results/check-<timestamp>) and report per method whether the numbers are the same")
    add_run_arguments(parser)
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads {args.threads}: must be at least 1")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    if args.check:
        return check_job(args)
    if args.workers is not None and (args.kernel or args.planners):
        parser.error("--workers: --kernel and --planners time plans in this process; --workers is for a scenario's "
                     "simulations")
    if args.kernel:
        from torchclf.bench.kernel import kernel_job

        return kernel_job(args)
    configs = ROOT / "configs"
    if args.planners:
        from torchclf.bench.planners import planner_job

        out = args.out or default_out("planners-")

        def job():
            planner_job(args.config or configs / "planners.toml", out, args.methods, compiled=args.compiled)
            print(f"wrote {out / 'planners.json'} and {out / 'planners.md'}")
        return exit_code("benchmark", job)
    if sum(map(bool, (args.paper, args.peers, args.config))) > 1:
        parser.error("--paper, --peers and --config each name the scenario: give one")
    config = args.config or (configs / "tunnel.toml" if args.paper else configs / "peers.toml" if args.peers
                             else configs / "tunnel_quick.toml")

    def job():
        branching = branching_sweep(config, args) if args.branching or args.paper else None  # checked first
        out = run_from_args(config, args)
        if branching is not None:
            run_branching(*branching, out / "branching", resume=args.resume is not None)
    return exit_code("benchmark", job)


def check_job(args) -> int:
    """--check DIR: rerun, compare, print check.md; exit 1 where a method's numbers are not reproduced."""
    from torchclf.runs.check import check_results, passed
    from torchclf.runs.config import ConfigError

    others = [f"--{name}" for name in ("paper", "peers", "config", "branching", "kernel", "planners", "compiled",
                                       "resume", "runs", "steps", "seed", "seeds", "methods", "device", "dtype",
                                       "robot")
              if getattr(args, name.replace("-", "_"), None) not in (None, False)] + (["--system"] if args.system else [])
    outcome = {"report": {"methods": []}}

    def job():
        if others:
            raise ConfigError(f"--check reruns exactly what {args.check} records: {', '.join(others)} would change it")
        if args.workers is not None:
            raise ConfigError(f"--workers {args.workers}: --check takes no --workers; it reruns the runs one after "
                              f"the other, with the torch threads that {args.check} records (leave --workers out)")
        out = args.out or default_out("check-")
        outcome["report"] = check_results(args.check, out)
        print((out / "check.md").read_text())
    code = exit_code("benchmark", job)
    return code if code or passed(outcome["report"]) else 1


def branching_sweep(config: Path, args):
    """configs/sweeps/branching.toml at the runs, steps, seeds, dtype, device and [system] overrides of ``config``
    (with the command line's): (the sweep, its base config). Refused, before anything runs, where ``config`` runs
    another system or estimator than the sweep's base: its rows would not compare with the main table."""
    from torchclf.runs.config import ConfigError
    from torchclf.runs.sweeps import load_sweep

    overrides = overrides_of(args)
    main = load_config(config, overrides)
    experiment = main.experiment
    path = ROOT / "configs" / "sweeps" / "branching.toml"
    sweep = load_sweep(path, runs=experiment.runs, steps=experiment.steps, seeds=experiment.seed_list,
                       dtype=experiment.dtype, device=experiment.device, system=overrides["system"])
    base = load_config(sweep.base, {k: overrides[k] for k in ("dtype", "device", "system")})
    for table in ("system", "estimator"):
        if main.to_dict()[table] != base.to_dict()[table]:
            raise ConfigError(f"--branching runs configs/sweeps/branching.toml on the [{table}] of {sweep.base} "
                              f"({base.to_dict()[table]}), but {config} has {main.to_dict()[table]}: its rows would not "
                              "compare with the main table; run a sweep of your own (torchclf sweep) instead")
    return sweep, base


def run_branching(sweep, base, out: Path, resume: bool) -> None:
    """Run the branching sweep into ``out``, with the one-step information accounting of its rules in
    information.md and information.json (sealed, with its config and versions)."""
    from torchclf.report.tables import information_markdown
    from torchclf.runs.experiment import information_accounting
    from torchclf.runs.provenance import seal
    from torchclf.runs.store import environment, write_json_atomic
    from torchclf.runs.sweeps import run_sweep

    run_sweep(sweep, out, resume=resume and out.exists())
    rules = tuple(rule for name in sweep.methods if (rule := _rule_of(base, name)) is not None)
    accounting = information_accounting(base, rules)
    write_json_atomic(out / "information.json", seal({"kind": "information accounting", "config": base.to_dict(),
                                                      "rules": list(rules), "environment": environment(),
                                                      "rows": accounting}))
    (out / "information.md").write_text(information_markdown(accounting))
    for name in ("sweep.md", "timing.md", "information.md"):
        if (out / name).exists():
            print((out / name).read_text())


def _rule_of(config, name: str) -> str | None:
    """The measurement rule of an anticipating method of ``config``, as scenario files spell it (None for OLF)."""
    from torchclf.runs.config import rule_name

    kind, settings = config.planner_spec(name)
    return None if kind == "OLF" else rule_name(settings.measurement_rule)


if __name__ == "__main__":
    raise SystemExit(main())
