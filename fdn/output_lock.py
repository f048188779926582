"""Owned outputs: one process at a time writes an output, and never into someone else's files.

:class:`OutputLock` is an exclusive ``fcntl.flock`` on a lock file (``DIR/.fdn-<command>.lock``,
or ``.<name>.fdn-<command>.lock`` beside an output file) for a command's lifetime, the
holder's pid written in it: a second process stops with one line naming that pid
(:class:`OutputLockedError`) instead of two processes overwriting each other. The kernel
drops the lock when the holder dies (even by SIGKILL), so a stale lock file never blocks a
later run; the file is never deleted, because unlinking a lock file lets two processes
lock two different inodes. The lock is re-entrant within a process (counted per lock
file), so a command line and the library call under it can both hold it.

The lock file also marks the folder as the command's own output: :func:`check_owned_folder`
accepts an empty folder, a folder holding the command's lock file or one of its own
outputs, and refuses any other non-empty folder in one line unless ``--overwrite`` is given
(check before taking the lock, so that a refused folder is left without a lock file).

Used by ``fdn train`` (fdn.training.run_dir.RunLock), ``fdn eval``, ``fdn predict`` and
``fdn export``. ``fdn synth render`` locks its folder by a flock on the directory itself
(synth.sequence), which needs no lock file among the rendered files.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from types import TracebackType
from typing import Iterable

from fdn.errors import UserError

__all__ = ["OutputLock", "OutputLockedError", "check_owned_folder", "lock_name"]

# realpath of a lock file -> [lock file descriptor, how many holders in this process]
_HELD: dict[str, list[int]] = {}


class OutputLockedError(UserError):
    """Another process holds the output's lock; the message names its pid."""


def lock_name(command: str) -> str:
    """The lock file of ``fdn COMMAND`` inside its output folder: ``.fdn-COMMAND.lock``."""
    return f".fdn-{command}.lock"


class OutputLock:
    """``with OutputLock(folder, name, what):`` the exclusive lock ``folder/name`` (``folder`` must exist).

    ``what`` completes "another ... is writing to this folder" in the refusal (e.g. "fdn eval");
    ``target`` is the output named in it (default: the folder); ``error`` the class raised.
    """

    def __init__(self, folder: str | os.PathLike[str], name: str, what: str,
                 target: str | os.PathLike[str] | None = None, hint: str = "wait for it or choose another --out",
                 error: type[OutputLockedError] = OutputLockedError) -> None:  # fmt: skip
        self.folder = Path(folder)
        self.path = self.folder / name
        self.what = what
        self.target = Path(target) if target is not None else self.folder
        self.hint = hint
        self.error = error
        self._key: str | None = None

    def __enter__(self) -> OutputLock:
        key = os.path.realpath(self.path)
        if key in _HELD:
            _HELD[key][1] += 1
            self._key = key
            return self
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise UserError(f"{self.path}: cannot create the lock file ({exc.strerror or exc})") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            where = "folder" if self.target == self.folder else "file"
            raise self.error(f"{self.target}: another {self.what} is writing to this {where} "
                             f"(pid {holder}, lock {self.path}); {self.hint}") from None  # fmt: skip
        except OSError:
            pass  # a file system without flock (some network mounts): write unlocked, as synth renders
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


def check_owned_folder(folder: str | os.PathLike[str], command: str, own: Iterable[str] = (),
                       overwrite: bool = False, option: str = "--out") -> None:  # fmt: skip
    """Refuse, in one line naming the folder, a non-empty ``folder`` that ``fdn COMMAND`` did not write.

    Accepted: a missing or empty folder; one holding ``.fdn-COMMAND.lock`` (written by an
    earlier run of the command) or any entry named in ``own`` (its outputs, from before
    the lock file existed); any folder when ``overwrite`` (files of the same names are
    replaced, others kept). Call it before taking the :class:`OutputLock`.
    """
    folder = Path(folder)
    if overwrite or not folder.is_dir():
        return
    entries = sorted(p.name for p in folder.iterdir())
    if not entries or lock_name(command) in entries or any(name in entries for name in own):
        return
    shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
    raise UserError(f"{option} {folder}: not empty and not written by fdn {command} ({shown}); "
                    "choose an empty or a new folder, or give --overwrite to write into it")  # fmt: skip
