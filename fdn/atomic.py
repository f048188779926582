"""Atomic file writers: a reader, or a resumed run, never sees a half-written file.

Every writer writes to a temporary file in the destination folder (created if
missing), flushes and fsyncs it, then renames it over the target with
``os.replace`` (atomic on POSIX within one file system). On any failure the
temporary file is removed and the target is left as it was.

Used by fdn (configs, calibrations, checkpoints, metrics, pictures, predictions),
by synth.io (the rendered sequence format) and by the benchmarks. Heavy
dependencies (OpenCV, torch) are imported only by the writers that need them.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np

__all__ = [
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_text",
    "jsonable",
    "write_json",
    "encode_png",
    "write_png",
    "write_npy",
    "torch_save",
]


@contextmanager
def atomic_open(path: str | os.PathLike) -> Iterator[IO[bytes]]:
    """A binary file handle whose content replaces ``path`` atomically when the block ends.

    The handle writes to ``.<name>.<random>.tmp`` next to ``path``; on a normal exit it
    is flushed, fsynced and renamed over ``path``; on an exception it is deleted.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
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


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON (plus a final newline) atomically; numpy values converted by :func:`jsonable`."""
    atomic_write_text(path, json.dumps(obj, indent=indent, default=jsonable) + "\n")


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
