"""A full disk and a killed save (issue 22, items 8 and "smaller"): every write through fdn.atomic
(checkpoints included) that meets ENOSPC / EDQUOT is one line naming the file and the bytes, with
the temp file removed and the old file intact; `fdn train --resume` removes the temp files a
SIGKILLed save left, and nothing else.

The disk is "filled" by monkeypatching the temp file's write (or fsync, os.replace) to raise
OSError(ENOSPC), not by filling a real disk."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import Any

import pytest
import torch

import fdn.atomic
from fdn.atomic import DiskFullError, atomic_write_bytes, stale_temps, torch_save, write_json
from fdn.checkpoint import load_checkpoint, save_checkpoint
from fdn.errors import UserError
from fdn.training.run_dir import remove_stale_saves


class _FullDisk:
    """A real file that takes ``room`` bytes, then fails every write with ``err`` (as the kernel does)."""

    def __init__(self, f: Any, room: int, err: int) -> None:
        self._f, self.room, self.err = f, room, err

    def write(self, data: Any) -> int:
        n = memoryview(data).nbytes
        if n > self.room:
            raise OSError(self.err, os.strerror(self.err))
        self.room -= n
        return self._f.write(data)

    def __enter__(self) -> _FullDisk:
        return self

    def __exit__(self, *exc: Any) -> None:
        self._f.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)


def _fill_disk(monkeypatch, room: int, err: int = errno.ENOSPC) -> None:
    real = os.fdopen
    # unbuffered, so that a write that does not fit fails in write() as on a full disk
    monkeypatch.setattr(fdn.atomic.os, "fdopen", lambda fd, mode: _FullDisk(real(fd, mode, buffering=0), room, err))


def _no_temps(folder: Path) -> bool:
    return not [p for p in folder.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EDQUOT])
def test_a_full_disk_is_one_line_and_the_old_file_survives(err, tmp_path, monkeypatch):
    target = tmp_path / "metrics.json"
    target.write_text('{"old": 1}\n')
    _fill_disk(monkeypatch, room=4, err=err)
    with pytest.raises(DiskFullError) as caught:
        write_json(target, {"new": list(range(100))})
    message = str(caught.value)
    size = len((json.dumps({"new": list(range(100))}, indent=2) + "\n").encode())
    assert str(target) in message and f"writing {size} bytes" in message and "\n" not in message, message
    assert os.strerror(err) in message and "unchanged" in message and "bytes free there" in message, message
    assert isinstance(caught.value, UserError)
    assert target.read_text() == '{"old": 1}\n' and _no_temps(tmp_path)


def test_a_checkpoint_save_on_a_full_disk_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    """torch.save reports the failed write as "RuntimeError: unexpected pos": it is a DiskFullError here."""
    path = tmp_path / "checkpoints" / "last.pt"
    save_checkpoint({"config": {}, "distance_net": {"w": torch.ones(3)}, "step": 1}, path)
    _fill_disk(monkeypatch, room=2000)
    with pytest.raises(DiskFullError) as caught:
        save_checkpoint({"config": {}, "distance_net": {"w": torch.zeros(100_000)}, "step": 2}, path)
    message = str(caught.value)
    assert str(path) in message and "No space left on device" in message and "writing at least" in message, message
    assert int(message.split("writing at least ")[1].split()[0]) > 2000  # the bytes handed over, the failed one included
    monkeypatch.undo()
    old = load_checkpoint(path)
    assert old["step"] == 1 and torch.equal(old["distance_net"]["w"], torch.ones(3))
    assert _no_temps(path.parent)


@pytest.mark.parametrize("where", ["fsync", "replace"])
def test_no_space_at_fsync_or_rename_names_every_byte(where, tmp_path, monkeypatch):
    target = tmp_path / "model.onnx"
    target.write_bytes(b"old model")

    def full(*args: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(fdn.atomic.os, where, full)
    with pytest.raises(DiskFullError, match=rf"{target}: No space left on device \(writing 12345 bytes"):
        atomic_write_bytes(target, b"x" * 12345)
    with pytest.raises(DiskFullError, match=r"writing 5 bytes"):  # a streamed write: every byte was handed over
        with fdn.atomic.atomic_open(target) as f:
            f.write(b"12345")
    monkeypatch.undo()
    assert target.read_bytes() == b"old model" and _no_temps(tmp_path)


def test_other_write_errors_stay_what_they_are(tmp_path, monkeypatch):
    """Only ENOSPC / EDQUOT become DiskFullError: a permission or I/O error is not "disk full"."""
    _fill_disk(monkeypatch, room=0, err=errno.EIO)
    with pytest.raises(OSError) as caught:
        atomic_write_bytes(tmp_path / "a.bin", b"data")
    assert caught.value.errno == errno.EIO and not isinstance(caught.value, DiskFullError)
    assert _no_temps(tmp_path)


def test_the_cli_prints_one_line(tmp_path, monkeypatch, capsys):
    from fdn_cli import main as fdn

    out = tmp_path / "iso.png"
    _fill_disk(monkeypatch, room=100)
    assert fdn(["camera", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(out) in err and "No space left on device" in err, err
    assert not out.exists() and _no_temps(tmp_path)


def test_torch_save_through_the_counting_handle_is_unchanged(tmp_path):
    """The handle that counts the bytes is transparent: the file holds torch's own bytes for a buffer."""
    import io

    state = {"w": torch.arange(10.0), "n": 3}
    torch_save(state, tmp_path / "a.pt")
    buffer = io.BytesIO()
    torch.save(state, buffer)
    assert (tmp_path / "a.pt").read_bytes() == buffer.getvalue()


# ----------------------------------------------------------------------------- a killed save


def test_remove_stale_saves_takes_only_the_runs_own_temp_files(tmp_path):
    ckpts = tmp_path / "checkpoints"
    ckpts.mkdir()
    ours = [ckpts / ".last.pt.k2j4h1x8.tmp", tmp_path / ".config.toml.ab_cd123.tmp", tmp_path / ".curve.json.zzzzzzzz.tmp"]
    theirs = [ckpts / "notes.tmp", ckpts / ".last.pt.tmp", ckpts / ".last.pt.ABCDEFGH.tmp", tmp_path / "x.abcdefgh.tmp",
              tmp_path / ".metrics.json.abcdefgh.tmp"]  # the last: an evaluation writing into the run folder now
    for p in [*ours, *theirs]:
        p.write_bytes(b"x" * 1000)
    (ckpts / ".dir.abcdefgh.tmp").mkdir()  # not a regular file
    removed = remove_stale_saves(tmp_path)
    assert sorted(p for p, _ in removed) == sorted(ours) and all(size == 1000 for _, size in removed)
    assert not any(p.exists() for p in ours) and all(p.exists() for p in theirs)
    assert (ckpts / ".dir.abcdefgh.tmp").is_dir()
    assert stale_temps(tmp_path) == [tmp_path / ".metrics.json.abcdefgh.tmp"]


@pytest.mark.slow
def test_resume_removes_the_temp_file_of_a_killed_save(tmp_path, capsys):
    from synth.sequence import render_sequence

    from fdn_cli import main as fdn

    seq = tmp_path / "seq"
    render_sequence(seq, "city", seed=3, frames=5, size=(128, 96), shading="albedo", spp=1, progress=False)
    args = [f"data.sequences={json.dumps([str(seq)])}", "data.static_speed_kmh=0.5", "train.epochs=5",
            "train.progress=false", "model.deformable=false", "data.width=64", "data.height=32",
            "train.batch_size=1"]  # fmt: skip
    out = tmp_path / "run"
    assert fdn(["train", "--config", "smoke", *args, "train.max_steps=1", "--out", str(out)]) == 0
    killed = out / "checkpoints" / ".last.pt.q1w2e3r4.tmp"  # what SIGKILL during torch_save leaves
    killed.write_bytes(b"\0" * 2_500_000)
    mine = out / "checkpoints" / "keep.tmp"
    mine.write_text("not fdn's")
    capsys.readouterr()
    assert fdn(["train", "--resume", "--out", str(out), "train.max_steps=2"]) == 0
    err = capsys.readouterr().err
    notice = [line for line in err.splitlines() if "temp file" in line]
    assert notice == ["fdn train: resume: removed 1 temp file(s) of a killed save: "
                      "checkpoints/.last.pt.q1w2e3r4.tmp (2.5 MB)"], err  # fmt: skip
    assert not killed.exists() and mine.read_text() == "not fdn's"
    assert load_checkpoint(out / "checkpoints" / "last.pt")["step"] == 2
