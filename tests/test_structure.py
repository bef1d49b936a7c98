"""The code's shape: every package in the wheel, no import cycle, no over-long function or line."""
import ast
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


def _imported(module: str, path: Path) -> set[str]:
    """The moca3d_cli modules `module` imports anywhere in its text (function-level imports included)."""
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
    return {m for m in found if m in known and m != module}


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


# The calls that decode a network's outputs (letterbox-frame corners and virtual depths) into original pixels,
# metres, camera points and cuboids. They live in geometry/, and model/postprocess.py is the one place that
# applies them to network outputs; every other caller is named here with what it applies them to, which is not
# a network's outputs. Matched by the name called: the same arithmetic written out inline is not caught.
DECODE_PRIMITIVES = {"virtual_to_depth", "from_letterbox_px", "from_letterbox_rows", "from_norm", "unproject",
                     "unproject_letterboxed", "infer_vertex_order", "kabsch_cuboid", "rectify_cuboid", "cuboid_pose",
                     "to_image_frame"}
DECODERS = ("moca3d_cli/geometry/", "moca3d_cli/model/postprocess.py")
DECODE_ELSEWHERE = {
    # the metrics' own definitions, for any source's predictions and the ground truth alike: NHD's unprojected
    # points, IoU3D's rectified cuboid
    "moca3d_cli/metrics.py": {"unproject", "unproject_letterboxed", "rectify_cuboid"},
    # the same metric steps timed on an eval run's stored predictions
    "benchmarks/eval.py": {"unproject_letterboxed", "rectify_cuboid"},
    # predict's written lines (a file) rebuilt into boxes with the prepared artifact's K
    "moca3d_cli/stages/eval/from_predict.py": {"unproject", "rectify_cuboid"},
    # the Omni3D export: the scored corners of whichever source back to the pixels the evaluator's file holds
    "moca3d_cli/stages/eval/evaluate.py": {"from_letterbox_rows"},
    # the prepared annotations (ground truth) drawn
    "moca3d_cli/stages/viz.py": {"from_norm"},
    # MoCA3D-Cube's own input inside the network (torch, differentiable), not a decoding of what it reports
    "moca3d_cli/model/cube.py": {"to_image_frame"},
}


def test_network_outputs_are_decoded_only_by_the_postprocessor():
    found: dict[str, set[str]] = {}
    for path in sorted([*PACKAGE.rglob("*.py"), *(ROOT / "benchmarks").glob("*.py")]):
        rel = str(path.relative_to(ROOT))
        if rel.startswith(DECODERS):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                func = node.func
                name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
                if name in DECODE_PRIMITIVES:
                    found.setdefault(rel, set()).add(name)
    stray = {rel: sorted(names - DECODE_ELSEWHERE.get(rel, set())) for rel, names in found.items()}
    assert {rel: names for rel, names in stray.items() if names} == {}, "decode through model/postprocess.py"
    assert found == DECODE_ELSEWHERE, "DECODE_ELSEWHERE names a call that is gone: drop it"
