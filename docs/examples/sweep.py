"""A small sweep, run serially: one scenario file varied along an axis, every (cell, method, seed) one task.

The sweep file is written into a temporary folder: its base is ``configs/tunnel_quick.toml``, its axis
ApproxCLF's horizon, against LQG on the same noise, on two seeds. ``torchclf sweep FILE`` runs the same
(``--backend ray`` spreads the tasks over a Ray instance; the result files are the same, byte for byte).
The shipped sweeps are in ``configs/sweeps/``. Run it: ``python docs/examples/sweep.py``.
"""

import tempfile
from pathlib import Path

import torch

from torchclf.runs.sweeps import load_sweep, run_sweep

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]               # the repository: docs/examples/ -> ../..
BASE = (ROOT / "configs" / "tunnel_quick.toml").as_posix()

SWEEP = f"""
base = "{BASE}"                        # a path relative to the sweep file, or absolute as here

[experiment]                           # overrides of the base: runs, steps, methods
runs = 3
steps = 8
methods = ["ApproxCLF", "LQG"]

[sweep]
"planners.ApproxCLF.horizon" = [2, 4]  # the axis: a dotted key of the scenario file and its values
seeds = [0, 1]
reference = "LQG"                      # paired differences against LQG
"""

with tempfile.TemporaryDirectory() as folder:
    path = Path(folder) / "horizon.toml"
    path.write_text(SWEEP)
    sweep = load_sweep(path)                             # every cell is validated before anything runs
    print(f"{len(sweep.cells)} cells x {len(sweep.methods)} methods x {len(sweep.seeds)} seeds "
          f"= {len(sweep.cells) * len(sweep.methods) * len(sweep.seeds)} tasks")
    out = Path(folder) / "out"
    summary = run_sweep(sweep, out, backend="serial", progress=False)  # returns sweep.json's content
    print("task files:", len(list((out / "tasks").rglob("seed-*.json"))))
    print((out / "sweep.md").read_text())
