"""The project's layout contract: self-contained, and fdn below synth below fdn_cli.

These read the source tree as text/AST (an independent check of what the
README and docs/ARCHITECTURE.md promise), and run the ``fdn`` dispatcher.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from fdn.geometry.camera import FisheyeCamera
from fdn.paths import default_calibration, default_image

ROOT = Path(__file__).resolve().parents[1]


def _python_files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _imported_names(path: Path) -> set[str]:
    """Every module name a file imports: import statements and import_module("...") strings."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            fname = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if fname in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                names.add(node.args[0].value)
    return names


def test_fdn_imports_nothing_of_synth_or_the_cli():
    offenders = {
        str(path.relative_to(ROOT)): sorted(n for n in _imported_names(path) if n.split(".")[0] in ("synth", "fdn_cli"))
        for path in _python_files("fdn")
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_synth_does_not_import_the_cli():
    offenders = {str(p.relative_to(ROOT)): sorted(n for n in _imported_names(p) if n.split(".")[0] == "fdn_cli")
                 for p in _python_files("synth")}  # fmt: skip
    assert {k: v for k, v in offenders.items() if v} == {}


def test_no_code_reads_outside_the_repository():
    suffixes = {".py", ".toml", ".sh", ".cfg"}
    files = [p for p in ROOT.rglob("*") if p.is_file() and (p.suffix in suffixes or p.name in ("Makefile", "run"))]
    files = [p for p in files if not {".venv", ".git", "build", "node_modules"} & set(p.relative_to(ROOT).parts)]
    # The needles are built, not written out, so this file does not match itself.
    needles = ("/".join(("..", "shared")), "_".join(("FDN", "SHARED")))
    offenders = [str(p.relative_to(ROOT)) for p in files
                 if any(needle in p.read_text(errors="replace") for needle in needles)]
    assert offenders == []


def test_packaged_reference_data_is_the_real_front_camera():
    camera = FisheyeCamera.from_woodscape(default_calibration())
    with Image.open(default_image()) as im:
        assert im.size == (camera.width, camera.height) == (1280, 966)
    assert (default_calibration().parent / "README.md").read_text().count("CC BY-NC-SA 4.0") >= 1


def _fdn(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fdn_cli", *args], capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_dispatcher_lists_every_command():
    result = _fdn("--help")
    assert result.returncode == 0
    for command in ("demo", "camera", "synth", "train", "eval", "predict"):
        assert command in result.stdout


@pytest.mark.parametrize("args", [("nosuch",), ()])
def test_dispatcher_rejects_unknown_or_missing_command(args):
    result = _fdn(*args)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr


def test_camera_command_uses_the_packaged_calibration_and_image(tmp_path):
    out = tmp_path / "isolines.png"
    result = _fdn("camera", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "1280x966" in result.stdout
    with Image.open(out) as im:
        assert im.size == (1280, 966)


# Module paths from before the subpackages (issue 18) that users may have typed: one line naming
# the `fdn` command, never a traceback; imported, the error names the new home.
OLD_ENTRY_POINTS = {
    "fdn.train": ("fdn train", "fdn.training.train", "Trainer"),
    "fdn.evaluate": ("fdn eval", "fdn.evaluation.evaluate", "evaluate"),
    "fdn.predict": ("fdn predict", "fdn.inference", "Predictor"),
    "fdn.export": ("fdn export", "fdn.onnx_export", "export_checkpoint"),
    "fdn.kitti_eigen": ("fdn eval --kitti-split", "fdn.evaluation.kitti_eigen", "KittiEigenSplit"),
    "synth.cli": ("fdn synth", "fdn_cli.synth", "main"),
}


@pytest.mark.parametrize("old", sorted(OLD_ENTRY_POINTS))
def test_old_module_paths_point_to_the_command(old):
    command, new, name = OLD_ENTRY_POINTS[old]
    result = subprocess.run([sys.executable, "-m", old, "--help"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2
    assert result.stdout == "" and "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1 and f"`{command}" in result.stderr
    with pytest.raises(ImportError, match=rf"{new}\b.*{name}"):
        exec(f"from {old} import {name}", {})
    assert hasattr(importlib.import_module(new), name)  # the pointer names a real home


# ----------------------------------------------------------------------------- the import graph and the layers
# docs/ARCHITECTURE.md declares the layers once ("## Layers", a fenced block of `name: paths` lines,
# top layer first) and the module map ("## Module map"); these tests hold the tree to both.

ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"
PACKAGES = ("fdn", "synth", "fdn_cli")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    """Every module of fdn, synth and fdn_cli: dotted name -> file."""
    return {_module_name(p): p for package in PACKAGES for p in _python_files(package)}


def _import_graph() -> dict[str, set[str]]:
    """module -> the modules it imports, anywhere in the file (lazy imports too), relative ones resolved.

    ``from a.b import c`` is an arrow to the module a.b.c where that is one, else to a.b.
    """
    modules = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets.update(resolve(alias.name) for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(anchor + ([node.module] if node.module else []))
                targets.update(resolve(f"{base}.{alias.name}") for alias in node.names)
        for imported in _imported_names(path):  # import_module("...") strings
            targets.add(resolve(imported))
        graph[name] = {t for t in targets if t and t != name}
    return graph


def _fenced_block(heading: str) -> list[str]:
    """The lines of the first fenced block after ``heading`` in docs/ARCHITECTURE.md."""
    text = ARCHITECTURE.read_text(encoding="utf-8")
    assert heading in text, f"docs/ARCHITECTURE.md has no section {heading!r}"
    after = text.split(heading, 1)[1]
    return after.split("```", 2)[1].split("\n")[1:]


def _layers() -> list[tuple[str, list[str]]]:
    """[(layer, [path or folder/ ...])], bottom layer first, as docs/ARCHITECTURE.md declares them."""
    layers = []
    for line in _fenced_block("## Layers"):
        if line.strip():
            name, _, members = line.partition(":")
            layers.append((name.strip(), members.split()))
    return layers[::-1]


def _layer_of(path: Path, layers: list[tuple[str, list[str]]]) -> int:
    """Index of the layer whose member is ``path`` itself, or its nearest folder."""
    rel = path.relative_to(ROOT).as_posix()
    best, depth = -1, -1
    for index, (_, members) in enumerate(layers):
        for member in members:
            if rel == member or (member.endswith("/") and rel.startswith(member) and len(member) > depth):
                if rel == member:
                    return index
                best, depth = index, len(member)
    return best


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_import_graph_has_no_circles():
    assert _cycles(_import_graph()) == []


def test_every_module_has_a_layer():
    layers = _layers()
    assert len(layers) >= 3, "docs/ARCHITECTURE.md: no layers declared"
    modules = _modules()
    assert sorted(str(p.relative_to(ROOT)) for p in modules.values() if _layer_of(p, layers) < 0) == []


def test_imports_point_down_the_layers():
    layers, modules = _layers(), _modules()
    level = {name: _layer_of(path, layers) for name, path in modules.items()}
    upward = sorted(f"{name} ({layers[level[name]][0]}) imports {target} ({layers[level[target]][0]})"
                    for name, targets in _import_graph().items() for target in targets
                    if level[target] > level[name])  # fmt: skip
    assert upward == []


def test_the_checks_see_circles_and_upward_arrows():
    """The graph tools on a made-up graph: a circle through a lazy import is a circle."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
    graph = _import_graph()
    assert "fdn.geometry.camera" in graph["fdn.geometry.warp"]  # a top-level import
    assert "fdn.evaluation.baselines" in graph["fdn.evaluation.curve"]  # an import inside a function
    assert "fdn.nn.decoder" in graph["fdn.nn"]  # a relative import
    layers = _layers()
    assert _layer_of(ROOT / "fdn_cli" / "__init__.py", layers) == len(layers) - 1
    assert _layer_of(ROOT / "fdn" / "errors.py", layers) == 0


# ----------------------------------------------------------------------------- the module map

MAP_DESCRIPTION_COLUMN = 24  # a map line starting here or further right continues the description above


def _mapped_files() -> set[str]:
    """The files the "## Module map" of docs/ARCHITECTURE.md lists, as paths from the repository root.

    A line is ``<indent><entry>[, <entry>...]  <description>``; an entry is a file or a
    ``folder/``; a folder's entries are indented below it. A folder with files listed
    under it also lists its ``__init__.py`` (described on the folder's line).
    """
    listed: set[str] = set()
    stack: list[tuple[int, str]] = []  # (indent, folder path)
    for line in _fenced_block("## Module map"):
        indent = len(line) - len(line.lstrip(" "))
        if not line.strip() or indent >= MAP_DESCRIPTION_COLUMN:
            continue
        while stack and stack[-1][0] >= indent:
            stack.pop()
        folder = stack[-1][1] if stack else ""
        for entry in (e.strip() for e in line.strip().split("  ")[0].split(",")):
            if entry.endswith("/"):
                stack.append((indent, folder + entry))
            elif entry:
                listed.add(folder + entry)
    return listed


def _ancestor_packages(path: str) -> set[str]:
    parts = path.split("/")[:-1]
    return {"/".join(parts[:i]) + "/__init__.py" for i in range(1, len(parts) + 1)}


def test_the_module_map_lists_every_module_and_nothing_else():
    actual = {str(p.relative_to(ROOT)) for package in PACKAGES for p in _python_files(package)}
    listed = {p for p in _mapped_files() if p.split("/")[0] in PACKAGES}
    listed |= {init for p in listed for init in _ancestor_packages(p)} & actual  # packages holding listed files
    assert sorted(actual - listed) == [], "modules missing from docs/ARCHITECTURE.md's module map"
    assert sorted(listed - actual) == [], "listed in docs/ARCHITECTURE.md's module map but gone"


# ----------------------------------------------------------------------------- the commands at the top

BUILD_STEP = "fdn/nn/build.py"  # `python -m fdn.nn.build` compiles the C++ kernels (scripts/setup.sh): not an fdn command


def test_fdn_and_synth_keep_library_functions_only():
    """Every argparse command line lives in fdn_cli; fdn and synth have no `if __name__ == "__main__":` block."""
    offenders = []
    for path in _python_files("fdn") + _python_files("synth"):
        rel = str(path.relative_to(ROOT))
        tree = ast.parse(path.read_text(encoding="utf-8"))
        if "argparse" in _imported_names(path):
            offenders.append(f"{rel}: imports argparse")
        for node in tree.body:
            if (isinstance(node, ast.If) and isinstance(node.test, ast.Compare)
                    and isinstance(node.test.left, ast.Name) and node.test.left.id == "__name__"
                    and rel != BUILD_STEP):  # fmt: skip
                offenders.append(f"{rel}: has a __main__ block")
    assert offenders == []


def test_every_command_module_has_an_fdn_usage_line():
    import fdn_cli

    for command, (module, _) in fdn_cli.COMMANDS.items():
        assert module.startswith("fdn_cli."), command
        tree = ast.parse((ROOT / (module.replace(".", "/") + ".py")).read_text(encoding="utf-8"))
        main = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main")
        prog = main.args.defaults[-1]
        assert isinstance(prog, ast.Constant) and prog.value == f"fdn {command}", (module, ast.dump(prog))
