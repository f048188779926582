"""Procedural driving worlds (trimesh primitives -> :class:`synth.world.World`).

Layout (world frame, metres, z up; right-hand traffic)
------------------------------------------------------
* Main street "A" along the world x axis, centred on y = 0; cross street "B" along y, centred on
  x = X_j; a four-way junction at (X_j, 0).  Cross-section of each half of a street, from the
  centre line outwards: driving lanes, an optional parking lane, a curb at |offset| = H (half width
  curb to curb), a sidewalk at curb height, then lots (plaza or grass) with buildings.
* Junction corners are curb arcs of radius ``corner_radius_m``.
* The ego starts at t = 0 at (0, y_ego, 0) in the rightmost driving lane of A heading +x, cruises,
  brakes to a stop at the stop line, waits, launches, turns right into B (heading -y) on a
  clothoid-arc-clothoid curve concentric with the corner curb, then accelerates.  The rear axle
  keeps ``parking + lane/2`` from the curb on both streets.
* Traffic: a lead car in the ego's lane at the ego's speed profile (fixed gap along the ego's
  path: static in the image, the case automasking is for), a car beside the ego at its cruise
  speed (main street, if it has 2+ lanes), oncoming cars, cars leaving on the cross street and
  cross traffic that stops at its stop lines.

Content (trimesh primitives and numpy prisms, UVs in metres / tile, merged per category+texture)
* road: asphalt at z = 0 (arms + corner fillets), markings 3 mm above it (centre lines, dashed
  lane dividers, parking edge lines, stop lines, zebra crossings on three arms);
* curbs (vertical concrete faces + 20 cm concrete top), slab sidewalks, lots (plaza or grass);
* buildings: walls with facade textures, flat roofs with parapets or pitched tiled roofs with
  gables, window quads on all four walls (with sills on the street side), doors, shopfronts (city);
* street lights, sign posts with plates, traffic lights at the corners, street trees (trunk +
  bumpy icosphere crown, clear height >= 2.5 m), yard trees, hedges, parked cars (body, tapered
  glass cabin, roof, four wheels) in parking lanes or front drives.

Presets (scenes/<name>.toml) set street, building, vegetation, furniture, traffic and ego
parameters; every field is required and checked (range/type), ``extends = "<preset>"`` inherits
from another preset.  Errors name the file and the field.  Randomness: one
``numpy.random.Generator`` seeded from (seed, crc32 of the resolved preset), nothing global.
"""

from __future__ import annotations

import json
import math
import tomllib
import zlib
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any, Sequence

import numpy as np
import trimesh

from synth.textures import CAR_PAINTS, CATALOGUE, make_textures
from synth.trajectory import (
    Centreline,
    EgoTrajectory,
    PathFollower,
    PosesEgo,
    SpeedPhase,
    SpeedProfile,
    StaticPath,
    pose_matrices,
)
from synth.world import MovingObject, Surface, World

SCENES_DIR = FsPath(__file__).resolve().parent.parent / "scenes"
PRESETS = ("city", "residential", "suburban")

# Ego car geometry in the vehicle frame (rear-axle origin), used for clearance.
EGO_FRONT_M = 3.9      # front bumper (the WoodScape front camera sits at x = 3.75 m)
EGO_REAR_M = 1.0       # rear overhang
EGO_HALF_WIDTH_M = 0.95
EGO_HEIGHT_M = 1.6
MARKING_LIFT_M = 0.003  # lane markings float 3 mm above the asphalt (no z-fighting)
STOP_LINE_SETBACK_M = 0.6  # stop line centre before the corner tangent point (0.4 m wide)


class PresetError(ValueError):
    """A bad preset: the message names the file and the field."""


# ----------------------------------------------------------------------------- preset schema

# field -> (kind, arg): "int"/"float" (lo, hi); "range" (lo, hi) = [a, b] with lo <= a <= b <= hi;
# "bool" None; "choice" options; "subset" options (non-empty list); "str" None.
SCHEMA: dict[str, dict[str, tuple[str, Any]]] = {
    "street": {
        "lanes_per_direction": ("int", (1, 3)),
        "side_lanes_per_direction": ("int", (1, 3)),
        "lane_width_m": ("float", (2.5, 4.5)),
        "parking_lane_m": ("float", (0.0, 3.0)),
        "sidewalk_m": ("float", (1.0, 8.0)),
        "curb_height_m": ("float", (0.05, 0.25)),
        "corner_radius_m": ("float", (2.0, 20.0)),
    },
    "buildings": {
        "setback_m": ("float", (0.0, 30.0)),
        "height_m": ("range", (2.5, 120.0)),
        "floor_height_m": ("float", (2.4, 5.0)),
        "frontage_m": ("range", (4.0, 80.0)),
        "depth_m": ("range", (4.0, 60.0)),
        "gap_m": ("range", (0.0, 40.0)),
        "roof": ("choice", ("flat", "pitched")),
        "facades": ("subset", ("brick_red", "brick_yellow", "plaster_white", "plaster_ochre",
                               "plaster_grey", "siding_blue", "siding_white")),
        "shopfronts": ("bool", None),
    },
    "vegetation": {
        "street_tree_spacing_m": ("float", (0.0, 200.0)),
        "tree_probability": ("float", (0.0, 1.0)),
        "yard_trees_per_100m": ("float", (0.0, 40.0)),
        "hedge_probability": ("float", (0.0, 1.0)),
        "ground": ("choice", ("plaza", "grass")),
    },
    "furniture": {
        "light_spacing_m": ("float", (0.0, 500.0)),
        "signs_per_100m": ("float", (0.0, 20.0)),
    },
    "traffic": {
        "parked_occupancy": ("float", (0.0, 1.0)),
        "driveway_parking": ("float", (0.0, 1.0)),
        "oncoming_cars": ("int", (0, 20)),
        "cross_cars": ("int", (0, 20)),
        "speed_kmh": ("range", (5.0, 80.0)),
    },
    "ego": {
        "cruise_speed_kmh": ("float", (5.0, 60.0)),
        "cruise_s": ("float", (0.0, 30.0)),
        "brake_s": ("float", (1.0, 10.0)),
        "stop_s": ("float", (0.3, 10.0)),
        "launch_s": ("float", (0.5, 10.0)),
        "turn_speed_kmh": ("float", (5.0, 25.0)),
        "exit_speed_kmh": ("float", (5.0, 60.0)),
        "exit_accel_s": ("float", (0.5, 10.0)),
        "lead_gap_m": ("float", (0.0, 60.0)),
    },
}
TOP_LEVEL = {"description": ("str", None), "extends": ("str", None)}


def _check_value(source: str, name: str, kind: str, arg: Any, value: Any) -> Any:
    def fail(expect: str) -> PresetError:
        return PresetError(f"{source}: field '{name}': expected {expect}, got {value!r}")

    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == "int":
        if not isinstance(value, int) or isinstance(value, bool) or not arg[0] <= value <= arg[1]:
            raise fail(f"an integer in [{arg[0]}, {arg[1]}]")
        return int(value)
    if kind == "float":
        if not is_number or not math.isfinite(value) or not arg[0] <= value <= arg[1]:
            raise fail(f"a number in [{arg[0]}, {arg[1]}]")
        return float(value)
    if kind == "range":
        ok = (isinstance(value, list) and len(value) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
              and arg[0] <= value[0] <= value[1] <= arg[1])
        if not ok:
            raise fail(f"[min, max] with {arg[0]} <= min <= max <= {arg[1]}")
        return (float(value[0]), float(value[1]))
    if kind == "bool":
        if not isinstance(value, bool):
            raise fail("true or false")
        return value
    if kind == "choice":
        if value not in arg:
            raise fail(f"one of {list(arg)}")
        return value
    if kind == "subset":
        if not isinstance(value, list) or not value or any(v not in arg for v in value):
            raise fail(f"a non-empty list from {list(arg)}")
        return tuple(value)
    if kind == "str":
        if not isinstance(value, str):
            raise fail("a string")
        return value
    raise AssertionError(kind)


def _merge(base: dict, override: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


def _read_toml(path: FsPath) -> dict:
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise PresetError(f"{path}: preset file not found (presets: {', '.join(PRESETS)})") from None
    except tomllib.TOMLDecodeError as error:
        raise PresetError(f"{path}: not valid TOML: {error}") from None


def _resolve_raw(preset: str | FsPath | dict, depth: int = 0) -> tuple[dict, str, str]:
    """(raw merged dict, source label for errors, preset name)."""
    if depth > 8:
        raise PresetError(f"{preset}: 'extends' chain too deep")
    if isinstance(preset, dict):
        raw, source, name = dict(preset), "<preset dict>", str(preset.get("name", "custom"))
        raw.pop("name", None)
    else:
        text = str(preset)
        path = FsPath(text)
        if path.suffix != ".toml" and path.parent == FsPath(".") and "/" not in text:
            path = SCENES_DIR / f"{text}.toml"
            if not path.exists():
                raise PresetError(f"{path}: unknown preset {text!r} (known: {', '.join(PRESETS)}; "
                                  "or pass a path to a .toml file)")
        raw, source, name = _read_toml(path), str(path), path.stem
    base = raw.get("extends")
    if base is not None:
        if not isinstance(base, str):
            raise PresetError(f"{source}: field 'extends': expected a preset name or path, got {base!r}")
        target: str | FsPath = base
        if ("/" in base or base.endswith(".toml")) and not isinstance(preset, dict):
            target = (FsPath(source).parent / base).resolve()   # relative to the extending file
        parent, _, _ = _resolve_raw(target, depth + 1)
        raw = _merge(parent, {k: v for k, v in raw.items() if k != "extends"})
    return raw, source, name


def load_preset(preset: str | FsPath | dict) -> tuple[dict[str, dict[str, Any]], str]:
    """Validated preset config {section: {field: value}} and its name.

    `preset`: a name in scenes/ (city, residential, suburban), a path to a .toml file, or a dict
    with the same structure (may use ``extends``).  Raises PresetError naming file and field.
    """
    raw, source, name = _resolve_raw(preset)
    config: dict[str, dict[str, Any]] = {}
    for key, value in raw.items():
        if key in TOP_LEVEL:
            _check_value(source, key, *TOP_LEVEL[key], value)
        elif key not in SCHEMA:
            raise PresetError(f"{source}: field '{key}': unknown section (known: {', '.join(SCHEMA)})")
        elif not isinstance(value, dict):
            raise PresetError(f"{source}: field '{key}': expected a table, got {value!r}")
    for section, fields in SCHEMA.items():
        table = raw.get(section)
        if not isinstance(table, dict):
            raise PresetError(f"{source}: field '{section}': missing table [{section}]")
        for key in table:
            if key not in fields:
                raise PresetError(f"{source}: field '{section}.{key}': unknown field "
                                  f"(known: {', '.join(fields)})")
        config[section] = {}
        for key, (kind, arg) in fields.items():
            if key not in table:
                raise PresetError(f"{source}: field '{section}.{key}': missing")
            config[section][key] = _check_value(source, f"{section}.{key}", kind, arg, table[key])
    s = config["street"]
    if s["corner_radius_m"] < s["sidewalk_m"] + 0.5:
        raise PresetError(f"{source}: field 'street.corner_radius_m': must be at least sidewalk_m + 0.5 "
                          f"= {s['sidewalk_m'] + 0.5}, got {s['corner_radius_m']}")
    e = config["ego"]
    if e["turn_speed_kmh"] > e["cruise_speed_kmh"] + 10 or e["turn_speed_kmh"] > 25:
        raise PresetError(f"{source}: field 'ego.turn_speed_kmh': too fast for the turn")
    if 0 < e["lead_gap_m"] < 10.0:
        raise PresetError(f"{source}: field 'ego.lead_gap_m': must be 0 (none) or >= 10 m, got {e['lead_gap_m']}")
    return config, name


def _jsonable(value: Any) -> Any:
    """Plain Python (JSON-serialisable) copy of nested stats (numpy scalars / arrays -> float / list)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _rng_for(config: dict, seed: int) -> np.random.Generator:
    canonical = json.dumps(config, sort_keys=True, default=list).encode()
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(canonical)])


# ----------------------------------------------------------------------------- geometry builder

class _Parts:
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


def _transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _pose(x: float, y: float, z: float = 0.0, heading: float = 0.0) -> np.ndarray:
    return pose_matrices(np.array([x]), np.array([y]), np.array([heading]), z)[0]


def _box_uv(tris: np.ndarray) -> np.ndarray:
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


def _quad(p0, p1, p2, p3) -> np.ndarray:
    """Two triangles [2,3,3] of the quad p0 p1 p2 p3 (counter-clockwise seen from the front)."""
    p = np.array([p0, p1, p2, p3], dtype=np.float64)
    return np.stack([p[[0, 1, 2]], p[[0, 2, 3]]])


def _planar_uv(tris: np.ndarray, origin: np.ndarray, e_u: np.ndarray, e_v: np.ndarray) -> np.ndarray:
    d = tris - origin
    return np.stack([d @ e_u, d @ e_v], axis=-1)


# unit primitives, triangle soups (computed once)
_UNIT_BOX = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
_UNIT_BOX_TRIS = _UNIT_BOX.vertices[_UNIT_BOX.faces] + 0.5            # [12,3,3] in [0,1]^3
_UNIT_BOX_NORMALS = _UNIT_BOX.face_normals.copy()
_CYL = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=12)
_CYL_TRIS = _CYL.vertices[_CYL.faces] + np.array([0.0, 0.0, 0.5])      # z in [0,1]
_ICO = trimesh.creation.icosphere(subdivisions=2)


def _box_tris(size: Sequence[float], drop_bottom: bool = False) -> np.ndarray:
    """Axis-aligned box [0,sx]x[0,sy]x[0,sz] as triangles [F,3,3] (outward winding)."""
    tris = _UNIT_BOX_TRIS * np.asarray(size, dtype=np.float64)
    if drop_bottom:
        tris = tris[_UNIT_BOX_NORMALS[:, 2] > -0.5]
    return tris


def _add_box(parts: _Parts, category: str, texture: str, T: np.ndarray, size, offset=(0, 0, 0),
             drop_bottom: bool = True) -> None:
    """A box of `size` with its min corner at `offset` in the frame T (UVs in that frame)."""
    tris = _box_tris(size, drop_bottom) + np.asarray(offset, dtype=np.float64)
    parts.add_soup(category, texture, _transform(tris, T), _box_uv(tris))


_CYL_BOTTOM = np.cross(_CYL_TRIS[:, 1] - _CYL_TRIS[:, 0], _CYL_TRIS[:, 2] - _CYL_TRIS[:, 0])[:, 2] < -1e-9


def _add_cylinder(parts: _Parts, category: str, texture: str, T: np.ndarray, radius: float, height: float,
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
    parts.add_soup(category, texture, _transform(tris, T), _box_uv(tris))


def _hexahedron_tris(c: np.ndarray) -> dict[str, np.ndarray]:
    """Faces of a hexahedron with corners c[8] = bottom (x-y-, x+y-, x+y+, x-y+) then top (same),
    as named quads (outward winding)."""
    q = {
        "bottom": (0, 3, 2, 1), "top": (4, 5, 6, 7),
        "front": (1, 2, 6, 5), "back": (3, 0, 4, 7),      # front = +x, back = -x
        "right": (0, 1, 5, 4), "left": (2, 3, 7, 6),      # right = -y, left = +y
    }
    return {k: _quad(*c[list(v)]) for k, v in q.items()}


# ----------------------------------------------------------------------------- objects

def car_parts(parts: _Parts, T: np.ndarray, length: float, width: float, height: float, paint: str,
              rng: np.random.Generator | None = None) -> None:
    """A simple car (body, tapered cabin with glass, roof, four wheels) in frame T.

    Car frame: x forward, y left, z up, origin on the ground at the centre of the footprint;
    bounding box [-L/2, L/2] x [-W/2, W/2] x [0, H].
    """
    L, W, H = length, width, height
    hl, hw = L / 2, W / 2
    z0, z_belt = 0.28, 0.58 * H + 0.05
    bonnet = z_belt - 0.08
    body = np.array([[-hl, -hw, z0], [hl, -hw, z0], [hl, hw, z0], [-hl, hw, z0],
                     [-hl, -hw, z_belt], [hl, -hw, bonnet], [hl, hw, bonnet], [-hl, hw, z_belt]])
    faces = _hexahedron_tris(body)
    tris = np.concatenate([faces[k] for k in ("top", "front", "back", "right", "left", "bottom")])
    parts.add_soup("vehicle", paint, _transform(tris, T), _box_uv(tris))
    # cabin: trapezoid in side view, narrower on top
    xr0, xf0 = -hl + 0.35, hl - 1.25      # base (belt line)
    xr1, xf1 = -hl + 0.70, hl - 2.05      # roof
    w0, w1 = hw - 0.06, hw - 0.18
    cabin = np.array([[xr0, -w0, z_belt], [xf0, -w0, z_belt], [xf0, w0, z_belt], [xr0, w0, z_belt],
                      [xr1, -w1, H], [xf1, -w1, H], [xf1, w1, H], [xr1, w1, H]])
    faces = _hexahedron_tris(cabin)
    glass = np.concatenate([faces[k] for k in ("front", "back", "right", "left")])
    parts.add_soup("vehicle", "car_glass", _transform(glass, T), _box_uv(glass))
    parts.add_soup("vehicle", paint, _transform(faces["top"], T), _box_uv(faces["top"]))
    radius, tyre_w = 0.31, 0.21
    axle = 0.5 * (L - 1.6)  # wheelbase = L - 1.6 (overhangs 0.8 m)
    for x in (-axle, axle):
        for side in (-1, 1):
            _add_cylinder(parts, "vehicle", "tyre", T, radius, tyre_w,
                          base=(x, side * (hw - tyre_w / 2 - 0.02), radius), axis="y")


def car_surfaces(name: str, tiles: dict[str, float], length: float, width: float, height: float,
                 paint: str) -> tuple[Surface, ...]:
    parts = _Parts(tiles)
    car_parts(parts, np.eye(4), length, width, height, paint)
    return tuple(parts.surfaces(prefix=f"{name}/"))


def _add_tree(parts: _Parts, rng: np.random.Generator, x: float, y: float, z: float, scale: float = 1.0,
              foliage: str = "foliage", max_crown_r: float = 10.0) -> None:
    trunk_h = rng.uniform(2.5, 3.4) * scale   # clear height under the crown (>= 2.5 m for street trees)
    trunk_r = rng.uniform(0.12, 0.2) * scale
    crown_r = min(rng.uniform(1.6, 2.6) * scale, max_crown_r)
    squash = rng.uniform(0.8, 1.1)
    # crown vertices are displaced radially by at most 20 %, so its lowest point is >= trunk_h
    crown_z = trunk_h + 1.2 * squash * crown_r
    T = _pose(x, y, z, rng.uniform(0, 2 * np.pi))
    _add_cylinder(parts, "vegetation", "bark", T, trunk_r, crown_z)
    bumps = np.clip(0.08 * rng.standard_normal((len(_ICO.vertices), 1)), -0.2, 0.2)
    v = _ICO.vertices * (1.0 + bumps)
    v = v * np.array([crown_r, crown_r, crown_r * squash]) + np.array([0, 0, crown_z])
    tris = v[_ICO.faces]
    parts.add_soup("vegetation", foliage, _transform(tris, T), _box_uv(tris))


def _add_street_light(parts: _Parts, rng, x: float, y: float, z: float, towards_road: float) -> None:
    """Pole with an arm reaching over the road in direction `towards_road` (heading, rad)."""
    T = _pose(x, y, z, towards_road)
    h = rng.uniform(6.5, 8.0)
    _add_cylinder(parts, "pole", "metal", T, 0.08, h)
    _add_box(parts, "pole", "metal", T, (1.6, 0.1, 0.1), offset=(0.0, -0.05, h - 0.3))
    _add_box(parts, "pole", "metal", T, (0.6, 0.3, 0.15), offset=(1.2, -0.15, h - 0.45))


def _add_sign(parts: _Parts, x: float, y: float, z: float, facing: float) -> None:
    """Sign post with a 0.6 m plate whose front faces heading `facing`."""
    T = _pose(x, y, z, facing)
    _add_cylinder(parts, "pole", "metal", T, 0.035, 2.6)
    plate = _box_tris((0.03, 0.6, 0.6)) + np.array([0.04, -0.3, 2.0])
    front = plate[_UNIT_BOX_NORMALS[:, 0] > 0.5]
    rest = plate[_UNIT_BOX_NORMALS[:, 0] <= 0.5]
    # front face: uv in tiles, [0,1]^2 over the plate (the sign texture is one plate)
    uv = np.stack([(0.3 - front[..., 1]) / 0.6, (front[..., 2] - 2.0) / 0.6], axis=-1)
    parts.add_soup("pole", "sign", _transform(front, T), uv, uv_is_tiles=True)
    parts.add_soup("pole", "metal", _transform(rest, T), _box_uv(rest))


def _add_traffic_light(parts: _Parts, x: float, y: float, z: float, facing: float) -> None:
    T = _pose(x, y, z, facing)
    _add_cylinder(parts, "pole", "metal", T, 0.07, 3.6)
    _add_box(parts, "pole", "paint_black", T, (0.3, 0.35, 0.95), offset=(0.05, -0.175, 2.6))


# ----------------------------------------------------------------------------- buildings

def _facade_openings(parts: _Parts, rng, T: np.ndarray, x0: float, x1: float, y: float, normal_sign: float,
                     height: float, floor_h: float, shopfront: bool, door: bool, sills: bool = False) -> None:
    """Windows (and a door / shopfronts) on the wall y = const of a building frame, spanning x0..x1.

    The openings are quads 3 cm proud of the wall, texture mapped [0,1]^2 (one window per tile);
    with `sills`, upper-floor windows get a concrete sill box (8 cm deep) under them (street
    facades only, to keep the triangle count modest).
    """
    width = x1 - x0
    bays = int(width // 3.0)
    if bays < 1:
        return
    floors = int((height - 0.5) // floor_h)
    bay_w = width / bays
    yy = y + normal_sign * 0.03
    windows, doors = [], []
    door_bay = int(rng.integers(bays)) if door else -1
    for k in range(floors):
        for i in range(bays):
            cx = x0 + (i + 0.5) * bay_w
            if k == 0 and i == door_bay:
                doors.append((cx - 0.55, cx + 0.55, 0.0, 2.2))
            elif k == 0 and shopfront:
                windows.append((cx - 0.42 * bay_w, cx + 0.42 * bay_w, 0.4, 2.8))
            else:
                windows.append((cx - 0.6, cx + 0.6, k * floor_h + 0.9, k * floor_h + 2.4))
    if windows and sills:
        # sills under the upper-floor windows: 8 cm deep, 6 cm high, 10 cm wider than the window
        r = np.array([w_ for w_ in windows if w_[2] > 0.5])
        if len(r):
            n = len(r)
            depth = 0.08
            size = np.stack([r[:, 1] - r[:, 0] + 0.1, np.full(n, depth), np.full(n, 0.06)], -1)
            y0 = y - depth if normal_sign < 0 else y
            offset = np.stack([r[:, 0] - 0.05, np.full(n, y0), r[:, 2] - 0.06], -1)
            tris = (_UNIT_BOX_TRIS[None] * size[:, None, None, :] + offset[:, None, None, :]).reshape(-1, 3, 3)
            parts.add_soup("building", "concrete", _transform(tris, T), _box_uv(tris))
    for texture, rects in (("window", windows), ("door", doors)):
        if not rects:
            continue
        r = np.array(rects)
        a, b = (r[:, 0], r[:, 1]) if normal_sign < 0 else (r[:, 1], r[:, 0])
        n = len(r)
        corners = np.zeros((n, 4, 3))
        corners[:, 0] = np.stack([a, np.full(n, yy), r[:, 2]], -1)
        corners[:, 1] = np.stack([b, np.full(n, yy), r[:, 2]], -1)
        corners[:, 2] = np.stack([b, np.full(n, yy), r[:, 3]], -1)
        corners[:, 3] = np.stack([a, np.full(n, yy), r[:, 3]], -1)
        tris = np.concatenate([corners[:, [0, 1, 2]], corners[:, [0, 2, 3]]])
        uv_q = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        uv = np.concatenate([np.broadcast_to(uv_q[[0, 1, 2]], (n, 3, 2)), np.broadcast_to(uv_q[[0, 2, 3]], (n, 3, 2))])
        parts.add_soup("building", texture, _transform(tris, T), uv, uv_is_tiles=True)


def _add_building(parts: _Parts, rng, T: np.ndarray, frontage: float, depth: float, height: float,
                  cfg: dict) -> None:
    """Building in its frame T: x along the street, y away from it (front wall y = 0 faces -y)."""
    facade = cfg["facades"][int(rng.integers(len(cfg["facades"])))]
    walls = _box_tris((frontage, depth, height))
    normals = _UNIT_BOX_NORMALS
    side = walls[np.abs(normals[:, 2]) < 0.5]
    top = walls[normals[:, 2] > 0.5]
    parts.add_soup("building", facade, _transform(side, T), _box_uv(side))
    if cfg["roof"] == "flat":
        parts.add_soup("building", "roof_flat", _transform(top, T), _box_uv(top))
        parapet = 0.9
        _add_box(parts, "building", facade, T, (frontage, 0.25, parapet), offset=(0, 0, height))
        _add_box(parts, "building", facade, T, (frontage, 0.25, parapet), offset=(0, depth - 0.25, height))
    else:
        rise = min(0.45 * depth, rng.uniform(2.0, 3.5))
        a, b, c = (0, 0, height), (frontage, 0, height), (frontage, depth / 2, height + rise)
        d, e, f = (0, depth / 2, height + rise), (frontage, depth, height), (0, depth, height)
        slopes = np.concatenate([_quad(a, b, c, d), _quad(e, f, d, c)])
        slope_len = math.hypot(depth / 2, rise)
        uv = np.stack([slopes[..., 0], np.where(slopes[..., 1] <= depth / 2,
                                                slopes[..., 1] / (depth / 2), (depth - slopes[..., 1]) / (depth / 2))
                       * slope_len], -1)
        parts.add_soup("building", "roof_tiles", _transform(slopes, T), uv)
        gables = np.array([[f, a, d], [b, e, c]], dtype=np.float64)
        parts.add_soup("building", facade, _transform(gables, T), _box_uv(gables))
    shop = cfg["shopfronts"]
    _facade_openings(parts, rng, T, 0.0, frontage, 0.0, -1.0, height, cfg["floor_height_m"], shop, True, sills=True)
    _facade_openings(parts, rng, T, 0.0, frontage, depth, 1.0, height, cfg["floor_height_m"], False, False)
    # side walls: windows in a side frame whose x runs along the wall and whose wall is y = 0
    # facing -y (outwards): at x = frontage heading +90 deg, at x = 0 heading -90 deg from (0, depth)
    for side_T in (T @ _pose(frontage, 0.0, 0.0, np.pi / 2), T @ _pose(0.0, depth, 0.0, -np.pi / 2)):
        _facade_openings(parts, rng, side_T, 0.0, depth, 0.0, -1.0, height, cfg["floor_height_m"], False, False)


# ----------------------------------------------------------------------------- layout

@dataclass
class _Layout:
    xj: float             # junction centre x
    ha: float             # half width of A (curb to curb)
    hb: float
    a: float              # corner radius
    x_west: float         # extents of the arms (road ends)
    x_east: float
    y_south: float
    y_north: float
    lane_w: float
    lanes_a: int
    lanes_b: int
    parking: float
    sidewalk: float
    curb_h: float


def _solve_turn(displacement: float, transition_m: float) -> tuple[float, list[tuple[float, float, float]]]:
    """Right turn (heading -90 deg) of clothoid(transition) + arc + clothoid whose end point is
    displaced by (D, -D) from its start: solve the arc curvature by bisection."""
    def segments(kappa: float) -> list[tuple[float, float, float]]:
        arc = (np.pi / 2 - transition_m * kappa) / kappa
        return [(transition_m, 0.0, -kappa), (arc, -kappa, -kappa), (transition_m, -kappa, 0.0)]

    lo, hi = 1.0 / (displacement + 5 * transition_m), min(1.0 / max(displacement - transition_m, 0.5),
                                                          np.pi / (2 * transition_m) - 1e-6)
    for _ in range(60):
        kappa = 0.5 * (lo + hi)
        turn = Centreline((0.0, 0.0), 0.0, segments(kappa), ds=0.05)
        if turn.x[-1] > displacement:  # too wide: tighten
            lo = kappa
        else:
            hi = kappa
    return kappa, segments(kappa)


def _ego_and_layout(cfg: dict, duration_s: float) -> tuple[EgoTrajectory, _Layout, dict[str, float]]:
    st, eg = cfg["street"], cfg["ego"]
    w, p = st["lane_width_m"], st["parking_lane_m"]
    ha = st["lanes_per_direction"] * w + p
    hb = st["side_lanes_per_direction"] * w + p
    a = st["corner_radius_m"]
    clear = p + w / 2           # rear-axle path distance from the curb
    y_ego = -ha + clear
    kmh = 1 / 3.6
    v_c, v_t, v_x = eg["cruise_speed_kmh"] * kmh, eg["turn_speed_kmh"] * kmh, eg["exit_speed_kmh"] * kmh
    d_stop = v_c * eg["cruise_s"] + v_c * eg["brake_s"] / 2
    stop_line_gap = STOP_LINE_SETBACK_M
    front_gap = 0.5             # the ego's bumper stops this far before the stop line
    x_stop = d_stop
    x_turn = x_stop + EGO_FRONT_M + front_gap + 0.2 + stop_line_gap
    xj = x_turn + hb + a
    kappa, turn_segments = _solve_turn(a + clear, transition_m=min(3.0, 0.3 * (a + clear)))
    back = 60.0
    turn_len = sum(s[0] for s in turn_segments)
    centreline = Centreline((x_turn - back - x_turn, y_ego), 0.0,
                            [(back + x_turn, 0.0, 0.0)] + turn_segments + [(400.0, 0.0, 0.0)])
    # arc length of the ego origin at t = 0 is back (the line starts at x = -back)
    s0 = back
    s_stop, s_turn = s0 + x_stop, s0 + x_turn
    s_turn_end = s_turn + turn_len
    s_after_launch = s_stop + v_t * eg["launch_s"] / 2
    hold = max(0.2, (s_turn_end - s_after_launch) / v_t)
    phases = []
    if eg["cruise_s"] > 0:
        phases.append(SpeedPhase(eg["cruise_s"], v_c))
    phases += [SpeedPhase(eg["brake_s"], 0.0), SpeedPhase(eg["stop_s"], 0.0),
               SpeedPhase(eg["launch_s"], v_t), SpeedPhase(hold, v_t), SpeedPhase(eg["exit_accel_s"], v_x)]
    profile = SpeedProfile(v_c, phases)
    t_brake = eg["cruise_s"]
    t_stop = t_brake + eg["brake_s"]
    events = {
        "brake_start_s": t_brake, "stop_start_s": t_stop, "stop_end_s": t_stop + eg["stop_s"],
        "turn_start_s": profile.time_at_distance(s_turn - s0),
        "turn_end_s": profile.time_at_distance(s_turn_end - s0),
        "turn_radius_m": 1.0 / kappa, "plan_end_s": profile.end_time_s,
    }
    ego = EgoTrajectory(centreline, profile, s0=s0, events=events)
    cover = max(duration_s, events["turn_end_s"] + 2.0)
    s_end = ego.arc_length(cover)
    x_end, y_end, _, _ = centreline.evaluate(s_end)
    straight_travel = v_c * cover
    layout = _Layout(
        xj=xj, ha=ha, hb=hb, a=a,
        x_west=-back, x_east=max(xj + hb + 90.0, 8.0 + straight_travel + 20.0),
        y_south=min(float(y_end[0]) - 80.0, -ha - 60.0), y_north=ha + 60.0,
        lane_w=w, lanes_a=st["lanes_per_direction"], lanes_b=st["side_lanes_per_direction"],
        parking=p, sidewalk=st["sidewalk_m"], curb_h=st["curb_height_m"],
    )
    events["cover_s"] = cover
    return ego, layout, events


def _arc_points(centre, radius: float, a0: float, a1: float, n: int) -> np.ndarray:
    ang = np.linspace(a0, a1, n)
    return np.stack([centre[0] + radius * np.cos(ang), centre[1] + radius * np.sin(ang)], -1)


def _ribbon(parts: _Parts, category: str, texture: str, line: np.ndarray, normals: np.ndarray,
            d0: float, d1: float, z: float) -> None:
    """Horizontal strip between offsets d0 and d1 (along `normals`) of polyline `line` [N,2] at z;
    UVs from world xy."""
    p0 = line + d0 * normals
    p1 = line + d1 * normals
    P0 = np.concatenate([p0, np.full((len(line), 1), z)], -1)
    P1 = np.concatenate([p1, np.full((len(line), 1), z)], -1)
    t1 = np.stack([P0[:-1], P1[:-1], P1[1:]], 1)
    t2 = np.stack([P0[:-1], P1[1:], P0[1:]], 1)
    tris = np.concatenate([t1, t2])
    _orient_up(tris)
    parts.add_soup(category, texture, tris, tris[..., :2])


def _orient_up(tris: np.ndarray) -> None:
    """Flip horizontal triangles in place so that their normals point up (+z)."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    down = n[:, 2] < 0
    tris[down] = tris[down][:, ::-1]


def _curb_face(parts: _Parts, line: np.ndarray, inward: np.ndarray, height: float) -> None:
    """Vertical curb face along polyline [N,2] from z = 0 to height, facing the road (against the
    `inward` normals [N,2]); u = arc length, v = z."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    bottom = np.concatenate([line, np.zeros((len(line), 1))], -1)
    top = np.concatenate([line, np.full((len(line), 1), height)], -1)
    uv_b = np.stack([s, np.zeros_like(s)], -1)
    uv_t = np.stack([s, np.full_like(s, height)], -1)
    tris = np.concatenate([np.stack([bottom[:-1], bottom[1:], top[1:]], 1), np.stack([bottom[:-1], top[1:], top[:-1]], 1)])
    uv = np.concatenate([np.stack([uv_b[:-1], uv_b[1:], uv_t[1:]], 1), np.stack([uv_b[:-1], uv_t[1:], uv_t[:-1]], 1)])
    normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])[:, :2]
    mid = 0.5 * (inward[:-1] + inward[1:])
    flip = np.einsum("fi,fi->f", normal, np.concatenate([mid, mid])) > 0
    tris[flip], uv[flip] = tris[flip][:, ::-1], uv[flip][:, ::-1]
    parts.add_soup("sidewalk", "concrete", tris, uv)


def _flat_fan(parts: _Parts, category: str, texture: str, centre: np.ndarray, boundary: np.ndarray, z: float) -> None:
    """Fan of triangles from `centre` [2] over the polyline `boundary` [N,2] at height z."""
    c = np.broadcast_to(np.append(centre, z), (len(boundary) - 1, 3))
    b = np.concatenate([boundary, np.full((len(boundary), 1), z)], -1)
    tris = np.stack([c, b[:-1], b[1:]], 1).copy()
    _orient_up(tris)
    parts.add_soup(category, texture, tris, tris[..., :2])


def _flat_rect(parts: _Parts, category: str, texture: str, x0, x1, y0, y1, z: float) -> None:
    tris = _quad((x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z))
    _orient_up(tris)
    parts.add_soup(category, texture, tris, tris[..., :2])


@dataclass
class _Frontage:
    """A straight street edge of a quadrant: curb from `start` along unit `direction` for `length`;
    `inward` points from the road into the block.  `road_heading`: traffic direction of the
    nearest lane (right-hand traffic)."""

    start: np.ndarray
    direction: np.ndarray
    inward: np.ndarray
    length: float
    road_heading: float
    corner_first: bool    # owns the corner square (buildings start right at the corner)
    street: str


def _quadrants(lay: _Layout) -> list[tuple[int, int]]:
    return [(1, 1), (-1, 1), (-1, -1), (1, -1)]


def _build_ground(parts: _Parts, lay: _Layout, ground_tex: str, margin: float = 120.0) -> list[_Frontage]:
    """Road surface, curbs, sidewalks and lots for the four quadrants; returns the frontages."""
    xj, ha, hb, a, sw, ch = lay.xj, lay.ha, lay.hb, lay.a, lay.sidewalk, lay.curb_h
    # roads (asphalt at z = 0): main street full length, cross street arms, corner fillets
    _flat_rect(parts, "road", "asphalt", lay.x_west - margin, lay.x_east + margin, -ha, ha, 0.0)
    _flat_rect(parts, "road", "asphalt", xj - hb, xj + hb, ha, lay.y_north + margin, 0.0)
    _flat_rect(parts, "road", "asphalt", xj - hb, xj + hb, lay.y_south - margin, -ha, 0.0)
    frontages: list[_Frontage] = []
    n_arc = 24
    for qx, qy in _quadrants(lay):
        c = np.array([xj + qx * (hb + a), qy * (ha + a)])
        # arc from the A edge (angle pointing -qy from c) to the B edge (pointing -qx from c)
        ang_a = np.arctan2(-qy, 0.0)
        ang_b = np.arctan2(0.0, -qx)
        # go the short way (90 degrees)
        if abs(((ang_b - ang_a + np.pi) % (2 * np.pi)) - np.pi) > np.pi / 2 + 1e-6:
            raise AssertionError("corner arc")
        d_ang = ((ang_b - ang_a + np.pi) % (2 * np.pi)) - np.pi
        arc = _arc_points(c, a, ang_a, ang_a + d_ang, n_arc)
        sharp = np.array([xj + qx * hb, qy * ha])
        _flat_fan(parts, "road", "asphalt", sharp, arc, 0.0)
        x_far = lay.x_east if qx > 0 else lay.x_west
        y_far = lay.y_north if qy > 0 else lay.y_south
        x_far_m, y_far_m = x_far + qx * margin, y_far + qy * margin
        # curb polyline: A arm end -> arc -> B arm end; inward normals (into the block)
        a_end = np.array([x_far_m, qy * ha])
        b_end = np.array([xj + qx * hb, y_far_m])
        line = np.concatenate([a_end[None], arc, b_end[None]])
        n_arc_in = (c - arc) / np.linalg.norm(c - arc, axis=1, keepdims=True)
        normals = np.concatenate([[[0.0, qy]], n_arc_in, [[qx, 0.0]]])
        _curb_face(parts, line, normals, ch)
        _ribbon(parts, "sidewalk", "concrete", line, normals, 0.0, 0.2, ch)
        _ribbon(parts, "sidewalk", "sidewalk", line, normals, 0.2, sw, ch)
        # lot: the quadrant beyond the lot lines minus the corner fillet, fan from c (star-shaped)
        lot_arc = _arc_points(c, a - sw, ang_a, ang_a + d_ang, n_arc)
        boundary = np.concatenate([
            lot_arc,
            [[xj + qx * (hb + sw), y_far_m], [x_far_m, y_far_m], [x_far_m, qy * (ha + sw)]],
            lot_arc[:1],
        ])
        _flat_fan(parts, "terrain", ground_tex, c, boundary, ch)
        # frontages (curb lines of the straight parts, starting at the corner tangent points)
        start_a = np.array([xj + qx * (hb + a), qy * ha])
        start_b = np.array([xj + qx * hb, qy * (ha + a)])
        heading_a = 0.0 if qy < 0 else np.pi          # south side of A: traffic heading +x
        heading_b = np.pi / 2 if qx > 0 else -np.pi / 2  # east side of B: traffic heading +y
        frontages.append(_Frontage(start_a, np.array([qx, 0.0]), np.array([0.0, qy]),
                                   abs(x_far - start_a[0]), heading_a, True, "A"))
        frontages.append(_Frontage(start_b, np.array([0.0, qy]), np.array([qx, 0.0]),
                                   abs(y_far - start_b[1]), heading_b, False, "B"))
    return frontages


def _markings(parts: _Parts, lay: _Layout) -> None:
    """Lane markings as quads 3 mm above the asphalt: centre lines, dashed lane dividers, parking
    edge lines, stop lines and zebra crossings."""
    z = MARKING_LIFT_M
    xj, ha, hb, a, w = lay.xj, lay.ha, lay.hb, lay.a, lay.lane_w
    rects: list[tuple[float, float, float, float]] = []  # x0, x1, y0, y1

    def line_along(axis: str, offset: float, t0: float, t1: float, width: float, dash: tuple[float, float] | None):
        if t1 <= t0:
            return
        if dash is None:
            segs = [(t0, t1)]
        else:
            on, off = dash
            starts = np.arange(t0, t1, on + off)
            segs = [(s, min(s + on, t1)) for s in starts]
        for s0, s1 in segs:
            if axis == "x":
                rects.append((s0, s1, offset - width / 2, offset + width / 2))
            else:
                rects.append((offset - width / 2, offset + width / 2, s0, s1))

    stop_a = hb + a + STOP_LINE_SETBACK_M      # stop line distance from the junction centre along A
    stop_b = ha + a + STOP_LINE_SETBACK_M
    for lo, hi in ((lay.x_west, xj - stop_a), (xj + stop_a, lay.x_east)):
        line_along("x", 0.0, lo, hi, 0.15, None)
        for k in range(1, lay.lanes_a):
            for sgn in (-1, 1):
                line_along("x", sgn * k * w, lo, hi, 0.12, (3.0, 6.0))
        if lay.parking > 0:
            for sgn in (-1, 1):
                line_along("x", sgn * lay.lanes_a * w, lo, hi, 0.10, None)
    for lo, hi in ((lay.y_south, -stop_b), (stop_b, lay.y_north)):
        line_along("y", xj, lo, hi, 0.15, None)
        for k in range(1, lay.lanes_b):
            for sgn in (-1, 1):
                line_along("y", xj + sgn * k * w, lo, hi, 0.12, (3.0, 6.0))
        if lay.parking > 0:
            for sgn in (-1, 1):
                line_along("y", xj + sgn * lay.lanes_b * w, lo, hi, 0.10, None)
    # stop lines on the incoming lanes of each arm (right-hand traffic)
    na, nb = lay.lanes_a * w, lay.lanes_b * w
    rects.append((xj - stop_a - 0.2, xj - stop_a + 0.2, -na, 0.0))      # west arm, heading +x
    rects.append((xj + stop_a - 0.2, xj + stop_a + 0.2, 0.0, na))       # east arm, heading -x
    rects.append((xj, xj + nb, -stop_b - 0.2, -stop_b + 0.2))           # south arm, heading +y
    rects.append((xj - nb, xj, stop_b - 0.2, stop_b + 0.2))             # north arm, heading -y
    # zebra crossings on the east, north and south arms, just outside the corner arcs
    for k in range(int((2 * ha) // 1.0)):
        y0 = -ha + 0.25 + k * 1.0
        if y0 + 0.5 <= ha:
            rects.append((xj + hb + a - 3.2, xj + hb + a - 0.2, y0, y0 + 0.5))
    for k in range(int((2 * hb) // 1.0)):
        x0 = xj - hb + 0.25 + k * 1.0
        if x0 + 0.5 <= xj + hb:
            rects.append((x0, x0 + 0.5, ha + a - 3.2, ha + a - 0.2))
            rects.append((x0, x0 + 0.5, -(ha + a - 0.2), -(ha + a - 3.2)))
    r = np.array(rects)
    n = len(r)
    corners = np.stack([
        np.stack([r[:, 0], r[:, 2]], -1), np.stack([r[:, 1], r[:, 2]], -1),
        np.stack([r[:, 1], r[:, 3]], -1), np.stack([r[:, 0], r[:, 3]], -1)], 1)
    corners = np.concatenate([corners, np.full((n, 4, 1), z)], -1)
    tris = np.concatenate([corners[:, [0, 1, 2]], corners[:, [0, 2, 3]]])
    parts.add_soup("road", "marking", tris, tris[..., :2])


def _frontage_point(fr: _Frontage, along: float, inward: float) -> np.ndarray:
    return fr.start + along * fr.direction + inward * fr.inward


def _heading_of(vec: np.ndarray) -> float:
    return float(np.arctan2(vec[1], vec[0]))


def _populate(parts: _Parts, rng: np.random.Generator, lay: _Layout, frontages: list[_Frontage],
              cfg: dict, stats: dict) -> None:
    """Buildings, vegetation, street furniture and parked cars along the frontages."""
    bcfg, vcfg, fcfg, tcfg = cfg["buildings"], cfg["vegetation"], cfg["furniture"], cfg["traffic"]
    sw, ch = lay.sidewalk, lay.curb_h
    heights, footprints = [], []
    trees = hedges = parked = lights = signs = 0
    lot_line = sw + bcfg["setback_m"]
    for fr in frontages:
        # corner-owning frontages start at the corner tangent point (leaving a small corner plaza);
        # the others start beyond the deepest building of the corner owner
        if fr.corner_first:
            along = 0.5
        else:
            along = -lay.a + lot_line + bcfg["depth_m"][1] + 1.0
        # frame: x along `direction`, y = inward, so the front wall (y = 0) faces the street
        left_handed = fr.direction[0] * fr.inward[1] - fr.direction[1] * fr.inward[0] < 0
        while along < fr.length - 5.0:
            frontage = rng.uniform(*bcfg["frontage_m"])
            depth = rng.uniform(*bcfg["depth_m"])
            height = rng.uniform(*bcfg["height_m"])
            if along + frontage > fr.length:
                break
            p = _frontage_point(fr, along + (frontage if left_handed else 0.0), lot_line)
            heading = _heading_of(fr.direction if not left_handed else -fr.direction)
            T = _pose(p[0], p[1], ch, heading)
            _add_building(parts, rng, T, frontage, depth, height, bcfg)
            heights.append(height)
            footprints.append(frontage * depth)
            # front yard: hedge along the lot line, yard trees, a car in the drive
            if bcfg["setback_m"] >= 2.0:
                drive_w = 3.0 if bcfg["setback_m"] >= 6.0 else 0.0
                if rng.random() < vcfg["hedge_probability"]:
                    h_len = frontage - drive_w - 0.5
                    if h_len > 1.0:
                        x0 = along + (drive_w if not left_handed else 0.0) + 0.25
                        q = _frontage_point(fr, x0 + (h_len if left_handed else 0.0), sw + 0.3)
                        Th = _pose(q[0], q[1], ch, heading)
                        _add_box(parts, "vegetation", "hedge", Th,
                                 (h_len, 0.7, rng.uniform(0.8, 1.3)))
                        hedges += 1
                n_yard = rng.poisson(vcfg["yard_trees_per_100m"] * frontage / 100.0)
                yard_depth = bcfg["setback_m"] - 0.3
                for _ in range(n_yard):
                    # crown (<= 1.2 r from the trunk with bumps) clears the facade and the sidewalk
                    r_max = max(0.8, min(2.6, (yard_depth - 0.6) / 2 / 1.2))
                    depth_pos = sw + 0.3 + yard_depth / 2
                    lo_x, hi_x = drive_w + 1.2 * r_max, frontage - 1.2 * r_max
                    if hi_x <= lo_x:
                        continue
                    x_in = rng.uniform(lo_x, hi_x)   # measured from the drive's end of the lot
                    q = _frontage_point(fr, along + (frontage - x_in if left_handed else x_in), depth_pos)
                    _add_tree(parts, rng, q[0], q[1], ch, scale=rng.uniform(0.9, 1.3),
                              foliage="foliage_dark" if rng.random() < 0.5 else "foliage", max_crown_r=r_max)
                    trees += 1
                if drive_w > 0 and rng.random() < tcfg["driveway_parking"]:
                    q = _frontage_point(fr, along + drive_w / 2 * (1 if not left_handed else -1)
                                        + (frontage if left_handed else 0.0), sw + bcfg["setback_m"] / 2 + 0.3)
                    car_heading = _heading_of(fr.inward) + (np.pi if rng.random() < 0.5 else 0.0)
                    _parked_car(parts, rng, q, ch, car_heading)
                    parked += 1
            along += frontage + rng.uniform(*bcfg["gap_m"])
        # street furniture on the sidewalk (lights 0.5 m, trees 1.1 m behind the curb)
        start_f = 3.0
        road_dir = _heading_of(-fr.inward)
        if fcfg["light_spacing_m"] > 0:
            for s in np.arange(start_f + rng.uniform(0, fcfg["light_spacing_m"]), fr.length - 2.0,
                               fcfg["light_spacing_m"]):
                q = _frontage_point(fr, s, 0.5)
                _add_street_light(parts, rng, q[0], q[1], ch, road_dir)
                lights += 1
        if vcfg["street_tree_spacing_m"] > 0 and sw >= 2.0:
            for s in np.arange(start_f + 4.0 + rng.uniform(0, vcfg["street_tree_spacing_m"]), fr.length - 2.0,
                               vcfg["street_tree_spacing_m"]):
                if rng.random() < vcfg["tree_probability"]:
                    q = _frontage_point(fr, s, 1.1)
                    _add_tree(parts, rng, q[0], q[1], ch)
                    trees += 1
        n_signs = rng.poisson(fcfg["signs_per_100m"] * fr.length / 100.0)
        for _ in range(n_signs):
            s = rng.uniform(start_f, fr.length - 2.0)
            q = _frontage_point(fr, s, 0.5)
            _add_sign(parts, q[0], q[1], ch, fr.road_heading + np.pi)  # faces oncoming drivers of that lane
            signs += 1
        # traffic light at the corner, facing the traffic approaching on this side
        q = _frontage_point(fr, 1.0, 0.6)
        _add_traffic_light(parts, q[0], q[1], ch, fr.road_heading + np.pi)
        # parked cars in the parking lane, clear of the junction approach
        if lay.parking > 0 and tcfg["parked_occupancy"] > 0:
            slot = 6.0
            for s in np.arange(8.0, fr.length - slot, slot):
                if rng.random() < tcfg["parked_occupancy"]:
                    q = _frontage_point(fr, s + slot / 2, -lay.parking / 2)
                    _parked_car(parts, rng, q, 0.0, fr.road_heading + (np.pi if rng.random() < 0.1 else 0.0))
                    parked += 1
    stats.update(building_heights=heights, building_footprints=footprints, trees=trees, hedges=hedges,
                 parked_cars=parked, lights=lights, signs=signs)


def _random_car_shape(rng: np.random.Generator) -> tuple[float, float, float, str]:
    return (rng.uniform(4.0, 4.8), rng.uniform(1.72, 1.86), rng.uniform(1.40, 1.55),
            CAR_PAINTS[int(rng.integers(len(CAR_PAINTS)))])


def _parked_car(parts: _Parts, rng, xy: np.ndarray, z: float, heading: float) -> None:
    L, W, H, paint = _random_car_shape(rng)
    car_parts(parts, _pose(xy[0], xy[1], z, heading), L, W, H, paint)


# ----------------------------------------------------------------------------- traffic

def _traffic(rng: np.random.Generator, lay: _Layout, ego: EgoTrajectory, cfg: dict, tiles: dict,
             cover_s: float) -> list[MovingObject]:
    tcfg, eg = cfg["traffic"], cfg["ego"]
    w, xj, ha, hb, a = lay.lane_w, lay.xj, lay.ha, lay.hb, lay.a
    kmh = 1 / 3.6
    objects: list[MovingObject] = []

    def add(path, name_hint: str) -> None:
        L, W, H, paint = _random_car_shape(rng)
        oid = len(objects) + 1
        objects.append(MovingObject(oid, car_surfaces(f"car{oid:02d}_{name_hint}", tiles, L, W, H, paint),
                                    path, extent=(L, W, H), kind="car"))

    def straight(x0, y0, heading, length=2000.0) -> Centreline:
        return Centreline((x0, y0), heading, [(length, 0.0, 0.0)], ds=1.0)  # exact for straights

    # 1. lead car: ego's lane and path, ego's speed profile, fixed gap along the path
    if eg["lead_gap_m"] > 0:
        add(PathFollower(ego.centreline, ego.profile, ego.s0 + eg["lead_gap_m"]), "lead")
    # 2. beside the ego at its cruise speed (main street, next lane to the left), goes straight on
    v_c = eg["cruise_speed_kmh"] * kmh
    y_ego = -ha + lay.parking + w / 2
    if lay.lanes_a >= 2:
        add(PathFollower(straight(-20.0, y_ego + w, 0.0), SpeedProfile(v_c, []), 20.0 + rng.uniform(3.0, 9.0)),
            "beside")
    lo, hi = tcfg["speed_kmh"]
    # 3. oncoming on A (heading -x), lanes y > 0: one speed per lane (no overtaking), >= 25 m apart
    lane_speed = [rng.uniform(lo, hi) * kmh for _ in range(lay.lanes_a)]
    lane_next = [xj + 10.0 + rng.uniform(0.0, 15.0) for _ in range(lay.lanes_a)]
    for k in range(tcfg["oncoming_cars"]):
        lane = k % lay.lanes_a
        y = ha - lay.parking - w / 2 - lane * w
        x0 = lane_next[lane]
        lane_next[lane] += 25.0 + rng.uniform(0.0, 20.0)
        add(PathFollower(straight(lay.x_east + 400.0, y, np.pi, 4000.0), SpeedProfile(lane_speed[lane], []),
                         lay.x_east + 400.0 - x0), "oncoming")
    # 4. cross street: leaving south (heading -y) ahead of the ego in a lane of the ego's side
    #    (never closer than 15 m to the lead / ego), cars from the south that stop at the stop line,
    #    cars leaving north.
    n_cross = tcfg["cross_cars"]
    times = np.linspace(0.0, cover_s, 200)
    ego_y = ego.T_world_vehicle(times)[:, 1, 3]
    front_y = ego_y - (eg["lead_gap_m"] + 6.0 if eg["lead_gap_m"] > 0 else 8.0)  # lead or ego front
    # one speed (and, for the waiting queue, one braking profile) per stream: followers in a lane
    # never close up on each other
    v_stream = [rng.uniform(lo, hi) * kmh * 0.7 for _ in range(3)]
    t_cruise, t_brake = rng.uniform(0.5, 3.0), 3.0
    for k in range(n_cross):
        kind, rank = k % 3, k // 3
        v = v_stream[kind]
        if kind == 0:  # leaving south in the ego's lane, slower, kept >= 15 m ahead of the lead
            x = xj - hb + lay.parking + w / 2
            y0 = min(-ha - a - 8.0, float(np.min(front_y + v * times)) - 15.0) - 20.0 * rank
            add(PathFollower(straight(x, 0.0, -np.pi / 2, 4000.0), SpeedProfile(v, []), -y0), "ahead")
        elif kind == 1:  # from the south heading +y, a queue braking to a stop behind the stop line
            x = xj + hb - lay.parking - w / 2
            y_stop = -(ha + a + STOP_LINE_SETBACK_M) - 0.2 - 3.0 - rank * 7.0   # car centre
            y_start = y_stop - v * (t_cruise + t_brake / 2)
            profile = SpeedProfile(v, [SpeedPhase(t_cruise, v), SpeedPhase(t_brake, 0.0)])
            add(PathFollower(straight(x, y_start - 100.0, np.pi / 2, 4000.0), profile, 100.0), "waiting")
        else:  # leaving north (heading +y) from the junction mouth, east half
            x = xj + hb - lay.parking - w / 2
            y0 = ha + a + 4.0 + 15.0 * rank
            add(PathFollower(straight(x, 0.0, np.pi / 2, 4000.0), SpeedProfile(v, []), y0), "north")
    return objects


# ----------------------------------------------------------------------------- public API

def build_world(preset: str | FsPath | dict, seed: int, duration_s: float = 10.0) -> World:
    """Build a deterministic procedural world for (preset, seed) (see module docstring).

    preset: "city" | "residential" | "suburban" (scenes/<name>.toml), a path to a .toml file or a
    dict.  seed: int.  duration_s: the ego trajectory and the scenery cover at least
    max(duration_s, end of the turn + 2 s) plus ~80 m of margin ahead.
    """
    if not (isinstance(duration_s, (int, float)) and 0 < duration_s <= 600):
        raise ValueError(f"build_world: duration_s must be in (0, 600], got {duration_s!r}")
    cfg, name = load_preset(preset)
    rng = _rng_for(cfg, seed)
    texture_rng, layout_rng, traffic_rng = rng.spawn(3)
    names = [k for k in CATALOGUE if k != "checker"]
    textures, tiles = make_textures(texture_rng, names)
    ego, lay, events = _ego_and_layout(cfg, float(duration_s))
    parts = _Parts(tiles)
    frontages = _build_ground(parts, lay, cfg["vegetation"]["ground"])
    _markings(parts, lay)
    stats: dict[str, Any] = {"street_width_m": 2 * lay.ha, "cross_street_width_m": 2 * lay.hb,
                             "junction_xy": (lay.xj, 0.0), "lanes_per_direction": lay.lanes_a,
                             "sidewalk_m": lay.sidewalk, "setback_m": cfg["buildings"]["setback_m"],
                             "ego_events": events}
    _populate(parts, layout_rng, lay, frontages, cfg, stats)
    moving = _traffic(traffic_rng, lay, ego, cfg, tiles, events["cover_s"])
    static = parts.surfaces(prefix="static/")
    stats["static_triangles"] = sum(s.triangle_count for s in static)
    stats["moving_cars"] = len(moving)
    elevation, azimuth = np.radians(rng.uniform(25, 55)), rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return World(static=static, moving=moving, textures=textures, texture_tile_metres=tiles, ego=ego,
                 sun_direction=sun, preset=name, seed=int(seed), duration_s=float(duration_s),
                 stats=_jsonable(stats))


# ----------------------------------------------------------------------------- analytic worlds

def _static_ego(ego_poses: tuple[np.ndarray, np.ndarray] | None) -> PosesEgo:
    if ego_poses is None:
        return PosesEgo(np.array([0.0]), np.eye(4))
    times, poses = ego_poses
    return PosesEgo(np.asarray(times, float), np.asarray(poses, float))


def _plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane unit axes (u, v) with u x v = normal: v is 'up' for vertical planes; for a
    horizontal plane (normal +-z) u = world x."""
    if abs(normal[2]) > 0.999:
        u = np.array([1.0, 0.0, 0.0])
    else:
        u = np.cross([0.0, 0.0, 1.0], normal)
        u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def analytic_world(kind: str = "plane", *, seed: int = 0,
                   ego_poses: tuple[np.ndarray, np.ndarray] | None = None,
                   point: Sequence[float] = (10.0, 0.0, 0.0), normal: Sequence[float] = (-1.0, 0.0, 0.0),
                   size_m: float = 60.0,
                   centre: Sequence[float] = (8.0, 0.0, 1.5), radius_m: float = 1.5, subdivisions: int = 5,
                   points: np.ndarray | Sequence[Sequence[float]] = ((6.0, -1.0, 0.5), (8.0, 1.0, 1.0), (12.0, 0.0, 2.0)),
                   marker_size_m: float = 0.3, marker_shape: str = "cube", markers_moving: bool = False,
                   duration_s: float = 1.0) -> World:
    """Closed-form validation worlds (no sky geometry; everything else is empty).

    Ego: static with T_world_vehicle = identity (the vehicle frame is the world frame; the camera
    is at T_vehicle_camera), speed 0, yaw rate 0 - or ``ego_poses = (times [N], T_world_vehicle
    [N,4,4])`` interpolated piecewise-linearly (synth.trajectory.PosesEgo).

    kind="plane": one square, 2 triangles (exactly planar): the points p with
        (p - point) . n = 0 and |(p - point) . u| <= size_m / 2, |(p - point) . v| <= size_m / 2,
        n = normal / |normal|; u = normalize(z x n), v = n x u for non-horizontal planes (v points
        up), u = world x for horizontal ones.  Default: the wall x = 10 m facing the ego (n = -x),
        centred at (10, 0, 0), 60 m square.  Texture "checker" (0.25 m checks + noise, 2 m tile),
        uv = ((p - point) . u, (p - point) . v) / 2 m.  Surface name "plane".
    kind="sphere": icosphere (trimesh, `subdivisions`, default 5 = 20480 triangles) with vertices
        exactly on the sphere |p - centre| = radius_m (default centre (8, 0, 1.5), radius 1.5 m);
        the flat faces lie inside the sphere by at most ``stats['max_radial_error_m']`` (0.43 mm
        for the default).  Texture "checker", box-projected UVs.  Surface name "sphere".
    kind="markers": one axis-aligned cube of edge marker_size_m (marker_shape="cube") or icosphere
        of radius marker_size_m / 2 (subdivision 3, "sphere") centred at each of `points` [N,3].
        Static surfaces "marker/000", "marker/001", ... in world coordinates, or, with
        markers_moving=True, MovingObjects with object_id = i + 1, surfaces centred on the object
        origin and a constant path T_world_object = translation(points[i]).
    """
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(kind.encode())])
    textures, tiles = make_textures(rng, ["checker"])
    static: list[Surface] = []
    moving: list[MovingObject] = []
    stats: dict[str, Any] = {"kind": kind}
    if kind == "plane":
        p0 = np.asarray(point, dtype=np.float64)
        n = np.asarray(normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        u, v = _plane_axes(n)
        h = size_m / 2
        corners = np.array([p0 - h * u - h * v, p0 + h * u - h * v, p0 + h * u + h * v, p0 - h * u + h * v])
        uv = np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) / tiles["checker"]
        static.append(Surface("plane", corners, np.array([[0, 1, 2], [0, 2, 3]]), uv, "checker", "marker"))
        stats.update(point=p0, normal=n, u=u, v=v, size_m=size_m)
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
        vertices = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
        tris = vertices[mesh.faces] * radius_m
        centroid_r = np.linalg.norm(tris.mean(axis=1), axis=1)
        # distance of the plane of each face from the centre is the minimum over the face
        nrm = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        plane_d = np.abs(np.einsum("fi,fi->f", nrm / np.linalg.norm(nrm, axis=1, keepdims=True), tris[:, 0]))
        tris = tris + np.asarray(centre, dtype=np.float64)
        f = len(tris)
        static.append(Surface("sphere", tris.reshape(-1, 3), np.arange(3 * f).reshape(f, 3),
                              (_box_uv(tris) / tiles["checker"]).reshape(-1, 2), "checker", "marker"))
        stats.update(centre=np.asarray(centre, float), radius_m=radius_m,
                     max_radial_error_m=float(radius_m - min(plane_d.min(), centroid_r.min())))
    elif kind == "markers":
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if marker_shape == "cube":
            tris = _box_tris((marker_size_m,) * 3) - marker_size_m / 2
        elif marker_shape == "sphere":
            ico = trimesh.creation.icosphere(subdivisions=3, radius=marker_size_m / 2)
            tris = ico.vertices[ico.faces]
        else:
            raise ValueError(f"analytic_world: marker_shape must be 'cube' or 'sphere', got {marker_shape!r}")
        f = len(tris)
        uv = (_box_uv(tris) / tiles["checker"]).reshape(-1, 2)
        for i, p in enumerate(pts):
            if markers_moving:
                s = Surface(f"marker/{i:03d}", tris.reshape(-1, 3), np.arange(3 * f).reshape(f, 3), uv,
                            "checker", "marker")
                T = np.eye(4)
                T[:3, 3] = p
                moving.append(MovingObject(i + 1, (s,), StaticPath(T), extent=(marker_size_m,) * 3, kind="marker"))
            else:
                static.append(Surface(f"marker/{i:03d}", (tris + p).reshape(-1, 3), np.arange(3 * f).reshape(f, 3),
                                      uv, "checker", "marker"))
        stats.update(points=pts, marker_size_m=marker_size_m, marker_shape=marker_shape)
    else:
        raise ValueError(f"analytic_world: kind must be 'plane', 'sphere' or 'markers', got {kind!r}")
    sun = np.array([0.3, 0.2, 0.93])
    return World(static=static, moving=moving, textures=textures, texture_tile_metres=tiles,
                 ego=_static_ego(ego_poses), sun_direction=sun, preset=f"analytic:{kind}", seed=int(seed),
                 duration_s=float(duration_s), stats=_jsonable(stats))
