"""Run a scenario file from Python: load a TOML file, cut it down, run it into a temporary folder, print Table I.

``configs/tunnel_quick.toml`` is the main job's quick default (the paper's tunnel, seven methods). Here its
[experiment] table is overridden, as ``torchclf run FILE --runs 4 --steps 10 --seed 0 --methods ...`` would do, so the
example takes seconds. The result folder (``results.json`` and one sealed file per method and seed) lives in a
temporary directory that is removed at the end. Run it: ``python docs/examples/scenario_file.py``.
"""

import json
import tempfile
from pathlib import Path

import torch

from torchclf.report.tables import table_markdown
from torchclf.runs.config import load_config
from torchclf.runs.experiment import run_experiment

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]               # the repository: docs/examples/ -> ../..

config = load_config(ROOT / "configs" / "tunnel_quick.toml",
                     overrides={"runs": 4, "steps": 10, "seed": 0, "methods": ["ApproxCLF", "LQG", "Oracle"]})
print(f"{config.source}: {config.experiment.runs} runs x {config.experiment.steps} steps, "
      f"seeds {list(config.experiment.seed_list)}, methods {list(config.experiment.methods)}")

with tempfile.TemporaryDirectory() as folder:
    out = Path(folder) / "run"
    results = run_experiment(config, out, progress=None)  # returns results.json's content
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*.json"))
    print("written:", ", ".join(files))
    for label, record in results["methods"].items():
        summary = record["summary"]
        print(f"{label:>10}: total cost {summary['total_cost_mean']:7.2f}, safety stops {summary['safety_stops']}")
    print()
    print(table_markdown(json.loads((out / "results.json").read_text())))
