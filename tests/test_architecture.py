"""The import rule of docs/architecture.md: each stage imports only itself and the stages before it."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchclf"

STAGES = [
    ("utilities", {"_ops", "_validate"}),
    ("models", {"models"}),
    ("beliefs", {"beliefs"}),
    ("filters", {"filters"}),
    ("tree", {"tree"}),
    ("optimizers", {"optimizers"}),
    ("planners", {"planners"}),
    ("simulation", {"sim"}),
    ("reports", {"report"}),
    ("runs", {"runs"}),
    ("benchmarks", {"bench"}),
]
"""The stages in the order of the data flow; a module's stage is that of its first name under torchclf/."""


def stage_of(name: str) -> int:
    return next(index for index, (_, names) in enumerate(STAGES) if name in names)


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, first name under torchclf/) of every import of a torchclf module in the file, lazy ones included;
    "torchclf" for the public API itself (``import torchclf``, ``from torchclf import X``), which gathers every
    stage."""
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    package = parts[:-1]  # the package a module (or an __init__.py) is in, and relative imports start from
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = list(package[:len(package) - (node.level - 1)])
            target = base + (node.module.split(".") if node.module else [])
            names = [target[0]] if target else [alias.name for alias in node.names]
            found += [(node.lineno, name) for name in names]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "torchclf":
            found.append((node.lineno, (node.module.split(".") + ["torchclf"])[1] if "." in node.module else "torchclf"))
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name.split(".")[1] if "." in a.name else "torchclf") for a in node.names
                      if a.name.split(".")[0] == "torchclf"]
    return found


def test_every_module_belongs_to_a_stage():
    top = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir()
           if (p.suffix == ".py" and p.stem != "__init__") or (p.is_dir() and (p / "__init__.py").exists())}
    staged = set().union(*(names for _, names in STAGES))
    assert top == staged, f"not in a stage: {sorted(top - staged)}; gone: {sorted(staged - top)}"


def test_no_stage_imports_a_later_one():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path == PACKAGE / "__init__.py":
            continue  # the public API gathers every stage
        own = stage_of(path.relative_to(PACKAGE).parts[0].removesuffix(".py"))
        for line, name in imports(path):
            if name == "__version__":
                continue
            stage = len(STAGES) - 1 if name == "torchclf" else stage_of(name)  # the API: the last stage's
            if stage > own:
                upward.append(f"{path.relative_to(PACKAGE)}:{line} ({STAGES[own][0]}) imports {name} "
                              f"({STAGES[stage][0]})")
    assert not upward, "upward imports:\n" + "\n".join(upward)
