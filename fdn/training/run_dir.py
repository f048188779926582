"""The output folder of a training run: what may be trained into it, and who trains into it now.

``fdn train --out DIR`` starts a new run only in an empty (or new) folder; a folder
holding a run (any of :data:`RUN_ENTRIES`, what :class:`fdn.training.train.Trainer`
writes) needs ``--resume`` to continue it or ``--overwrite`` to replace it
(:func:`check_run_dir`, :func:`clear_run`); a non-empty folder that holds no run is
refused, so that a typo in ``--out`` never writes checkpoints among someone's files.

:class:`RunLock` is an exclusive ``fcntl.flock`` on ``DIR/.fdn-train.lock`` for the
run's lifetime, the holder's pid written in the file: a second trainer on the same
folder stops with one line naming that pid instead of two processes overwriting each
other's checkpoints. The kernel drops the lock when the holder dies (even by SIGKILL),
so a stale lock file never blocks a later run; the file is never deleted, because
unlinking a lock file lets two processes lock two different inodes. Under torchrun
only rank 0 takes it (the ranks of one run share the folder). The lock is re-entrant
within a process (``fdn train`` takes it before checking the folder, the Trainer again
for the loop), counted per folder.
"""

from __future__ import annotations

import fcntl
import os
import shutil
from pathlib import Path
from types import TracebackType

from fdn.errors import UserError

__all__ = ["LOCK_NAME", "RUN_ENTRIES", "RunLock", "RunLockedError", "check_run_dir", "clear_run"]

LOCK_NAME = ".fdn-train.lock"
#: What a training run writes into its folder (fdn.training.train.Trainer): the marks of a run.
RUN_ENTRIES: tuple[str, ...] = ("checkpoints", "config.toml", "curve.json", "tensorboard")

# realpath of a locked folder -> [lock file descriptor, how many holders in this process]
_HELD: dict[str, list[int]] = {}


class RunLockedError(UserError):
    """Another process holds the folder's training lock; the message names its pid."""


class RunLock:
    """``with RunLock(folder):`` the exclusive training lock on ``folder`` (which must exist)."""

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder)
        self._key: str | None = None

    def __enter__(self) -> RunLock:
        key = os.path.realpath(self.folder)
        if key in _HELD:
            _HELD[key][1] += 1
            self._key = key
            return self
        path = self.folder / LOCK_NAME
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise UserError(f"{path}: cannot create the training lock file ({exc.strerror or exc})") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise RunLockedError(f"{self.folder}: another training run is writing to this folder "
                                 f"(pid {holder}, lock {path}); wait for it or choose another --out") from None
        except OSError:
            pass  # a file system without flock (some network mounts): train unlocked, as synth renders
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        _HELD[key] = [fd, 1]
        self._key = key
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:  # fmt: skip
        if self._key is None:
            return
        held = _HELD[self._key]
        held[1] -= 1
        if held[1] == 0:
            del _HELD[self._key]
            os.close(held[0])  # closing the last descriptor releases the flock
        self._key = None


def _run_marks(folder: Path) -> list[str]:
    return [name for name in RUN_ENTRIES if (folder / name).exists()]


def check_run_dir(folder: str | os.PathLike[str], resume: bool = False, overwrite: bool = False) -> None:
    """Refuse, in one line naming the folder, what a new run or ``--resume`` must not train into.

    New run (neither flag): the folder must be empty (the lock file aside). ``overwrite``:
    the folder must hold a run or nothing (its run is replaced by :func:`clear_run`).
    ``resume``: the folder must hold a run's checkpoint (checkpoints/last.pt).
    """
    folder = Path(folder)
    if resume and overwrite:
        raise UserError("--resume and --overwrite exclude each other: continue the run or replace it")
    if resume:
        if not (folder / "checkpoints" / "last.pt").is_file():
            raise UserError(f"--resume --out {folder}: no checkpoints/last.pt to continue from")
        return
    others = sorted(p.name for p in folder.iterdir() if p.name != LOCK_NAME)
    if not others:
        return
    marks = _run_marks(folder)
    if not marks:
        shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        raise UserError(f"--out {folder}: not empty and holds no training run ({shown}); "
                        "choose an empty or a new folder")  # fmt: skip
    if not overwrite:
        raise UserError(f"--out {folder}: holds a training run ({', '.join(marks)}); "
                        "continue it with --resume or replace it with --overwrite")  # fmt: skip


def clear_run(folder: str | os.PathLike[str]) -> list[str]:
    """Delete the run's own entries (:data:`RUN_ENTRIES`) from ``folder``; returns their names.

    Anything else in the folder (an evaluation the user wrote there) is kept. Call it
    holding the folder's :class:`RunLock`.
    """
    folder = Path(folder)
    removed = _run_marks(folder)
    for name in removed:
        path = folder / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    return removed
