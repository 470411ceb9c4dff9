"""The README and the guide: their Python examples run as written (in order, sharing one namespace), and every
relative link in README.md and docs/ (every page below it) resolves."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
GUIDE = ROOT / "docs" / "guide.md"
DOCS = [README, *sorted((ROOT / "docs").rglob("*.md"))]  # the pages, docs/results/ and the API reference


@pytest.mark.slow
def test_readme_and_guide_examples_run():
    namespace: dict = {}
    for path, least in ((README, 1), (GUIDE, 4)):
        blocks = re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)
        assert len(blocks) >= least, path
        for block in blocks:
            exec(compile(block, str(path), "exec"), namespace)  # noqa: S102
    assert namespace["tree"].expected_cost.shape == (50,)
    assert namespace["clf"].runs == 10


def test_every_relative_link_resolves_and_nothing_points_outside_the_project():
    broken = []
    for path in DOCS:
        text = path.read_text()
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            resolved = (path.parent / target).resolve()
            if not resolved.exists() or ROOT not in resolved.parents:
                broken.append(f"{path.relative_to(ROOT)}: {target}")
        if re.search(r"\.\./shared|DESIGN\.md", text):
            broken.append(f"{path.relative_to(ROOT)}: points outside the project")
    assert not broken, broken


def test_the_readme_is_a_front_door():
    assert len(README.read_text().splitlines()) <= 200
