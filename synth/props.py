"""Street objects built from synth.meshes primitives: cars, trees, street lights, sign posts,
traffic lights and buildings (walls, flat or pitched roofs, windows, doors, shopfronts).

Each ``add_*`` function appends triangles to a :class:`synth.meshes.Parts` in a local frame
``T`` (x along the street or forward, y left / away from the street, z up, metres); the
random draws come from the caller's ``numpy.random.Generator`` in a fixed order, so a world
is a function of (preset, seed).
"""

from __future__ import annotations

import math

import numpy as np

from synth.meshes import (
    ICOSPHERE,
    UNIT_BOX_NORMALS,
    UNIT_BOX_TRIS,
    Parts,
    add_box,
    add_cylinder,
    box_tris,
    box_uv,
    hexahedron_tris,
    pose,
    quad,
    transform,
)
from synth.textures import CAR_PAINTS
from synth.world import Surface

__all__ = [
    "car_parts", "car_surfaces", "random_car_shape", "parked_car", "add_tree", "add_street_light", "add_sign",
    "add_traffic_light", "add_building",
]


# ----------------------------------------------------------------------------- objects

def car_parts(parts: Parts, T: np.ndarray, length: float, width: float, height: float, paint: str,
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
    faces = hexahedron_tris(body)
    tris = np.concatenate([faces[k] for k in ("top", "front", "back", "right", "left", "bottom")])
    parts.add_soup("vehicle", paint, transform(tris, T), box_uv(tris))
    # cabin: trapezoid in side view, narrower on top
    xr0, xf0 = -hl + 0.35, hl - 1.25      # base (belt line)
    xr1, xf1 = -hl + 0.70, hl - 2.05      # roof
    w0, w1 = hw - 0.06, hw - 0.18
    cabin = np.array([[xr0, -w0, z_belt], [xf0, -w0, z_belt], [xf0, w0, z_belt], [xr0, w0, z_belt],
                      [xr1, -w1, H], [xf1, -w1, H], [xf1, w1, H], [xr1, w1, H]])
    faces = hexahedron_tris(cabin)
    glass = np.concatenate([faces[k] for k in ("front", "back", "right", "left")])
    parts.add_soup("vehicle", "car_glass", transform(glass, T), box_uv(glass))
    parts.add_soup("vehicle", paint, transform(faces["top"], T), box_uv(faces["top"]))
    radius, tyre_w = 0.31, 0.21
    axle = 0.5 * (L - 1.6)  # wheelbase = L - 1.6 (overhangs 0.8 m)
    for x in (-axle, axle):
        for side in (-1, 1):
            add_cylinder(parts, "vehicle", "tyre", T, radius, tyre_w,
                          base=(x, side * (hw - tyre_w / 2 - 0.02), radius), axis="y")


def car_surfaces(name: str, tiles: dict[str, float], length: float, width: float, height: float,
                 paint: str) -> tuple[Surface, ...]:
    """A moving car's surfaces in its own frame (see car_parts), named ``<name>/vehicle/<texture>``."""
    parts = Parts(tiles)
    car_parts(parts, np.eye(4), length, width, height, paint)
    return tuple(parts.surfaces(prefix=f"{name}/"))


def add_tree(parts: Parts, rng: np.random.Generator, x: float, y: float, z: float, scale: float = 1.0,
              foliage: str = "foliage", max_crown_r: float = 10.0) -> None:
    """A street or yard tree at (x, y, z): trunk + bumpy icosphere crown (radius <= max_crown_r)."""
    trunk_h = rng.uniform(2.5, 3.4) * scale   # clear height under the crown (>= 2.5 m for street trees)
    trunk_r = rng.uniform(0.12, 0.2) * scale
    crown_r = min(rng.uniform(1.6, 2.6) * scale, max_crown_r)
    squash = rng.uniform(0.8, 1.1)
    # crown vertices are displaced radially by at most 20 %, so its lowest point is >= trunk_h
    crown_z = trunk_h + 1.2 * squash * crown_r
    T = pose(x, y, z, rng.uniform(0, 2 * np.pi))
    add_cylinder(parts, "vegetation", "bark", T, trunk_r, crown_z)
    bumps = np.clip(0.08 * rng.standard_normal((len(ICOSPHERE.vertices), 1)), -0.2, 0.2)
    v = ICOSPHERE.vertices * (1.0 + bumps)
    v = v * np.array([crown_r, crown_r, crown_r * squash]) + np.array([0, 0, crown_z])
    tris = v[ICOSPHERE.faces]
    parts.add_soup("vegetation", foliage, transform(tris, T), box_uv(tris))


def add_street_light(parts: Parts, rng: np.random.Generator, x: float, y: float, z: float, towards_road: float) -> None:
    """Pole with an arm reaching over the road in direction `towards_road` (heading, rad)."""
    T = pose(x, y, z, towards_road)
    h = rng.uniform(6.5, 8.0)
    add_cylinder(parts, "pole", "metal", T, 0.08, h)
    add_box(parts, "pole", "metal", T, (1.6, 0.1, 0.1), offset=(0.0, -0.05, h - 0.3))
    add_box(parts, "pole", "metal", T, (0.6, 0.3, 0.15), offset=(1.2, -0.15, h - 0.45))


def add_sign(parts: Parts, x: float, y: float, z: float, facing: float) -> None:
    """Sign post with a 0.6 m plate whose front faces heading `facing`."""
    T = pose(x, y, z, facing)
    add_cylinder(parts, "pole", "metal", T, 0.035, 2.6)
    plate = box_tris((0.03, 0.6, 0.6)) + np.array([0.04, -0.3, 2.0])
    front = plate[UNIT_BOX_NORMALS[:, 0] > 0.5]
    rest = plate[UNIT_BOX_NORMALS[:, 0] <= 0.5]
    # front face: uv in tiles, [0,1]^2 over the plate (the sign texture is one plate)
    uv = np.stack([(0.3 - front[..., 1]) / 0.6, (front[..., 2] - 2.0) / 0.6], axis=-1)
    parts.add_soup("pole", "sign", transform(front, T), uv, uv_is_tiles=True)
    parts.add_soup("pole", "metal", transform(rest, T), box_uv(rest))


def add_traffic_light(parts: Parts, x: float, y: float, z: float, facing: float) -> None:
    """Pole with a signal head whose front faces heading `facing`."""
    T = pose(x, y, z, facing)
    add_cylinder(parts, "pole", "metal", T, 0.07, 3.6)
    add_box(parts, "pole", "paint_black", T, (0.3, 0.35, 0.95), offset=(0.05, -0.175, 2.6))


# ----------------------------------------------------------------------------- buildings

def _facade_openings(parts: Parts, rng: np.random.Generator, T: np.ndarray, x0: float, x1: float, y: float, normal_sign: float,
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
            tris = (UNIT_BOX_TRIS[None] * size[:, None, None, :] + offset[:, None, None, :]).reshape(-1, 3, 3)
            parts.add_soup("building", "concrete", transform(tris, T), box_uv(tris))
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
        parts.add_soup("building", texture, transform(tris, T), uv, uv_is_tiles=True)


def add_building(parts: Parts, rng: np.random.Generator, T: np.ndarray, frontage: float, depth: float, height: float,
                  cfg: dict) -> None:
    """Building in its frame T: x along the street, y away from it (front wall y = 0 faces -y)."""
    facade = cfg["facades"][int(rng.integers(len(cfg["facades"])))]
    walls = box_tris((frontage, depth, height))
    normals = UNIT_BOX_NORMALS
    side = walls[np.abs(normals[:, 2]) < 0.5]
    top = walls[normals[:, 2] > 0.5]
    parts.add_soup("building", facade, transform(side, T), box_uv(side))
    if cfg["roof"] == "flat":
        parts.add_soup("building", "roof_flat", transform(top, T), box_uv(top))
        parapet = 0.9
        add_box(parts, "building", facade, T, (frontage, 0.25, parapet), offset=(0, 0, height))
        add_box(parts, "building", facade, T, (frontage, 0.25, parapet), offset=(0, depth - 0.25, height))
    else:
        rise = min(0.45 * depth, rng.uniform(2.0, 3.5))
        a, b, c = (0, 0, height), (frontage, 0, height), (frontage, depth / 2, height + rise)
        d, e, f = (0, depth / 2, height + rise), (frontage, depth, height), (0, depth, height)
        slopes = np.concatenate([quad(a, b, c, d), quad(e, f, d, c)])
        slope_len = math.hypot(depth / 2, rise)
        uv = np.stack([slopes[..., 0], np.where(slopes[..., 1] <= depth / 2,
                                                slopes[..., 1] / (depth / 2), (depth - slopes[..., 1]) / (depth / 2))
                       * slope_len], -1)
        parts.add_soup("building", "roof_tiles", transform(slopes, T), uv)
        gables = np.array([[f, a, d], [b, e, c]], dtype=np.float64)
        parts.add_soup("building", facade, transform(gables, T), box_uv(gables))
    shop = cfg["shopfronts"]
    _facade_openings(parts, rng, T, 0.0, frontage, 0.0, -1.0, height, cfg["floor_height_m"], shop, True, sills=True)
    _facade_openings(parts, rng, T, 0.0, frontage, depth, 1.0, height, cfg["floor_height_m"], False, False)
    # side walls: windows in a side frame whose x runs along the wall and whose wall is y = 0
    # facing -y (outwards): at x = frontage heading +90 deg, at x = 0 heading -90 deg from (0, depth)
    for side_T in (T @ pose(frontage, 0.0, 0.0, np.pi / 2), T @ pose(0.0, depth, 0.0, -np.pi / 2)):
        _facade_openings(parts, rng, side_T, 0.0, depth, 0.0, -1.0, height, cfg["floor_height_m"], False, False)




def random_car_shape(rng: np.random.Generator) -> tuple[float, float, float, str]:
    """(length, width, height) in metres and a paint texture, drawn in this order."""
    return (rng.uniform(4.0, 4.8), rng.uniform(1.72, 1.86), rng.uniform(1.40, 1.55),
            CAR_PAINTS[int(rng.integers(len(CAR_PAINTS)))])


def parked_car(parts: Parts, rng: np.random.Generator, xy: np.ndarray, z: float, heading: float) -> None:
    """A random car standing at xy [2] on height z, facing `heading` (rad)."""
    L, W, H, paint = random_car_shape(rng)
    car_parts(parts, pose(xy[0], xy[1], z, heading), L, W, H, paint)

