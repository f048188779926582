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
for the loop), counted per folder. The lock itself is fdn.output_lock.OutputLock.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from fdn.atomic import stale_temps
from fdn.errors import UserError
from fdn.output_lock import OutputLock, OutputLockedError, lock_name

__all__ = ["LOCK_NAME", "RUN_ENTRIES", "RunLock", "RunLockedError", "check_run_dir", "clear_run", "remove_stale_saves"]

LOCK_NAME = lock_name("train")  # .fdn-train.lock
#: What a training run writes into its folder (fdn.training.train.Trainer): the marks of a run.
RUN_ENTRIES: tuple[str, ...] = ("checkpoints", "config.toml", "curve.json", "tensorboard")


class RunLockedError(OutputLockedError):
    """Another process holds the folder's training lock; the message names its pid."""


class RunLock(OutputLock):
    """``with RunLock(folder):`` the exclusive training lock on ``folder`` (which must exist).

    The lock of fdn.output_lock (shared with eval, predict and export) on :data:`LOCK_NAME`.
    """

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        super().__init__(folder, LOCK_NAME, "training run", error=RunLockedError)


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


def remove_stale_saves(folder: str | os.PathLike[str]) -> list[tuple[Path, int]]:
    """Delete the temp files a killed save of this run left (SIGKILL mid-write); returns (path, bytes).

    Every fdn.atomic temp file in ``checkpoints/`` (only the trainer writes there), and in
    the folder itself only those of the run's own files (config.toml, curve.json): an
    evaluation written into the run folder may be writing its own temp file right now.
    Call it holding the folder's :class:`RunLock`.
    """
    folder = Path(folder)
    removed = []
    for where, names in ((folder / "checkpoints", None), (folder, ("config.toml", "curve.json"))):
        for path in stale_temps(where, names):
            try:
                size = path.stat().st_size
                path.unlink()
            except FileNotFoundError:
                continue
            removed.append((path, size))
    return removed
