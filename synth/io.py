"""Atomic writers for the rendered sequence format (WoodScape schema).

Every writer encodes the whole file in memory, writes it to a temporary file
in the destination folder and renames it over the target with ``os.replace``
(atomic on POSIX within one file system), so a reader or a resumed render
never sees a half-written file. The generic writers live in :mod:`fdn.atomic`
and are re-exported here under their synth names; only the PLY mesh writer is
synth's own. The readers live in :mod:`fdn.sources.woodscape` (fdn must never
import synth).
"""

from __future__ import annotations

import os

import numpy as np

from fdn.atomic import atomic_write_bytes, atomic_write_text, encode_png, write_json, write_npy, write_png

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "write_json",
    "write_png",
    "write_npy",
    "write_ply",
    "encode_png",
]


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
