"""The code's shape: every package in the wheel, no import cycle, no over-long function or line."""
import ast
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "moca3d_cli"


def _modules() -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def test_the_wheel_lists_every_package():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(setuptools["packages"])
    on_disk = {".".join(p.parent.relative_to(ROOT).parts) for p in PACKAGE.rglob("__init__.py")}
    assert on_disk - listed == set(), "pyproject.toml's packages must name every package (a wheel lacks the rest)"
    assert listed - on_disk == {"moca3d_cli.pipelines", "moca3d_cli.serve.static", "moca3d_cli.weights"}
    assert setuptools["package-dir"]["moca3d_cli.pipelines"] == "pipelines"


# "moca3d_cli.stages.serve:create_app" (uvicorn's, importlib's entry-point form): an import by its text
_MODULE_ATTR = re.compile(r"(moca3d_cli(?:\.\w+)*):\w+")


def _string_import(node: ast.Call, module: str) -> str | None:
    """The module a call `importlib.import_module("x")` or `__import__("x", ...)` with a literal name imports."""
    name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", None)
    if name not in ("import_module", "__import__") or not node.args or not isinstance(node.args[0], ast.Constant) \
            or not isinstance(node.args[0].value, str):
        return None
    target = node.args[0].value
    if name == "import_module" and target.startswith("."):
        # relative to the package argument: `__name__`, or a literal name
        anchor = node.args[1] if len(node.args) > 1 else None
        base = anchor.value if isinstance(anchor, ast.Constant) else module
        level = len(target) - len(target.lstrip("."))
        target = ".".join(base.split(".")[: len(base.split(".")) - level + 1] + [target.lstrip(".")])
    return target


def _imported(module: str, path: Path) -> set[str]:
    """The moca3d_cli modules `module` imports anywhere in its text (function-level imports included, and
    those by a literal name: `importlib.import_module("x")`, `__import__("x")`, a "module:attr" string)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    known = set(_modules())
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                target = f"{base}.{alias.name}"
                found.add(target if target in known else base)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.Call):
            found.add(_string_import(node, module))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            found.update(m[1] for m in _MODULE_ATTR.finditer(node.value))
    return {m for m in found if m in known and m != module}


def test_string_imports_count_as_edges(tmp_path):
    source = tmp_path / "probe.py"
    source.write_text("import importlib\n"
                      "importlib.import_module('moca3d_cli.commands')\n"
                      "__import__('moca3d_cli.errors', fromlist=['MocaError'])\n"
                      "importlib.import_module('.recipe', 'moca3d_cli.stages')\n"
                      "TABLE = {'prepare': 'moca3d_cli.stages.prepare:run_prepare'}\n")
    assert _imported("moca3d_cli.probe", source) == {"moca3d_cli.commands", "moca3d_cli.errors",
                                                     "moca3d_cli.stages.recipe", "moca3d_cli.stages.prepare"}


def test_no_import_cycle():
    paths = {m: ROOT / (m.replace(".", "/") + ("/__init__.py" if (ROOT / m.replace(".", "/")).is_dir() else ".py"))
             for m in _modules()}
    # A package's __init__ importing its own submodules is how a package re-exports: not a cycle.
    graph = {m: {t for t in _imported(m, p) if not (p.name == "__init__.py" and t.startswith(m + "."))}
             for m, p in paths.items()}
    cycles = []
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t, stack + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert cycles == [], "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_each_module_imports_alone():
    # One interpreter; before each module every moca3d_cli module is forgotten, so each is imported
    # alone (torch and the other libraries stay loaded, which keeps this at a few seconds).
    script = ("import importlib, sys\n"
              f"for name in {_modules()!r}:\n"
              "    for m in [m for m in sys.modules if m == 'moca3d_cli' or m.startswith('moca3d_cli.')]:\n"
              "        del sys.modules[m]\n"
              "    importlib.import_module(name)\n")
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]


def test_no_function_is_over_60_lines():
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = str(path.relative_to(ROOT))
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > 60:
                    long.append(f"{rel}:{node.lineno} {node.name} ({lines} lines)")
    assert long == []


def test_cli_is_thin():
    assert len((PACKAGE / "cli.py").read_text().splitlines()) < 300


def test_no_line_is_over_120_characters():
    # ruff holds Python to 120 (E501); the other text the repository runs or reads (recipes, scripts,
    # pyproject) keeps the same limit.
    listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    long = []
    for name in listed:
        path = ROOT / name
        if name.startswith("tests/fixtures/") or not path.is_file():
            continue
        if path.suffix in {".py", ".yaml", ".yml", ".toml", ".sh", ".cfg"} or path.name == "Makefile":
            long += [f"{name}:{i}" for i, line in enumerate(path.read_text().splitlines(), 1) if len(line) > 120]
    assert long == []
