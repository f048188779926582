"""Atomic file writers: a reader, or a resumed run, never sees a half-written file.

Every writer writes to a temporary file in the destination folder (created if
missing), flushes and fsyncs it, then renames it over the target with
``os.replace`` (atomic on POSIX within one file system). On any failure the
temporary file is removed and the target is left as it was. A process killed
outright (SIGKILL, power loss) can leave its ``.<name>.<random>.tmp`` behind:
:func:`remove_stale_temps` removes them when the job resumes.

Files get the mode a plain ``open()`` would give them (0666 minus the umask),
not mkstemp's private 0600: outputs on a shared machine stay readable when the
umask says so. A full disk (ENOSPC) or quota (EDQUOT) while writing, flushing,
fsyncing or renaming is :class:`DiskFullError`: one line naming the file and the
bytes it needed, the temp file removed and the old file intact. JSON is strict (no NaN / Infinity, which standard parsers reject):
a non-finite number raises :class:`NonFiniteJSONError` naming the file and field.

Used by fdn (configs, calibrations, checkpoints, metrics, pictures, predictions),
by synth.io (the rendered sequence format) and by the benchmarks. Heavy
dependencies (OpenCV, torch) are imported only by the writers that need them.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

import numpy as np

from fdn.errors import UserError

__all__ = [
    "DiskFullError",
    "NonFiniteJSONError",
    "TEMP_SUFFIX",
    "atomic_open",
    "current_umask",
    "remove_stale_temps",
    "stale_temps",
    "atomic_write_bytes",
    "atomic_write_text",
    "jsonable",
    "write_json",
    "encode_png",
    "write_png",
    "write_npy",
    "torch_save",
]


TEMP_SUFFIX = ".tmp"
# what tempfile.mkstemp(prefix=".<name>.", suffix=".tmp") names a temp file: 8 characters of
# tempfile's alphabet between them; remove_stale_temps touches nothing else
_TEMP_NAME = re.compile(r"^\.(.+)\.[a-z0-9_]{8}" + re.escape(TEMP_SUFFIX) + "$")
#: errno values that mean "no room": a full file system, an exhausted quota
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


class NonFiniteJSONError(UserError, ValueError):
    """A NaN or an infinity was about to be written into a JSON file (message names file and field)."""


class DiskFullError(UserError):
    """No space left (ENOSPC / EDQUOT) writing a file: the message names it and the bytes it needed."""


class _CountingFile:
    """The temp file's handle, counting the bytes handed to it and keeping the write error it saw.

    torch.save reports a failed write as "RuntimeError: unexpected pos"; the OSError kept
    here says it was a full disk and how far the write got.
    """

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.attempted = 0  # bytes passed to write(), the failing call included
        self.error: OSError | None = None

    def write(self, data: Any) -> int:
        self.attempted += memoryview(data).nbytes
        try:
            return self._f.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def __getattr__(self, name: str) -> Any:  # flush, fileno, tell, ... of the real file
        return getattr(self._f, name)


def _no_space(exc: BaseException | None) -> OSError | None:
    """The ENOSPC / EDQUOT OSError in ``exc``'s chain (cause or context), or None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in _NO_SPACE:
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def _disk_full(path: Path, err: OSError, need: str) -> DiskFullError:
    """The one-line error for no space writing ``path``; ``need`` says how many bytes it needed."""
    try:
        st = os.statvfs(path.parent)
        free = f", {st.f_bavail * st.f_frsize} bytes free there"
    except OSError:
        free = ""
    return DiskFullError(f"{path}: {err.strerror or os.strerror(err.errno)} (writing {need}{free}); "
                         f"nothing written, the previous {path.name} (if any) is unchanged")  # fmt: skip


def current_umask() -> int:
    """The process umask, read without changing it (Linux /proc), else by the set-and-restore idiom."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # briefly changes the process umask: only where /proc has no Umask line
    os.umask(mask)
    return mask


@contextmanager
def atomic_open(path: str | os.PathLike, size: int | None = None) -> Iterator[IO[bytes]]:
    """A binary file handle whose content replaces ``path`` atomically when the block ends.

    The handle writes to ``.<name>.<random>.tmp`` next to ``path``; on a normal exit it
    is flushed, fsynced and renamed over ``path``; on an exception it is deleted. The
    file gets mode 0666 & ~umask, as ``open()`` would create it. No space left at any
    step raises :class:`DiskFullError` (``size``, when known, is the size it names).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    except OSError as exc:  # no inode or directory block left for the temp file
        if exc.errno in _NO_SPACE:
            raise _disk_full(path, exc, f"{size} bytes" if size is not None else "a new file") from exc
        raise
    sink: _CountingFile | None = None
    try:
        os.fchmod(fd, 0o666 & ~current_umask())  # mkstemp creates 0600 whatever the umask
        with os.fdopen(fd, "wb") as f:
            sink = _CountingFile(f)
            yield sink  # type: ignore[misc]  # a file handle in all but name
            f.flush()
            os.fsync(f.fileno())  # delayed allocation (NFS, ext4) can first report ENOSPC here
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if sink is not None and sink.error is not None and sink.error.errno in _NO_SPACE:
            # a write failed part-way: unless the caller said, the total is unknown (torch.save streams)
            need = f"{size} bytes" if size is not None else f"at least {sink.attempted} bytes"
            raise _disk_full(path, sink.error, need) from exc
        full = _no_space(exc)  # flush, fsync or rename: every byte was handed over
        if full is not None:
            written = size if size is not None else sink.attempted if sink is not None else 0
            raise _disk_full(path, full, f"{written} bytes") from exc
        raise


def stale_temps(folder: str | os.PathLike, names: Iterable[str] | None = None) -> list[Path]:
    """The temp files :func:`atomic_open` left in ``folder`` (not recursive), sorted.

    Only regular files named ``.<name>.<random>.tmp`` count (``<random>``: the 8
    characters of tempfile's alphabet that mkstemp puts there); with ``names``, only
    the temp files of those targets (``names=["last.pt"]``: ``.last.pt.<random>.tmp``).
    """
    folder = Path(folder)
    try:
        entries = sorted(folder.iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return []
    targets = None if names is None else set(names)
    found = []
    for p in entries:
        m = _TEMP_NAME.match(p.name)
        if m and (targets is None or m.group(1) in targets) and p.is_file() and not p.is_symlink():
            found.append(p)
    return found


def remove_stale_temps(folder: str | os.PathLike, names: Iterable[str] | None = None) -> list[Path]:
    """Delete :func:`stale_temps` ``(folder, names)``; returns the paths deleted.

    Call it only when no other process writes into ``folder`` (a resumed job that holds
    the folder), or name the targets only this job writes.
    """
    removed = []
    for p in stale_temps(folder, names):
        try:
            p.unlink()
            removed.append(p)
        except FileNotFoundError:
            pass
    return removed


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + os.replace)."""
    with atomic_open(path, size=len(data)) as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` as UTF-8 atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def jsonable(obj: Any) -> Any:
    """``json.dumps`` default: numpy arrays -> lists, numpy scalars -> numbers, paths -> strings."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _first_non_finite(obj: Any, where: str = "") -> str | None:
    """Path ('a.b[2]') of the first NaN / infinity inside ``obj``, or None."""
    if isinstance(obj, (float, np.floating)):
        return None if np.isfinite(obj) else where or "<top level>"
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind != "f" or np.isfinite(obj).all():
            return None
        index = np.argwhere(~np.isfinite(obj))[0] if obj.ndim else []
        return (where or "<top level>") + "".join(f"[{i}]" for i in index)
    if isinstance(obj, dict):
        for k, v in obj.items():
            found = _first_non_finite(v, f"{where}.{k}" if where else str(k))
            if found:
                return found
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            found = _first_non_finite(v, f"{where}[{i}]")
            if found:
                return found
    return None


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as strict JSON (plus a final newline) atomically; numpy values converted by :func:`jsonable`.

    A NaN or infinity anywhere raises :class:`NonFiniteJSONError` naming the file and
    the field (write ``None`` for "no value"); nothing is written then.
    """
    try:
        text = json.dumps(obj, indent=indent, default=jsonable, allow_nan=False)
    except ValueError as e:
        if "JSON compliant" not in str(e):  # circular reference and the like: not ours to rephrase
            raise
        field = _first_non_finite(obj) or "?"
        raise NonFiniteJSONError(
            f"{path}: field '{field}' is not a finite number; JSON has no NaN or Infinity (nothing written)"
        ) from None
    atomic_write_text(path, text + "\n")


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 image: [H, W] grey or [H, W, 3] RGB (stored as RGB, not BGR)."""
    import cv2

    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise TypeError(f"encode_png expects uint8, got {image.dtype}")
    if image.ndim == 3:
        if image.shape[2] != 3:
            raise ValueError(f"encode_png expects [H, W, 3], got {image.shape}")
        image = image[:, :, ::-1]  # OpenCV writes BGR
    elif image.ndim != 2:
        raise ValueError(f"encode_png expects [H, W] or [H, W, 3], got {image.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a uint8 [H, W] grey or [H, W, 3] RGB image as PNG atomically."""
    atomic_write_bytes(path, encode_png(image))


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a numpy array as .npy atomically (C order, no pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save(obj)`` to ``path`` atomically (streamed into the temp file, not held in memory)."""
    import torch

    with atomic_open(path) as f:
        torch.save(obj, f)


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 hex digest of a file, read in 1 MiB blocks (completion markers, checkpoint identity)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
