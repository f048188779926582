"""Triangle-soup primitives for the procedural worlds (numpy; trimesh only for unit shapes).

:class:`Parts` collects triangles per (category, texture) and merges them into few
:class:`synth.world.Surface` s; the helpers build boxes, cylinders, quads and hexahedra in a
local frame ``T`` (4x4, local -> world) with UVs in metres (divided by the texture's tile
size in :meth:`Parts.add`). Used by synth.props, synth.streets and synth.analytic.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Sequence

import numpy as np
import trimesh

from synth.trajectory import pose_matrices
from synth.world import Surface

__all__ = [
    "Parts", "transform", "pose", "box_uv", "quad", "box_tris", "add_box", "add_cylinder", "hexahedron_tris",
    "UNIT_BOX_TRIS", "UNIT_BOX_NORMALS", "ICOSPHERE",
]


class Parts:
    """Accumulates triangle soups per (category, texture); merged into few Surfaces at the end."""

    def __init__(self, tiles: dict[str, float]) -> None:
        self.tiles = tiles
        self.parts: dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = defaultdict(list)

    def add(self, category: str, texture: str, vertices: np.ndarray, faces: np.ndarray, uv_m: np.ndarray,
            uv_is_tiles: bool = False) -> None:
        """uv_m in metres (divided by the texture's tile size here) unless uv_is_tiles."""
        uv = uv_m if uv_is_tiles else uv_m / self.tiles[texture]
        self.parts[(category, texture)].append((vertices, faces, uv))

    def add_soup(self, category: str, texture: str, tris: np.ndarray, uv_m: np.ndarray,
                 uv_is_tiles: bool = False) -> None:
        """tris [F,3,3] world vertices, uv_m [F,3,2]."""
        f = len(tris)
        self.add(category, texture, tris.reshape(-1, 3), np.arange(3 * f).reshape(f, 3),
                 uv_m.reshape(-1, 2), uv_is_tiles)

    def surfaces(self, prefix: str = "") -> list[Surface]:
        out = []
        for (category, texture), items in sorted(self.parts.items()):
            vertices, faces, uvs, offset = [], [], [], 0
            for v, f, uv in items:
                vertices.append(v)
                faces.append(f + offset)
                uvs.append(uv)
                offset += len(v)
            out.append(Surface(f"{prefix}{category}/{texture}", np.concatenate(vertices),
                               np.concatenate(faces), np.concatenate(uvs), texture, category))
        return out

    @property
    def triangle_count(self) -> int:
        return sum(len(f) for items in self.parts.values() for _, f, _ in items)


def transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Points [..., 3] mapped by the 4x4 transform T (local -> world)."""
    return points @ T[:3, :3].T + T[:3, 3]


def pose(x: float, y: float, z: float = 0.0, heading: float = 0.0) -> np.ndarray:
    """4x4 frame at (x, y, z) rotated by `heading` (rad) about z (synth.trajectory.pose_matrices)."""
    return pose_matrices(np.array([x]), np.array([y]), np.array([heading]), z)[0]


def box_uv(tris: np.ndarray) -> np.ndarray:
    """Box projection [F,3,3] -> [F,3,2] metres: project each face on the plane of its dominant
    normal axis (exact for axis-aligned boxes, seams elsewhere are geometry-consistent)."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    axis = np.argmax(np.abs(n), axis=1)
    uv = np.empty(tris.shape[:2] + (2,))
    for a, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):
        sel = axis == a
        uv[sel, :, 0] = tris[sel][:, :, i]
        uv[sel, :, 1] = tris[sel][:, :, j]
    return uv


def quad(p0, p1, p2, p3) -> np.ndarray:
    """Two triangles [2,3,3] of the quad p0 p1 p2 p3 (counter-clockwise seen from the front)."""
    p = np.array([p0, p1, p2, p3], dtype=np.float64)
    return np.stack([p[[0, 1, 2]], p[[0, 2, 3]]])


# unit primitives, triangle soups (computed once)
_UNIT_BOX = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
UNIT_BOX_TRIS = _UNIT_BOX.vertices[_UNIT_BOX.faces] + 0.5            # [12,3,3] in [0,1]^3
UNIT_BOX_NORMALS = _UNIT_BOX.face_normals.copy()
_CYL = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=12)
_CYL_TRIS = _CYL.vertices[_CYL.faces] + np.array([0.0, 0.0, 0.5])      # z in [0,1]
ICOSPHERE = trimesh.creation.icosphere(subdivisions=2)


def box_tris(size: Sequence[float], drop_bottom: bool = False) -> np.ndarray:
    """Axis-aligned box [0,sx]x[0,sy]x[0,sz] as triangles [F,3,3] (outward winding)."""
    tris = UNIT_BOX_TRIS * np.asarray(size, dtype=np.float64)
    if drop_bottom:
        tris = tris[UNIT_BOX_NORMALS[:, 2] > -0.5]
    return tris


def add_box(parts: Parts, category: str, texture: str, T: np.ndarray, size, offset=(0, 0, 0),
             drop_bottom: bool = True) -> None:
    """A box of `size` with its min corner at `offset` in the frame T (UVs in that frame)."""
    tris = box_tris(size, drop_bottom) + np.asarray(offset, dtype=np.float64)
    parts.add_soup(category, texture, transform(tris, T), box_uv(tris))


_CYL_BOTTOM = np.cross(_CYL_TRIS[:, 1] - _CYL_TRIS[:, 0], _CYL_TRIS[:, 2] - _CYL_TRIS[:, 0])[:, 2] < -1e-9


def add_cylinder(parts: Parts, category: str, texture: str, T: np.ndarray, radius: float, height: float,
                  base=(0.0, 0.0, 0.0), axis: str = "z") -> None:
    """12-sided cylinder of `radius` and `height` from `base` along z (a pole: the bottom cap, which
    would be coplanar with the ground, is dropped) or along y centred on `base` (a wheel, closed)."""
    tris = _CYL_TRIS * np.array([radius, radius, height])
    if axis == "z":
        tris = tris[~_CYL_BOTTOM]
    if axis == "y":  # rotate z -> y (wheel axles)
        tris = tris[..., [0, 2, 1]] * np.array([1.0, 1.0, 1.0])
        tris = tris - np.array([0.0, height / 2, 0.0])
        tris = tris[:, ::-1]  # swapping two axes mirrors: restore outward winding
    tris = tris + np.asarray(base, dtype=np.float64)
    parts.add_soup(category, texture, transform(tris, T), box_uv(tris))


def hexahedron_tris(c: np.ndarray) -> dict[str, np.ndarray]:
    """Faces of a hexahedron with corners c[8] = bottom (x-y-, x+y-, x+y+, x-y+) then top (same),
    as named quads (outward winding)."""
    q = {
        "bottom": (0, 3, 2, 1), "top": (4, 5, 6, 7),
        "front": (1, 2, 6, 5), "back": (3, 0, 4, 7),      # front = +x, back = -x
        "right": (0, 1, 5, 4), "left": (2, 3, 7, 6),      # right = -y, left = +y
    }
    return {k: quad(*c[list(v)]) for k, v in q.items()}

