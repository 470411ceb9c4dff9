"""The ``torchclf`` command line: run a scenario, redraw its figures, print its table.

    torchclf run CONFIG.toml [--runs N] [--steps N] [--seed S | --seeds S1 S2 ...] [--methods A B]
                             [--out DIR] [--resume DIR] [--workers N]
    torchclf sweep SWEEP.toml [--backend serial|ray] [--address ADDR] [--workers N] [--out DIR] [--resume DIR]
                              [--runs N] [--steps N] [--seeds S1 S2 ...]
    torchclf plot RESULTS_DIR      (a run's folder, or a sweep's)
    torchclf table RESULTS_DIR
    torchclf audit RESULTS_DIR --method NAME [--particles N]
    torchclf compile CONFIG.toml [--methods A B]   (compile its belief trees once; later runs load them from disk)
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from datetime import datetime
from pathlib import Path

from .config import ConfigError, load_config
from .pool import WorkerLost
from .store import ResultsError

log = logging.getLogger("torchclf")


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The options shared by ``torchclf run`` and ``scripts/benchmark.py``."""
    parser.add_argument("--runs", type=int, help="Monte Carlo runs (overrides [experiment] runs)")
    parser.add_argument("--steps", type=int, help="time steps per run")
    parser.add_argument("--seed", type=int, help="seed of the common random numbers")
    parser.add_argument("--seeds", type=int, nargs="+", help="several seeds: run once per seed and pool the tables")
    parser.add_argument("--methods", nargs="+", help="methods to compare (names of [planners.NAME] tables or types)")
    parser.add_argument("--device", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--dtype", choices=["float64", "float32"])
    parser.add_argument("--system", nargs="+", metavar="KEY=VALUE", default=[],
                        help="override [system] keywords, values in TOML syntax, e.g. --system measurement_noise=1.0")
    parser.add_argument("--robot", choices=["closed-form", "urdf"],
                        help="shorthand for --system robot=VALUE (the tunnel walker: closed form, or the URDF body "
                             "with footprint-based safety stops)")
    parser.add_argument("--out", type=Path, help="output folder (default results/<timestamp>)")
    parser.add_argument("--resume", type=Path, metavar="DIR", help="continue an interrupted run in DIR")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes for the (method, seed) simulations, one torch thread each (default: "
                             "$TORCHCLF_WORKERS, else the machine's cores; 1 runs them in this process); the records "
                             "are the same either way")


def check_options(args) -> None:
    """Refuse options that contradict each other, or that the command would drop without a word."""
    backend, address = getattr(args, "backend", None), getattr(args, "address", None)
    if getattr(args, "command", None) == "sweep" and args.workers is not None and backend != "ray" and not address:
        raise ConfigError(f"--workers {args.workers}: applies to --backend ray (the serial backend runs one task "
                          "at a time)")
    if address and backend == "serial":
        raise ConfigError(f"--backend serial and --address {address}: an address is a Ray cluster; give one")
    system = [pair.partition("=")[0].strip() for pair in getattr(args, "system", None) or []]
    repeated = sorted({key for key in system if system.count(key) > 1})
    if repeated:
        raise ConfigError(f"--system {repeated[0]}: given more than once")
    if getattr(args, "robot", None) is not None and "robot" in system:
        raise ConfigError(f"--robot {args.robot} and --system robot=...: give one of them")
    if getattr(args, "seed", None) is not None and getattr(args, "seeds", None):
        raise ConfigError(f"--seed {args.seed} and --seeds {' '.join(map(str, args.seeds))}: give one of them")
    if getattr(args, "branching", None) and getattr(args, "command", None) == "run":
        raise ConfigError("--branching: the branching comparison is a sweep now: torchclf sweep "
                          "configs/sweeps/branching.toml (or python scripts/benchmark.py --branching)")
    resume, out = getattr(args, "resume", None), getattr(args, "out", None)
    if resume is not None and out is not None and Path(resume).resolve() != Path(out).resolve():
        raise ConfigError(f"--resume {resume} and --out {out}: a resumed run writes into its own folder; give one")


def default_out(prefix: str = "") -> Path:
    """results/<prefix><timestamp>, with a suffix where a run started in the same second took that name."""
    stamp = Path("results") / datetime.now().strftime(f"{prefix}%Y%m%d-%H%M%S")
    candidate, index = stamp, 1
    while candidate.exists() or candidate.is_symlink():
        candidate = stamp.with_name(f"{stamp.name}-{index}")
        index += 1
    return candidate


def overrides_of(args) -> dict:
    methods = tuple(args.methods) if args.methods else None
    seeds = tuple(args.seeds) if args.seeds else None
    system = system_overrides(args.system)
    if args.robot is not None:
        system["robot"] = args.robot
    return {"runs": args.runs, "steps": args.steps, "seed": args.seed, "seeds": seeds, "methods": methods,
            "device": args.device, "dtype": args.dtype, "system": system or None}


def system_overrides(pairs: list[str]) -> dict:
    """["key=value", ...] with TOML values -> {key: value}; a malformed pair is a ConfigError."""
    from .config import tomllib

    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--system {pair!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = tomllib.loads(f"value = {value}")["value"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value  # a bare word is a string, e.g. robot=urdf
    return out


def write_report(out: Path, cost: str = "stop-adjusted") -> list[Path]:
    """table.md and the figures from OUT/results.json, the comparisons in ``cost`` ("stop-adjusted" or
    "executed"); for a sweep folder sweep.json, sweep.md and sweep.png from its task files (always both costs,
    paired on the stop-adjusted one). results.json and the task files are only read; a folder that cannot be
    written is a ConfigError."""
    out = Path(out)
    if cost != "stop-adjusted" and (out / "sweep.json").exists():
        raise ConfigError(f"--cost {cost}: a sweep report shows both costs and pairs the stop-adjusted one; --cost "
                          "applies to the table of a results folder")
    try:
        return _write_report(out, cost)
    except OSError as error:
        raise ConfigError(f"{out}: cannot write the report there ({error.strerror or error}); its results are "
                          "unchanged") from None


def _write_report(out: Path, cost: str) -> list[Path]:
    from ..report import figures as plots
    from ..report.tables import table_markdown
    from .store import DamagedResults, load_results

    if (out / "sweep.json").exists():
        from .sweeps import write_sweep_report

        summary = write_sweep_report(out)
        status = summary["status"]
        log.info("rewrote %s, sweep.md and sweep.png from %d task files (%d not pooled)", out / "sweep.json",
                 status["done"], status.get("files_not_pooled", 0))
        return [out / name for name in ("sweep.json", "sweep.md", "timing.md", "sweep.png") if (out / name).exists()]
    results_path = out / "results.json"
    if not out.is_dir():
        raise ConfigError(f"{out}: {'is a file, not a results folder' if out.exists() else 'no such folder'}")
    if not results_path.exists():
        raise ConfigError(f"{out}: no results.json (run `torchclf run` first)")
    try:
        results = load_results(results_path)
        (out / "table.md").write_text(table_markdown(results, cost))
        written = [out / "table.md", *plots.all_figures(results, out)]
    except ResultsError as error:
        hint = (f"; rebuild it from its simulation files with `torchclf run CONFIG --resume {out}`"
                if isinstance(error, DamagedResults) and "--resume" not in str(error) and (out / "methods").is_dir()
                else "")
        raise ConfigError(str(error) + hint) from None
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, ZeroDivisionError) as error:  # still malformed
        raise ConfigError(f"{results_path}: a value has the wrong form ({type(error).__name__}: {error})") from None
    return written


def run_from_args(config_path: Path, args) -> Path:
    """Load the config with the command-line overrides, run it, write the report; return the output folder."""
    from .experiment import run_experiment

    check_options(args)
    config = load_config(config_path, overrides_of(args))
    out = args.resume or args.out or default_out()
    started = time.perf_counter()
    run_experiment(config, out, resume=args.resume is not None, workers=workers_of(args, config.experiment.device))
    written = write_report(out)
    print((out / "table.md").read_text())
    print(f"wall time {time.perf_counter() - started:.0f} s; wrote " + ", ".join(str(p) for p in [out / "results.json", *written]))
    return out


def workers_of(args, device: str = "cpu") -> int:
    """--workers, checked; where it is not given, ``pool.default_workers`` for the run's device."""
    from .pool import check_workers, default_workers

    workers = getattr(args, "workers", None)
    try:
        return default_workers(device) if workers is None else check_workers(workers)
    except ValueError as error:
        raise ConfigError(str(error)) from None


def sweep_from_args(args) -> Path:
    """Validate the sweep file (every cell), run its tasks, write and print the report; return the folder."""
    from .sweeps import load_sweep, run_sweep

    check_options(args)
    sweep = load_sweep(args.sweep, runs=args.runs, steps=args.steps, seeds=tuple(args.seeds) if args.seeds else None)
    out = args.resume or args.out or default_out("sweep-")
    backend = "ray" if args.address else (args.backend or "serial")
    started = time.perf_counter()
    summary = run_sweep(sweep, out, backend=backend, workers=args.workers, address=args.address,
                        resume=args.resume is not None)
    print((out / "sweep.md").read_text())
    print(f"wall time {time.perf_counter() - started:.0f} s ({backend}); wrote {out / 'sweep.json'}, "
          f"{out / 'sweep.md'}, {out / 'sweep.png'} and {summary['status']['done']} task files under {out / 'tasks'}")
    if summary["status"]["failed"]:
        raise SweepFailed(f"{summary['status']['failed']} task(s) failed; see {out / 'sweep.md'} and rerun with "
                          f"--resume {out}")
    return out


class SweepFailed(RuntimeError):
    """Some tasks of a sweep raised (the others completed and are written)."""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="torchclf", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run a scenario file")
    run.add_argument("config", type=Path)
    add_run_arguments(run)
    run.add_argument("--branching", action="store_true", help=argparse.SUPPRESS)  # gone: refused with the sweep
    sweep = commands.add_parser("sweep", help="run a sweep file: axes x methods x seeds, serially or on Ray")
    sweep.add_argument("sweep", type=Path)
    sweep.add_argument("--backend", choices=["serial", "ray"], help="serial (the default) or ray")
    sweep.add_argument("--address", help="an existing Ray cluster (e.g. auto or ray://HOST:10001); implies --backend ray")
    sweep.add_argument("--workers", type=int, help="CPUs of the local Ray instance (default: all)")
    sweep.add_argument("--out", type=Path, help="output folder (default results/sweep-<timestamp>)")
    sweep.add_argument("--resume", type=Path, metavar="DIR", help="continue an interrupted sweep in DIR")
    sweep.add_argument("--runs", type=int, help="Monte Carlo runs per task (overrides the sweep's)")
    sweep.add_argument("--steps", type=int, help="time steps per run")
    sweep.add_argument("--seeds", type=int, nargs="+", help="seeds (overrides [sweep] seeds)")
    for name, text in [("plot", "redraw the figures of a results folder"), ("table", "print the table of a results folder")]:
        report = commands.add_parser(name, help=text)
        report.add_argument("results", type=Path)
        report.add_argument("--cost", choices=["stop-adjusted", "executed"], default="stop-adjusted",
                            help="the cost of the medians, bootstrap intervals, ratios and paired differences "
                                 "(default: stop-adjusted)")
    audit = commands.add_parser("audit", help="compare a method's recorded beliefs with a large particle filter on the "
                                              "same measurements, and replay its safety stops")
    audit.add_argument("results", type=Path)
    audit.add_argument("--method", required=True, help="the method's name in the results folder")
    audit.add_argument("--particles", type=int, default=100_000, help="particles of the reference filter")
    audit.add_argument("--no-explain", action="store_true", help="only read DIR: do not explain the plans before "
                                                                  "each stop into DIR/explain/")
    explain = commands.add_parser("explain", help="replan steps of one recorded run and draw the trees its planner "
                                                  "anticipated: plan figures, notes, an animation")
    explain.add_argument("results", type=Path)
    explain.add_argument("--method", required=True, help="the method's name in the results folder")
    explain.add_argument("--seed", type=int, required=True)
    explain.add_argument("--run", type=int, required=True, help="the run's index within its seed (0-based)")
    explain.add_argument("--steps", help="a:b, the steps a..b-1 (default: the 10 before the run's stop, else its "
                                         "first 10)")
    explain.add_argument("--out", type=Path, help="a new or empty output folder (default "
                                                  "RESULTS/explain/METHOD-seed-S-run-R)")
    explain.add_argument("--particles", type=int, help="also compute the particle-filter reference's P(true side) "
                                                       "with this many particles (as torchclf audit)")
    precompiled = commands.add_parser("compile", help="compile a scenario's belief trees into torchclf's cache folder, "
                                                      "and print what was compiled and how long it took")
    precompiled.add_argument("config", type=Path)
    precompiled.add_argument("--methods", nargs="+", help="methods to compile (default: the config's)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    def command() -> None:
        if args.command == "run":
            run_from_args(args.config, args)
        elif args.command == "sweep":
            sweep_from_args(args)
        elif args.command == "audit":
            from .audit import audit_markdown

            if args.particles < 2:
                raise ConfigError(f"--particles {args.particles}: must be at least 2")
            try:
                print(audit_markdown(args.results, args.method, args.particles, explain=not args.no_explain), end="")
            except ValueError as error:  # a record that cannot be replayed, or a particle filter too large
                raise ConfigError(f"audit: {error}") from None
        elif args.command == "explain":
            from .audit import explain_folder
            from .explain import explain_run, parse_steps

            if args.particles is not None and args.particles < 2:
                raise ConfigError(f"--particles {args.particles}: must be at least 2")
            out = args.out or explain_folder(args.results, args.method, args.seed, args.run)
            steps = None if args.steps is None else parse_steps(args.steps)
            explained = explain_run(args.results, args.method, args.seed, args.run, out, steps, args.particles)
            for path in [*explained.figures, *explained.notes, explained.animation, explained.video]:
                if path is not None:
                    print(path)
        elif args.command == "compile":
            from .precompile import precompile, report

            config = load_config(args.config, {"methods": tuple(args.methods)} if args.methods else None)
            print(report(precompile(config)), end="")
        elif args.command == "plot":
            for path in write_report(args.results, args.cost):
                print(path)
        else:
            write_report(args.results, args.cost)
            table = "sweep.md" if (args.results / "sweep.json").exists() else "table.md"
            print((args.results / table).read_text())
    return exit_code("torchclf", command)


def exit_code(program: str, command) -> int:
    """Run ``command()``; a config error exits 2 with its message, an interrupt 130 (results kept)."""
    try:
        command()
    except (ConfigError, ResultsError) as error:
        print(f"{program}: {error}", file=sys.stderr)
        return 2
    except (SweepFailed, WorkerLost) as error:
        print(f"{program}: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as interrupt:
        print(f"\n{program}: {interrupt or 'interrupted'}; rerun with --resume DIR to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
