"""Imports follow the data flow (docs/architecture.md): a package imports only the packages
upstream of it and the leaves; a stage's command module may also import the stages it drives;
the study may import every stage; nothing but ``cli.py`` builds the command tree, so the top
layers call functions, never the command line; and no module imports itself back through others."""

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
DRIVES = {"closedloop": {"train"}, "tokens": {"examples"}}
"""Stages a command module drives beyond its package's upstream: ``sim`` loads a trained run
(``train.checkpoint``) and hands the closed loop its model; ``tokens check`` takes the future
length from an example preset."""
TOP = {"study", "demo"}
"""The top layers: they call every stage's functions."""
ROOT = Path(motionscale.__file__).parent


def imports(path: Path, *, names: bool = True) -> set[str]:
    """The motionscale modules a file imports, at any depth in it (function-level imports too);
    with ``names``, also each ``from M import X`` as ``M.X`` (X may be a module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names_ = [node.module] + ([f"{node.module}.{a.name}" for a in node.names] if names else [])
        elif isinstance(node, ast.Import):
            names_ = [a.name for a in node.names]
        else:
            continue
        found.update(name for name in names_ if name.split(".")[0] == "motionscale")
    return found


def imported_packages(path: Path) -> set[str]:
    """The motionscale packages (or leaf modules) a file imports."""
    return {name.split(".")[1] if "." in name else "(root)" for name in imports(path, names=False)}


def test_packages_import_only_upstream():
    wrong = []
    for package, allowed in UPSTREAM.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            extra = imported_packages(path) - allowed - LEAVES - {package}
            if path.name == "commands.py":
                extra -= DRIVES.get(package, set())
            if extra:
                wrong.append(f"{path.relative_to(ROOT)} imports {sorted(extra)}")
    assert not wrong, "\n".join(wrong)


def test_every_package_is_placed():
    packages = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    modules = {p.stem for p in ROOT.glob("*.py")} - {"__init__", "cli"}
    assert packages - set(UPSTREAM) - LEAVES <= TOP
    assert modules - LEAVES <= TOP


def test_only_cli_builds_the_command_tree():
    """The study, the demo and every stage call library functions: no module but ``cli.py``
    itself imports ``motionscale.cli`` (argv lists handed to ``cli.main`` were the top layers'
    way down before the stage functions existed)."""
    wrong = [str(path.relative_to(ROOT)) for path in sorted(ROOT.rglob("*.py"))
             if path.name != "cli.py" and any(name == "motionscale.cli" or name.startswith("motionscale.cli.")
                                               for name in imports(path))]
    assert not wrong, wrong


def test_command_modules_register_only_their_own_commands():
    """``cli.py`` assembles the command tree; a stage's commands never import another stage's
    commands."""
    wrong = []
    for path in sorted(ROOT.rglob("commands.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.endswith(".commands") \
                    and node.module != f"motionscale.{path.parent.name}.commands":
                wrong.append(f"{path.relative_to(ROOT)} imports {node.module}")
    assert not wrong, "\n".join(wrong)


def _module_of(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_no_import_circle():
    """No module reaches itself through the modules it imports (function-level and
    type-checking imports count: a circle hidden inside a function is still a circle)."""
    modules = {_module_of(path): path for path in ROOT.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        targets = set()
        for imported in imports(path):
            # "from motionscale.x import y" names module x.y when y is a module, else module x.
            while imported and imported not in modules:
                imported = imported.rpartition(".")[0]
            # A package's __init__ re-exporting its modules is not a way back from them.
            if imported and imported != name and not name.startswith(imported + "."):
                targets.add(imported)
        graph[name] = targets
    state: dict[str, int] = {}
    circles = []

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                circles.append(trail[trail.index(target):] + [node, target] if target in trail else [node, target])
            elif target not in state:
                visit(target, trail + [node])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [])
    assert not circles, "\n".join(" -> ".join(c) for c in circles)
