"""The scene description contract between the scene builder and the renderer.

Everything the renderer needs to know about a synthetic world is in a
:class:`World`; nothing else is shared.  Frames follow docs/CONVENTIONS.md:
world z up (metres), vehicle ISO 8855 (x forward, y left, z up, origin on the
ground under the middle of the rear axle), poses ``T_a_b`` map frame b into a.

Contract (stable; the renderer reads this file)
------------------------------------------------
``Surface``
    One triangle mesh with one albedo texture.  ``vertices [V,3] float64``
    metres, in the world frame for static surfaces and in the object frame for
    the surfaces of a moving object; ``faces [F,3] int64`` (counter-clockwise
    seen from outside, i.e. right-handed normals point outwards; the renderer
    should still shade two-sided); ``uv [V,2] float64`` texture coordinates
    with *repeat* wrap, 1 unit = one tile of the texture (``uv`` may exceed
    [0,1]; u runs along the columns, v along the rows, uv = (0, 0) is the corner
    of texel row 0 / column 0: on walls, windows and doors v grows upwards, so
    row 0 of those textures is their bottom); ``texture`` is a key of
    ``World.textures``; ``category`` is a
    coarse semantic class (one of :data:`CATEGORIES`) for analysis only.
    Arrays are read-only.  Names are unique within a world.

``MovingObject``
    ``object_id >= 1`` (unique; static geometry is id 0), ``surfaces`` in the
    object frame (x forward, y left, z up, origin on the ground at the centre of
    its footprint), ``path`` with ``path.T_world_object(time_s) -> [4,4]``
    (time_s a float; an array of N times gives [N,4,4]).

``World``
    ``static``: list of world-frame surfaces (merged per category+texture, so
    there are few of them).  ``moving``: the traffic.  ``textures``: key ->
    ``[H,W,3] float32`` albedo in [0,1], sRGB-encoded reflectance (the renderer
    linearises), tileable in both directions, band-limited (see
    synth/textures.py).  ``texture_tile_metres``: key -> physical size of one
    tile in metres (documentation / checks; UVs already include it).
    ``ego``: :class:`synth.trajectory.EgoTrajectory` (or ``PosesEgo`` in analytic
    worlds) with ``T_world_vehicle(t) [4,4]``, ``speed_mps(t)`` (m/s, forward
    speed of the vehicle origin), ``yaw_rate_dps(t)`` (deg/s, positive = left),
    ``T_world_camera(t, T_vehicle_camera)``; the scenery covers t in
    [0, max(``duration_s``, ``stats['ego_events']['cover_s']``)]; beyond that the
    ego extrapolates along a straight line.
    ``sun_direction``: unit vector towards the sun, world frame.  The sky is the
    renderer's (no geometry; ground-truth distance 0 there).
    ``preset``, ``seed``, ``duration_s``; ``stats``: numbers describing the
    layout (building heights, street width, counts...) for reports and tests.

``World.surfaces_at(t)`` lists every surface with its world pose at time t as
``(surface, T_world_object [4,4], object_id)`` (identity and 0 for static ones).
``World.static_mesh()`` merges the static geometry into one trimesh (scene.ply).

Details the builders guarantee (synth.scene with synth.streets, synth.analytic)
------------------------------------------------------------------------------
* Static surfaces are merged per (category, texture) and named ``static/<category>/<texture>``
  (about 30 per world); a moving car has ~4 surfaces named ``carNN_<role>/vehicle/<texture>``
  (role: lead, beside, oncoming, ahead, waiting, north).
* Geometry is closed where it can be seen from outside; the bottoms of buildings and boxes on the
  ground are omitted.  Winding is outward where it matters, but render two-sided.
* Lane markings are separate quads 3 mm above the asphalt; window and door quads are 3 cm proud
  of their walls.  The road is at z = 0, sidewalks and lots at the curb height (0.12-0.14 m).
* ``MovingObject.extent`` = (length, width, height) of its box, ``kind`` = "car" or "marker".
* ``World.stats`` is JSON-serialisable: street_width_m, cross_street_width_m, junction_xy,
  lanes_per_direction, sidewalk_m, setback_m, building_heights [m], building_footprints [m^2],
  trees, hedges, parked_cars, lights, signs, static_triangles, moving_cars and ``ego_events``
  (brake_start_s, stop_start_s, stop_end_s, turn_start_s, turn_end_s, turn_radius_m,
  plan_end_s, cover_s = the time up to which the scenery is guaranteed).

Trajectory classes (synth.trajectory; all accept a float time or an array of N times)
------------------------------------------------------------------------------------
``Centreline(start_xy, start_heading, [(length, kappa_start, kappa_end), ...])`` planar curve,
``SpeedProfile(v0, [SpeedPhase(duration, v_target), ...])``, ``PathFollower(centreline, profile,
s0)`` (a Path), ``EgoTrajectory(centreline, profile, s0, events)`` (the ego), ``PosesEgo(times,
T_world_vehicle)`` (ego from given poses), ``StaticPath(T)`` and ``PosesPath(times, T)`` (Paths).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import trimesh

from synth.trajectory import EgoTrajectory

CATEGORIES = (
    "road",        # asphalt, lane markings
    "sidewalk",    # pavement slabs, curbs
    "terrain",     # grass, paving beyond the sidewalk
    "building",    # walls, roofs, windows, doors
    "vegetation",  # tree trunks and crowns, hedges
    "pole",        # street lights, sign posts, traffic lights and their signs
    "vehicle",     # parked and moving cars
    "marker",      # analytic validation objects
)


def jsonable(value: Any) -> Any:
    """Plain Python (JSON-serialisable) copy of nested stats (numpy scalars / arrays -> float / list)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


class Path(Protocol):
    """Anything with a world pose over time (a moving object's trajectory)."""

    def T_world_object(self, time_s: float | np.ndarray) -> np.ndarray:  # [4,4] or [N,4,4]
        ...


def _readonly(array: np.ndarray, dtype: Any) -> np.ndarray:
    out = np.array(array, dtype=dtype, copy=True, order="C")
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Surface:
    """A textured triangle mesh (see the module docstring for the contract).

    vertices [V,3] float64 metres; faces [F,3] int64; uv [V,2] float64 (repeat
    wrap, 1 unit = one tile); texture: key into World.textures; category: one of
    CATEGORIES.  Validated and made read-only on construction.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: str
    category: str = "building"

    def __post_init__(self) -> None:
        vertices = _readonly(self.vertices, np.float64)
        faces = _readonly(self.faces, np.int64)
        uv = _readonly(self.uv, np.float64)
        where = f"Surface {self.name!r}"
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"{where}: vertices must be [V,3], got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"{where}: faces must be [F,3] with F >= 1, got {faces.shape}")
        if uv.shape != (len(vertices), 2):
            raise ValueError(f"{where}: uv must be [V,2] = [{len(vertices)},2], got {uv.shape}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"{where}: faces index outside [0, {len(vertices)})")
        if not (np.isfinite(vertices).all() and np.isfinite(uv).all()):
            raise ValueError(f"{where}: vertices and uv must be finite")
        if self.category not in CATEGORIES:
            raise ValueError(f"{where}: category {self.category!r} not in {CATEGORIES}")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "uv", uv)

    @property
    def triangle_count(self) -> int:
        return int(len(self.faces))

    def transformed(self, T: np.ndarray, name: str | None = None) -> "Surface":
        """The same surface with vertices mapped by the 4x4 transform T."""
        v = self.vertices @ T[:3, :3].T + T[:3, 3]
        return Surface(name or self.name, v, self.faces, self.uv, self.texture, self.category)


@dataclass(frozen=True, eq=False)
class MovingObject:
    """A rigid moving object: surfaces in its own frame and a world path.

    object frame: x forward, y left, z up, origin on the ground at the centre of
    the footprint.  object_id >= 1 is what the renderer writes into its instance
    / dynamic masks.  ``extent`` = (length, width, height) of the bounding box.
    """

    object_id: int
    surfaces: tuple[Surface, ...]
    path: Path
    extent: tuple[float, float, float] = (4.5, 1.8, 1.5)
    kind: str = "car"

    def __post_init__(self) -> None:
        if int(self.object_id) < 1:
            raise ValueError(f"MovingObject: object_id must be >= 1, got {self.object_id}")
        if not self.surfaces:
            raise ValueError(f"MovingObject {self.object_id}: no surfaces")
        object.__setattr__(self, "surfaces", tuple(self.surfaces))

    def T_world_object(self, time_s: float | np.ndarray) -> np.ndarray:
        return self.path.T_world_object(time_s)


@dataclass(eq=False)
class World:
    """A complete synthetic world (see the module docstring for the contract)."""

    static: list[Surface]
    moving: list[MovingObject]
    textures: dict[str, np.ndarray]
    texture_tile_metres: dict[str, float]
    ego: EgoTrajectory  # or a PosesEgo (analytic worlds): the same interface
    sun_direction: np.ndarray
    preset: str
    seed: int
    duration_s: float = 10.0
    stats: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        sun = np.asarray(self.sun_direction, dtype=np.float64)
        norm = float(np.linalg.norm(sun))
        if sun.shape != (3,) or not np.isfinite(norm) or norm == 0.0:
            raise ValueError(f"World: sun_direction must be a non-zero 3-vector, got {sun}")
        self.sun_direction = sun / norm
        names: set[str] = set()
        for surface in self.all_surfaces():
            if surface.name in names:
                raise ValueError(f"World: duplicate surface name {surface.name!r}")
            names.add(surface.name)
            if surface.texture not in self.textures:
                raise ValueError(f"World: surface {surface.name!r} uses unknown texture {surface.texture!r}")
        ids = [m.object_id for m in self.moving]
        if len(set(ids)) != len(ids):
            raise ValueError(f"World: duplicate moving object ids {ids}")
        for key, tex in self.textures.items():
            if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.float32:
                raise ValueError(f"World: texture {key!r} must be [H,W,3] float32, got {tex.shape} {tex.dtype}")

    def all_surfaces(self) -> list[Surface]:
        return list(self.static) + [s for m in self.moving for s in m.surfaces]

    def surfaces_at(self, time_s: float) -> list[tuple[Surface, np.ndarray, int]]:
        """[(surface, T_world_object [4,4], object_id)] at time_s; static: identity, 0."""
        eye = np.eye(4)
        out: list[tuple[Surface, np.ndarray, int]] = [(s, eye.copy(), 0) for s in self.static]
        for obj in self.moving:
            T = np.asarray(obj.T_world_object(float(time_s)), dtype=np.float64)
            out.extend((s, T, obj.object_id) for s in obj.surfaces)
        return out

    def static_mesh(self) -> trimesh.Trimesh:
        """All static geometry merged into one mesh, world frame, metres (for scene.ply)."""
        vertices, faces, offset = [], [], 0
        for s in self.static:
            vertices.append(s.vertices)
            faces.append(s.faces + offset)
            offset += len(s.vertices)
        if not vertices:
            return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), np.int64), process=False)
        return trimesh.Trimesh(vertices=np.concatenate(vertices), faces=np.concatenate(faces), process=False)

    @property
    def triangle_count(self) -> int:
        return sum(s.triangle_count for s in self.all_surfaces())
