"""Atomic file writers: a reader, or a resumed run, never sees a half-written file.

Every writer writes to a temporary file in the destination folder (created if
missing), flushes and fsyncs it, then renames it over the target with
``os.replace`` (atomic on POSIX within one file system). On any failure the
temporary file is removed and the target is left as it was. A process killed
outright (SIGKILL, power loss) can leave its ``.<name>.<random>.tmp`` behind:
:func:`remove_stale_temps` removes them when the job resumes.

Files get the mode a plain ``open()`` would give them (0666 minus the umask),
not mkstemp's private 0600: outputs on a shared machine stay readable when the
umask says so. JSON is strict (no NaN / Infinity, which standard parsers reject):
a non-finite number raises :class:`NonFiniteJSONError` naming the file and field.

Used by fdn (configs, calibrations, checkpoints, metrics, pictures, predictions),
by synth.io (the rendered sequence format) and by the benchmarks. Heavy
dependencies (OpenCV, torch) are imported only by the writers that need them.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np

from fdn.errors import UserError

__all__ = [
    "NonFiniteJSONError",
    "TEMP_SUFFIX",
    "atomic_open",
    "current_umask",
    "remove_stale_temps",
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


class NonFiniteJSONError(UserError, ValueError):
    """A NaN or an infinity was about to be written into a JSON file (message names file and field)."""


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
def atomic_open(path: str | os.PathLike) -> Iterator[IO[bytes]]:
    """A binary file handle whose content replaces ``path`` atomically when the block ends.

    The handle writes to ``.<name>.<random>.tmp`` next to ``path``; on a normal exit it
    is flushed, fsynced and renamed over ``path``; on an exception it is deleted. The
    file gets mode 0666 & ~umask, as ``open()`` would create it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())  # mkstemp creates 0600 whatever the umask
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Delete the temp files :func:`atomic_open` left in ``folder`` (not recursive); returns them.

    Only names of the form ``.<name>.<random>.tmp`` are touched. Call it only when no
    other process writes into ``folder`` (a resumed job that holds the folder).
    """
    folder = Path(folder)
    removed = []
    try:
        entries = list(folder.iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return removed
    for p in entries:
        name = p.name
        if name.startswith(".") and name.endswith(TEMP_SUFFIX) and name.count(".") >= 3 and p.is_file():
            try:
                p.unlink()
                removed.append(p)
            except FileNotFoundError:
                pass
    return removed


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + os.replace)."""
    with atomic_open(path) as f:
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
