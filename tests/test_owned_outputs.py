"""Owned outputs (issue 22, item 1): fdn eval --out, fdn predict --out and fdn export --out refuse
someone else's files without --overwrite, accept their own earlier output, and hold an exclusive
lock (fdn.output_lock, shared with fdn train) while they write: a second process gets one line
naming the holder's pid."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fdn.checkpoint import build_networks, save_model_checkpoint
from fdn.config import load_config
from fdn.errors import UserError
from fdn.geometry.camera import FisheyeCamera
from fdn.output_lock import OutputLock, check_owned_folder, lock_name
from fdn_cli import main as fdn
from test_data import write_sequence

W, H = 160, 120

# holds OutputLock(folder, name) until killed; prints "locked" once it holds it
_HOLD = """
import sys, time
from fdn.output_lock import OutputLock
with OutputLock(sys.argv[1], sys.argv[2], "holder"):
    print("locked", flush=True)
    time.sleep(120)
"""


@pytest.fixture(scope="module")
def work(tmp_path_factory, front_json_path):
    """A tiny checkpoint, a one-sequence data folder, a 320x242 image and its calibration."""
    root = tmp_path_factory.mktemp("owned")
    cfg = load_config("smoke", ["model.deformable=false"])
    torch.manual_seed(0)
    net, _ = build_networks(cfg)
    ckpt = root / "tiny.pt"
    save_model_checkpoint(ckpt, cfg, net)
    calib = FisheyeCamera.from_woodscape(front_json_path).resized(W, H).to_woodscape()
    seq = write_sequence(root / "seq", calib, [20.0, 0.0, 20.0], seed=3)
    rng = np.random.default_rng(0)
    for f in range(3):
        np.save(seq / "distance" / f"{f:06d}.npy", rng.uniform(1.0, 50.0, (H, W)).astype(np.float32))
    cam = FisheyeCamera.from_woodscape(front_json_path).resized(320, 242)
    (root / "calib.json").write_text(json.dumps(cam.to_woodscape()))
    cv2.imwrite(str(root / "img.png"), rng.integers(0, 255, (242, 320, 3), dtype=np.uint8))
    return {"ckpt": ckpt, "seq": seq, "calib": root / "calib.json", "image": root / "img.png"}


def _one_line(code: int, capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def _foreign(tmp_path: Path) -> Path:
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "holiday.jpg").write_bytes(b"x")
    return folder


def _held(folder: Path, name: str) -> subprocess.Popen:
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(folder), name], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    return holder


def _argv(command: str, work: dict, out: Path) -> list[str]:
    if command == "eval":
        return ["eval", "--checkpoint", str(work["ckpt"]), "--data", str(work["seq"]), "--out", str(out),
                "--pictures", "0", "--device", "cpu"]  # fmt: skip
    return ["predict", "--checkpoint", str(work["ckpt"]), "--calib", str(work["calib"]), "--input",
            str(work["image"]), "--out", str(out), "--device", "cpu", "--no-png"]  # fmt: skip


@pytest.mark.parametrize("command", ["eval", "predict"])
def test_a_foreign_folder_is_refused_and_a_second_writer_is_named(command, work, tmp_path, capsys):
    written = "metrics.json" if command == "eval" else "img.npy"
    foreign = _foreign(tmp_path)
    err = _one_line(fdn(_argv(command, work, foreign)), capsys)
    assert f"not written by fdn {command} (holiday.jpg)" in err and "--overwrite" in err and str(foreign) in err, err
    assert sorted(p.name for p in foreign.iterdir()) == ["holiday.jpg"]  # refused before any file, lock included
    # --overwrite writes beside the user's file; the folder is the command's own from then on
    assert fdn([*_argv(command, work, foreign), "--overwrite"]) == 0
    assert (foreign / written).is_file() and (foreign / "holiday.jpg").read_bytes() == b"x"
    (foreign / written).unlink()
    assert fdn(_argv(command, work, foreign)) == 0 and (foreign / written).is_file()
    # a second process writing into the folder: one line naming its pid, nothing written meanwhile
    (foreign / written).unlink()
    holder = _held(foreign, lock_name(command))
    try:
        err = _one_line(fdn(_argv(command, work, foreign)), capsys)
        assert f"pid {holder.pid}" in err and f"another fdn {command} is writing" in err and str(foreign) in err, err
        assert not (foreign / written).exists()
    finally:
        holder.kill()
        holder.wait()
    assert fdn(_argv(command, work, foreign)) == 0  # the kernel released the killed holder's lock


def test_eval_accepts_its_old_outputs_and_a_training_run(tmp_path):
    """metrics.json (an evaluation from before the lock file) and a run's entries mark eval's folders."""
    from fdn_cli.eval import EVAL_OUTPUTS

    for name in ("metrics.json", "checkpoints"):
        folder = tmp_path / name.replace(".", "_")
        folder.mkdir()
        (folder / name).mkdir()
        check_owned_folder(folder, "eval", EVAL_OUTPUTS)
    with pytest.raises(UserError, match="not written by fdn eval"):
        check_owned_folder(_foreign(tmp_path), "eval", EVAL_OUTPUTS)
    check_owned_folder(tmp_path / "photos", "eval", EVAL_OUTPUTS, overwrite=True)
    check_owned_folder(tmp_path / "new", "eval", EVAL_OUTPUTS)  # a folder that does not exist yet


def test_export_refuses_a_foreign_file_and_locks_its_target(work, tmp_path, capsys):
    pytest.importorskip("onnx")
    out = tmp_path / "model.onnx"
    out.write_bytes(b"someone else's model")
    argv = ["export", "--checkpoint", str(work["ckpt"]), "--out", str(out), "--no-verify"]
    err = _one_line(fdn(argv), capsys)
    assert str(out) in err and "not written by fdn export" in err and "--overwrite" in err, err
    assert out.read_bytes() == b"someone else's model" and sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]
    assert fdn([*argv, "--overwrite"]) == 0
    sidecar = json.loads((tmp_path / "model.onnx.json").read_text())
    assert out.read_bytes() != b"someone else's model" and sidecar["model_file"] == "model.onnx"
    holder = _held(tmp_path, ".model.onnx.fdn-export.lock")
    try:
        err = _one_line(fdn(argv), capsys)
        assert f"pid {holder.pid}" in err and "another fdn export is writing to this file" in err, err
    finally:
        holder.kill()
        holder.wait()
    # its own earlier export (an fdn sidecar beside it) is replaced without --overwrite
    (tmp_path / f".{out.name}.fdn-export.lock").unlink()
    assert fdn(argv) == 0


def test_the_lock_is_shared_reentrant_and_released(tmp_path):
    """One mechanism for train, eval, predict and export: re-entrant within a process, released
    when the last holder leaves (another process can take it then)."""
    from fdn.training.run_dir import RunLock, RunLockedError

    with OutputLock(tmp_path, lock_name("eval"), "fdn eval"):
        with OutputLock(tmp_path, lock_name("eval"), "fdn eval"):
            pass
        probe = subprocess.run([sys.executable, "-c", _HOLD.replace("time.sleep(120)", "pass"), str(tmp_path),
                                lock_name("eval")], capture_output=True, text=True, timeout=60)  # fmt: skip
        assert probe.returncode != 0 and "OutputLockedError" in probe.stderr and str(tmp_path) in probe.stderr
        with RunLock(tmp_path):  # another command's lock on the same folder is another lock file
            pass
    probe = subprocess.run([sys.executable, "-c", _HOLD.replace("time.sleep(120)", "pass"), str(tmp_path),
                            lock_name("eval")], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert probe.returncode == 0 and probe.stdout.strip() == "locked", probe.stderr
    assert issubclass(RunLockedError, UserError)
