"""Atomic writers for the rendered sequence format (WoodScape schema).

Every writer encodes the whole file in memory, writes it to a temporary file
in the destination folder and renames it over the target with ``os.replace``
(atomic on POSIX within one file system), so a reader or a resumed render
never sees a half-written file. The readers live in :mod:`fdn.io_woodscape`
(fdn must never import synth).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "write_json",
    "write_png",
    "write_npy",
    "write_ply",
    "encode_png",
]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON atomically (numpy arrays/scalars converted to lists/numbers)."""
    atomic_write_text(path, json.dumps(obj, indent=indent, default=_jsonable) + "\n")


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
    """Write a uint8 [H, W] or [H, W, 3] (RGB) image as PNG atomically."""
    atomic_write_bytes(path, encode_png(image))


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a numpy array as .npy atomically (no pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def write_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray | None = None,
) -> None:
    """Write a triangle mesh as binary little-endian PLY atomically.

    vertices: [N, 3] float64 (stored as double: world coordinates in metres keep
    their precision); faces: [M, 3] int (stored as uint32 indices); uv: optional
    [N, 2] (stored as float ``u``, ``v``).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be [N, 3], got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be [M, 3], got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError("face index out of range")
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment fdn synth static scene, world frame, metres",
        f"element vertex {len(vertices)}",
        "property double x",
        "property double y",
        "property double z",
    ]
    vfields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float32)
        if uv.shape != (len(vertices), 2):
            raise ValueError(f"uv must be [N, 2], got {uv.shape}")
        header += ["property float u", "property float v"]
        vfields += [("u", "<f4"), ("v", "<f4")]
    header += [f"element face {len(faces)}", "property list uchar uint vertex_indices", "end_header"]
    vrec = np.empty(len(vertices), dtype=vfields)
    vrec["x"], vrec["y"], vrec["z"] = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    if uv is not None:
        vrec["u"], vrec["v"] = uv[:, 0], uv[:, 1]
    frec = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<u4", (3,))])
    frec["n"] = 3
    frec["i"] = faces.astype(np.uint32)
    data = ("\n".join(header) + "\n").encode("ascii") + vrec.tobytes() + frec.tobytes()
    atomic_write_bytes(path, data)
