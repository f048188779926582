"""The street builders: the junction layout, the ego's plan, road, curbs, sidewalks, lots, lane
markings, the buildings and furniture along the frontages, and the traffic.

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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.meshes import Parts, add_box, pose, quad
from synth.props import (
    add_building,
    add_sign,
    add_street_light,
    add_traffic_light,
    add_tree,
    car_surfaces,
    parked_car,
    random_car_shape,
)
from synth.trajectory import Centreline, EgoTrajectory, PathFollower, SpeedPhase, SpeedProfile
from synth.world import MovingObject

__all__ = ["Layout", "Frontage", "ego_and_layout", "build_ground", "add_markings", "populate", "build_traffic",
           "EGO_FRONT_M", "MARKING_LIFT_M", "STOP_LINE_SETBACK_M"]

# Ego car geometry in the vehicle frame (rear-axle origin), used for clearance.
EGO_FRONT_M = 3.9      # front bumper (the WoodScape front camera sits at x = 3.75 m)
EGO_REAR_M = 1.0       # rear overhang
EGO_HALF_WIDTH_M = 0.95
EGO_HEIGHT_M = 1.6
MARKING_LIFT_M = 0.003  # lane markings float 3 mm above the asphalt (no z-fighting)
STOP_LINE_SETBACK_M = 0.6  # stop line centre before the corner tangent point (0.4 m wide)


# ----------------------------------------------------------------------------- layout

@dataclass
class Layout:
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


def ego_and_layout(cfg: dict, duration_s: float) -> tuple[EgoTrajectory, Layout, dict[str, float]]:
    """The ego's plan (cruise, brake to the stop line, wait, launch, right turn, exit) and the junction
    layout that fits it; events: the plan's times (s) and turn radius (m), ``cover_s`` included."""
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
    layout = Layout(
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


def _ribbon(parts: Parts, category: str, texture: str, line: np.ndarray, normals: np.ndarray,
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


def _curb_face(parts: Parts, line: np.ndarray, inward: np.ndarray, height: float) -> None:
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


def _flat_fan(parts: Parts, category: str, texture: str, centre: np.ndarray, boundary: np.ndarray, z: float) -> None:
    """Fan of triangles from `centre` [2] over the polyline `boundary` [N,2] at height z."""
    c = np.broadcast_to(np.append(centre, z), (len(boundary) - 1, 3))
    b = np.concatenate([boundary, np.full((len(boundary), 1), z)], -1)
    tris = np.stack([c, b[:-1], b[1:]], 1).copy()
    _orient_up(tris)
    parts.add_soup(category, texture, tris, tris[..., :2])


def _flat_rect(parts: Parts, category: str, texture: str, x0, x1, y0, y1, z: float) -> None:
    tris = quad((x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z))
    _orient_up(tris)
    parts.add_soup(category, texture, tris, tris[..., :2])


@dataclass
class Frontage:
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


def _quadrants(lay: Layout) -> list[tuple[int, int]]:
    return [(1, 1), (-1, 1), (-1, -1), (1, -1)]


def build_ground(parts: Parts, lay: Layout, ground_tex: str, margin: float = 120.0) -> list[Frontage]:
    """Road surface, curbs, sidewalks and lots for the four quadrants; returns the frontages."""
    xj, ha, hb, a, sw, ch = lay.xj, lay.ha, lay.hb, lay.a, lay.sidewalk, lay.curb_h
    # roads (asphalt at z = 0): main street full length, cross street arms, corner fillets
    _flat_rect(parts, "road", "asphalt", lay.x_west - margin, lay.x_east + margin, -ha, ha, 0.0)
    _flat_rect(parts, "road", "asphalt", xj - hb, xj + hb, ha, lay.y_north + margin, 0.0)
    _flat_rect(parts, "road", "asphalt", xj - hb, xj + hb, lay.y_south - margin, -ha, 0.0)
    frontages: list[Frontage] = []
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
        frontages.append(Frontage(start_a, np.array([qx, 0.0]), np.array([0.0, qy]),
                                   abs(x_far - start_a[0]), heading_a, True, "A"))
        frontages.append(Frontage(start_b, np.array([0.0, qy]), np.array([qx, 0.0]),
                                   abs(y_far - start_b[1]), heading_b, False, "B"))
    return frontages


def add_markings(parts: Parts, lay: Layout) -> None:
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


def _frontage_point(fr: Frontage, along: float, inward: float) -> np.ndarray:
    return fr.start + along * fr.direction + inward * fr.inward


def _heading_of(vec: np.ndarray) -> float:
    return float(np.arctan2(vec[1], vec[0]))


def populate(parts: Parts, rng: np.random.Generator, lay: Layout, frontages: list[Frontage],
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
            T = pose(p[0], p[1], ch, heading)
            add_building(parts, rng, T, frontage, depth, height, bcfg)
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
                        Th = pose(q[0], q[1], ch, heading)
                        add_box(parts, "vegetation", "hedge", Th,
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
                    add_tree(parts, rng, q[0], q[1], ch, scale=rng.uniform(0.9, 1.3),
                              foliage="foliage_dark" if rng.random() < 0.5 else "foliage", max_crown_r=r_max)
                    trees += 1
                if drive_w > 0 and rng.random() < tcfg["driveway_parking"]:
                    q = _frontage_point(fr, along + drive_w / 2 * (1 if not left_handed else -1)
                                        + (frontage if left_handed else 0.0), sw + bcfg["setback_m"] / 2 + 0.3)
                    car_heading = _heading_of(fr.inward) + (np.pi if rng.random() < 0.5 else 0.0)
                    parked_car(parts, rng, q, ch, car_heading)
                    parked += 1
            along += frontage + rng.uniform(*bcfg["gap_m"])
        # street furniture on the sidewalk (lights 0.5 m, trees 1.1 m behind the curb)
        start_f = 3.0
        road_dir = _heading_of(-fr.inward)
        if fcfg["light_spacing_m"] > 0:
            for s in np.arange(start_f + rng.uniform(0, fcfg["light_spacing_m"]), fr.length - 2.0,
                               fcfg["light_spacing_m"]):
                q = _frontage_point(fr, s, 0.5)
                add_street_light(parts, rng, q[0], q[1], ch, road_dir)
                lights += 1
        if vcfg["street_tree_spacing_m"] > 0 and sw >= 2.0:
            for s in np.arange(start_f + 4.0 + rng.uniform(0, vcfg["street_tree_spacing_m"]), fr.length - 2.0,
                               vcfg["street_tree_spacing_m"]):
                if rng.random() < vcfg["tree_probability"]:
                    q = _frontage_point(fr, s, 1.1)
                    add_tree(parts, rng, q[0], q[1], ch)
                    trees += 1
        n_signs = rng.poisson(fcfg["signs_per_100m"] * fr.length / 100.0)
        for _ in range(n_signs):
            s = rng.uniform(start_f, fr.length - 2.0)
            q = _frontage_point(fr, s, 0.5)
            add_sign(parts, q[0], q[1], ch, fr.road_heading + np.pi)  # faces oncoming drivers of that lane
            signs += 1
        # traffic light at the corner, facing the traffic approaching on this side
        q = _frontage_point(fr, 1.0, 0.6)
        add_traffic_light(parts, q[0], q[1], ch, fr.road_heading + np.pi)
        # parked cars in the parking lane, clear of the junction approach
        if lay.parking > 0 and tcfg["parked_occupancy"] > 0:
            slot = 6.0
            for s in np.arange(8.0, fr.length - slot, slot):
                if rng.random() < tcfg["parked_occupancy"]:
                    q = _frontage_point(fr, s + slot / 2, -lay.parking / 2)
                    parked_car(parts, rng, q, 0.0, fr.road_heading + (np.pi if rng.random() < 0.1 else 0.0))
                    parked += 1
    stats.update(building_heights=heights, building_footprints=footprints, trees=trees, hedges=hedges,
                 parked_cars=parked, lights=lights, signs=signs)




# ----------------------------------------------------------------------------- traffic

def build_traffic(rng: np.random.Generator, lay: Layout, ego: EgoTrajectory, cfg: dict, tiles: dict,
             cover_s: float) -> list[MovingObject]:
    """The moving cars (lead, beside, oncoming, cross street), object ids 1, 2, ... in that order."""
    tcfg, eg = cfg["traffic"], cfg["ego"]
    w, xj, ha, hb, a = lay.lane_w, lay.xj, lay.ha, lay.hb, lay.a
    kmh = 1 / 3.6
    objects: list[MovingObject] = []

    def add(path, name_hint: str) -> None:
        L, W, H, paint = random_car_shape(rng)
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

