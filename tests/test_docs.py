"""The documentation: every script of docs/examples/ runs as a user would run it and prints what it promises, and
the site (docs/mkdocs.yml: the pages and the API reference from the docstrings) builds with --strict."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "examples"

EXPECTED = {
    "system_in_20_lines.py": ["cart-and-beacon: n = 2, m = 1, p = 1", "UKF: variance of the position",
                              "ApproxCLF plan at k = 1: input"],
    "scenario_file.py": ["tunnel_quick.toml: 4 runs x 10 steps", "written: methods/ApproxCLF/seed-0.json",
                         "# Table I", "| ApproxCLF |", "Paired differences"],
    "urdf_robot.py": ["tunnel-urdf: URDF measurement - closed form", "footprint safe (straight, turned) = [True, False]",
                      "LQG on the URDF walker", "sensor 2 cm forward", "ApproxCLF on the URDF model"],
    "mixture_belief.py": ["after one update: 5 components", "P(x > 0) =", "over      the whole mixture",
                          "over its heaviest component", "ApproxCLF-GM on the tunnel"],
    "online_loop.py": ["step  1: u =", "step 10: u =", " ms ", "skipped measurements: 2"],
    "sweep.py": ["2 cells x 2 methods x 2 seeds = 8 tasks", "task files: 8", "8 done, 0 failed",
                 "| 4 | ApproxCLF |"],
}
"""Each example and lines of what it must print."""

TIMEOUT_S = 180
"""Each example runs in a few seconds alone on one thread (3-7 s on the 2-core machine); this allows for a busy one."""


def run_python(*args: str, timeout: float = TIMEOUT_S, tmp: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NO_MKDOCS_2_WARNING": "1"}
    if tmp is not None:
        env["TMPDIR"] = str(tmp)  # the examples' temporary folders go under pytest's
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def top_level() -> list[str]:
    return sorted(p.name for p in ROOT.iterdir() if not p.name.startswith((".", "__")))


def test_every_example_is_tested_and_documented():
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert scripts == sorted(EXPECTED)
    page = (ROOT / "docs" / "examples.md").read_text()
    for name in scripts:
        text = (EXAMPLES / name).read_text()
        assert text.startswith('"""'), f"{name}: documented at the top"
        assert 20 <= len(text.splitlines()) <= 60, f"{name}: {len(text.splitlines())} lines"
        assert f"(examples/{name})" in page and f'--8<-- "examples/{name}"' in page, f"{name}: not on docs/examples.md"


@pytest.mark.slow  # together about 25 s on the 2-core machine
@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_example_runs_and_prints_what_it_promises(name, tmp_path):
    before = top_level()
    done = run_python(str(EXAMPLES / name), tmp=tmp_path)
    assert done.returncode == 0, f"{name} exited {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    for line in EXPECTED[name]:
        assert line in done.stdout, f"{name}: {line!r} not in its output:\n{done.stdout}"
    assert top_level() == before, f"{name} wrote into the repository"


def test_the_site_builds_strictly(tmp_path):
    pytest.importorskip("mkdocs", reason="the docs extra is not installed: pip install -e \".[docs]\"")
    site = tmp_path / "site"
    done = run_python("-m", "mkdocs", "build", "--strict", "-f", "docs/mkdocs.yml", "--site-dir", str(site),
                      timeout=300)
    assert done.returncode == 0, f"mkdocs build --strict failed:\n{done.stdout[-3000:]}\n{done.stderr[-5000:]}"
    for page in ["guide", "architecture", "reliability", "testing", "changelog", "examples", "results",
                 "results/table_i", "reference/models", "reference/planners", "reference/runs"]:
        assert (site / page / "index.html").is_file(), page
    filters = (site / "reference" / "filters" / "index.html").read_text()
    assert "Spread of the points around the mean." in filters  # a settings field's docstring, under the field
    assert (site / "examples" / "sweep.py").is_file()
