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
