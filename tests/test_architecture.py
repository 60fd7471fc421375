"""Imports follow the data flow (docs/architecture.md): a package imports only the packages
upstream of it, the leaves, and — in its command-line module only — the stages it drives."""

import ast
from pathlib import Path

import motionscale

LEAVES = {"errors", "io", "metrics", "cliargs", "settings", "(root)"}
UPSTREAM = {
    "data": set(),
    "synth": {"data"},
    "viz": {"data"},
    "tokens": {"data"},
    "examples": {"data", "tokens"},
    "shards": {"data", "tokens", "examples"},
    "model": {"data", "examples"},
    "train": {"data", "examples", "shards", "model"},
    "predict": {"data", "tokens", "examples", "model"},
    "evaluate": {"data", "tokens", "examples", "shards", "model", "train", "predict", "viz"},
    "closedloop": {"data", "synth", "viz", "tokens", "examples", "model", "predict"},
    "scaling": {"viz"},
}
ROOT = Path(motionscale.__file__).parent


def imported_packages(path: Path) -> set[str]:
    """The motionscale packages a module imports (at any depth in the module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = [node.module] if isinstance(node, ast.ImportFrom) and node.module else \
            [a.name for a in node.names] if isinstance(node, ast.Import) else []
        for name in names:
            parts = name.split(".")
            if parts[0] == "motionscale":
                found.add(parts[1] if len(parts) > 1 else "(root)")
    return found


def test_packages_import_only_upstream():
    wrong = []
    for package, allowed in UPSTREAM.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.name == "commands.py":
                continue  # the CLI layer drives other stages on purpose
            extra = imported_packages(path) - allowed - LEAVES - {package}
            if extra:
                wrong.append(f"{path.relative_to(ROOT)} imports {sorted(extra)}")
    assert not wrong, "\n".join(wrong)


def test_every_package_is_placed():
    packages = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert packages - set(UPSTREAM) - LEAVES <= {"study"}  # the study may import everything above it


def test_command_modules_register_only_their_own_commands():
    """``cli.py`` assembles the command tree; a stage's commands never import another stage's
    commands (the data <-> synth/shards/viz registration cycle this replaced)."""
    wrong = []
    for path in sorted(ROOT.rglob("commands.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.endswith(".commands") \
                    and node.module != f"motionscale.{path.parent.name}.commands":
                wrong.append(f"{path.relative_to(ROOT)} imports {node.module}")
    assert not wrong, "\n".join(wrong)
