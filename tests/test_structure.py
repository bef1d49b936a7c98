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


MAX_FUNCTION_LINES = 50
MAX_FILE_LINES = 450


def test_no_function_is_over_the_limit():
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = str(path.relative_to(ROOT))
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{rel}:{node.lineno} {node.name} ({lines} lines)")
    assert long == []


def test_no_module_is_over_the_limit():
    long = [f"{p.relative_to(ROOT)} ({n} lines)" for p in sorted(PACKAGE.rglob("*.py"))
            if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES]
    assert long == [], "split by concern"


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


# Calls that write a file by themselves; outside moca3d_cli/artifacts/ every file goes through its writers
# (atomic: a failed run leaves no half file that reads as done). (module, call) -> why it may.
FILE_WRITE_EXCEPTIONS: dict[tuple[str, str], str] = {}
# Calls that make JSON text; the package's files get theirs from artifacts.writers.json_text. (module, call) -> why.
JSON_ENCODE_EXCEPTIONS = {
    ("moca3d_cli/serve/client.py", "json.dumps"): "the HTTP client's request bodies: client.py imports only the "
                                                  "standard library, so users can copy it beside their code",
    ("moca3d_cli/stages/serve.py", "json.dumps"): "serve's settings handed to its worker processes in an "
                                                  "environment variable",
    ("moca3d_cli/serve/app.py", "orjson.dumps"): "HTTP answers: orjson writes NaN as null, so an answer is "
                                                 "always strict JSON",
    ("moca3d_cli/data/omni3d.py", "orjson.dumps"): "prepare's annotation files, which can be gigabytes: orjson "
                                                   "with numpy arrays as they are",
}
_WRITE_MODE = set("wax+")
_OPENERS = ("open", "io.open", "os.fdopen")  # the mode second; any other `.open` takes it first


_MODULE_CALLS = {"write": ("json.dump", "csv.writer", "csv.DictWriter"), "json": ("json.dump", "json.dumps",
                                                                                 "orjson.dumps")}
_METHOD_CALLS = {"write": (".write_text", ".write_bytes"), "json": ()}


def _dotted(func: ast.expr) -> str:
    """`json.dump` for a module's function, `open` for a builtin, `x.write_text` for a method of any object."""
    if isinstance(func, ast.Name):
        return func.id
    if isinstance(func, ast.Attribute):
        return f"{func.value.id if isinstance(func.value, ast.Name) else ''}.{func.attr}"
    return ""


def _opens_for_writing(call: ast.Call, name: str) -> bool:
    """`open(p, "w")` or `path.open("a")`; a mode that is not a literal counts as writing (nobody can tell)."""
    if name not in _OPENERS and not name.endswith(".open"):
        return False
    mode = next((k.value for k in call.keywords if k.arg == "mode"), None)
    if mode is None and name in _OPENERS and len(call.args) > 1:
        mode = call.args[1]
    elif mode is None and name not in _OPENERS and call.args and isinstance(call.args[0], ast.Constant):
        mode = call.args[0]  # Path.open's mode; another object's `open(video)` (a video sink) is no file write
    return mode is not None and (not isinstance(mode, ast.Constant) or bool(_WRITE_MODE & set(str(mode.value))))


def _calls(source: str, kinds: str) -> list[tuple[int, str]]:
    """(line, call) of the file writes (`kinds="write"`) or JSON encodings (`"json"`) in `source`; a method
    is named by its attribute alone (`.write_text`)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func)
        method = "." + name.rpartition(".")[2]
        if name in _MODULE_CALLS[kinds]:
            found.append((node.lineno, name))
        elif method in _METHOD_CALLS[kinds] or (kinds == "write" and _opens_for_writing(node, name)):
            found.append((node.lineno, name if name in _OPENERS else method))
    return sorted(found)


def _outside_artifacts(kinds: str, allowed: dict) -> tuple[list[str], set]:
    found, used = [], set()
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("moca3d_cli/artifacts/"):
            continue
        for line, name in _calls(path.read_text(), kinds):
            if (rel, name) in allowed:
                used.add((rel, name))
            else:
                found.append(f"{rel}:{line} {name}")
    return found, set(allowed) - used


def test_the_write_finder_sees_every_form():
    source = ("import csv, json\nfrom pathlib import Path\n"
              "json.dump({}, f)\nPath('a').write_text('x')\np.write_bytes(b'')\ncsv.writer(f)\n"
              "open(p, 'w')\nopen(p, mode='ab')\nopen(p, 'r+b')\nopen(p, m)\np.open('a')\nos.fdopen(fd, 'wb')\n"
              "open(p)\nopen(p, 'rb')\nopen('/tmp/a')\np.open()\nsink.open(video)\njson.loads(s)\n")
    assert [line for line, _ in _calls(source, "write")] == [3, 4, 5, 6, 7, 8, 9, 10, 11, 12]
    assert _calls("import json, orjson\njson.dumps(1)\norjson.dumps(1)\njson.loads('1')\n", "json") == [
        (2, "json.dumps"), (3, "orjson.dumps")]


def test_files_are_written_by_the_artifacts_writers():
    found, stale = _outside_artifacts("write", FILE_WRITE_EXCEPTIONS)
    assert found == [], "write through moca3d_cli.artifacts.writers (write_atomic, write_json, write_csv, ...)"
    assert stale == set(), "allowed writes that no longer happen"


def test_json_is_encoded_by_the_artifacts_writers():
    found, stale = _outside_artifacts("json", JSON_ENCODE_EXCEPTIONS)
    assert found == [], "encode with moca3d_cli.artifacts.writers.json_text / json_line"
    assert stale == set(), "allowed encodings that no longer happen"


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
