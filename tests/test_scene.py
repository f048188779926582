"""Tests of the scene side of synth: presets, world geometry, textures, trajectories, traffic.

Checks are against independent references where possible: an exact separating-axis
triangle/box test for clearance, finite differences of the poses for speed and yaw rate,
numerical quadrature for the closed-form speed-profile integral, circle geometry for arcs,
FFT spectra for band-limiting, and the preset files themselves for the layout figures.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.spatial.transform import Rotation

from fdn.schema import ConfigError
from synth.analytic import analytic_world
from synth.presets import PRESETS, SCENES_DIR, load_preset
from synth.scene import build_world
from synth.textures import CATALOGUE, MIN_WAVELENGTH_M, make_textures
from synth.trajectory import Centreline, PathFollower, SpeedPhase, SpeedProfile
from synth.world import MovingObject, Surface, World

KMH = 1 / 3.6
# ego car volume in the vehicle frame (rear-axle origin) + 1.5 m ahead of the camera (x = 3.75 m)
EGO_BOX_MIN = np.array([-1.0, -1.0, 0.03])
EGO_BOX_MAX = np.array([3.75 + 1.5, 1.0, 1.8])


@pytest.fixture(scope="module")
def worlds() -> dict[str, World]:
    return {p: build_world(p, 0) for p in PRESETS}


@pytest.fixture(scope="module")
def front_extrinsic(front_calibration) -> np.ndarray:
    ext = front_calibration["extrinsic"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(ext["quaternion"]).as_matrix()
    T[:3, 3] = ext["translation"]
    return T


def _times(world: World, step: float = 0.1) -> np.ndarray:
    return np.arange(0.0, world.stats["ego_events"]["cover_s"] + 1e-9, step)


def _heading(T: np.ndarray) -> np.ndarray:
    return np.unwrap(np.arctan2(T[..., 1, 0], T[..., 0, 0]))


# ----------------------------------------------------------------------------- independent geometry

def tri_box_overlap(tris: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Exact separating-axis test (Akenine-Moller) of triangles [F,3,3] against the axis-aligned
    box [lo, hi] in the same frame -> bool [F]."""
    c, h = (lo + hi) / 2, (hi - lo) / 2
    v = tris - c
    sep = np.any((v.min(1) > h) | (v.max(1) < -h), axis=1)
    edges = [v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]]
    n = np.cross(edges[0], edges[1])
    sep |= np.abs(np.einsum("fi,fi->f", n, v[:, 0])) > np.abs(n) @ h
    for e in edges:
        for k in range(3):
            axis = np.cross(np.eye(3)[k], e)
            p = np.einsum("fvi,fi->fv", v, axis)
            r = np.abs(axis) @ h
            sep |= (p.min(1) > r) | (p.max(1) < -r)
    return ~sep


def test_tri_box_overlap_reference():
    lo, hi = np.zeros(3), np.ones(3)
    tris = np.array([
        [[0.5, 0.5, 0.5], [0.6, 0.5, 0.5], [0.5, 0.6, 0.5]],       # inside
        [[2.0, 2.0, 2.0], [3.0, 2.0, 2.0], [2.0, 3.0, 2.0]],       # far away
        [[-1.0, 0.5, -1.0], [2.0, 0.5, -1.0], [0.5, 0.5, 3.0]],    # large, cuts through
        [[1.2, -0.5, 0.5], [2.5, 0.8, 0.5], [1.2, 0.8, 0.5]],      # AABBs overlap, triangle does not
    ])
    assert tri_box_overlap(tris, lo, hi).tolist() == [True, False, True, False]


def _static_hits(world: World, T_world_box: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 tris: np.ndarray, tri_lo: np.ndarray, tri_hi: np.ndarray) -> int:
    """Number of static triangles intersecting the box [lo, hi] of the frames T_world_box [N,4,4]."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    hits = 0
    for T in T_world_box:
        wc = corners @ T[:3, :3].T + T[:3, 3]
        cand = np.all((tri_hi >= wc.min(0)) & (tri_lo <= wc.max(0)), axis=1)
        if not cand.any():
            continue
        local = (tris[cand] - T[:3, 3]) @ T[:3, :3]
        hits += int(tri_box_overlap(local, lo, hi).sum())
    return hits


def _all_static_tris(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tris = np.concatenate([s.vertices[s.faces] for s in world.static])
    return tris, tris.min(1), tris.max(1)


def _object_box(obj: MovingObject) -> tuple[np.ndarray, np.ndarray]:
    v = np.concatenate([s.vertices for s in obj.surfaces])
    return v.min(0), v.max(0)


# ----------------------------------------------------------------------------- contract and validity

def test_surfaces_valid(worlds):
    for preset, w in worlds.items():
        names = [s.name for s in w.all_surfaces()]
        assert len(names) == len(set(names)), preset
        total = 0
        for s in w.all_surfaces():
            assert s.vertices.dtype == np.float64 and s.vertices.shape[1] == 3
            assert s.uv.shape == (len(s.vertices), 2) and np.isfinite(s.uv).all()
            assert np.isfinite(s.vertices).all()
            assert s.faces.min() >= 0 and s.faces.max() < len(s.vertices)
            assert s.texture in w.textures and s.texture in w.texture_tile_metres
            # no degenerate triangles (they waste BVH nodes and break shading normals)
            tri = s.vertices[s.faces]
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            assert area.min() > 1e-8, (preset, s.name)
            total += len(s.faces)
        assert total == w.triangle_count < 300_000, preset
        assert len(w.static_mesh().faces) == sum(len(s.faces) for s in w.static)
        for key, tex in w.textures.items():
            assert tex.dtype == np.float32 and tex.ndim == 3 and tex.shape[2] == 3
            assert 0.0 <= tex.min() and tex.max() <= 1.0, key
        assert abs(np.linalg.norm(w.sun_direction) - 1) < 1e-12 and w.sun_direction[2] > 0.3
        assert {m.object_id for m in w.moving} == set(range(1, len(w.moving) + 1))
        json.dumps(w.stats)  # meta.json must be able to hold it
        # surfaces_at: static identity/0, moving with their path pose and id
        entries = w.surfaces_at(2.0)
        assert len(entries) == len(w.all_surfaces())
        for s, T, oid in entries:
            assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
            assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
        assert all(oid == 0 and np.array_equal(T, np.eye(4)) for _, T, oid in entries[: len(w.static)])


def test_surface_rejects_bad_arrays():
    v = np.zeros((3, 3))
    with pytest.raises(ValueError, match="faces index"):
        Surface("bad", v, np.array([[0, 1, 3]]), np.zeros((3, 2)), "t")
    with pytest.raises(ValueError, match="uv must be"):
        Surface("bad", v, np.array([[0, 1, 2]]), np.zeros((2, 2)), "t")
    with pytest.raises(ValueError, match="finite"):
        Surface("bad", v, np.array([[0, 1, 2]]), np.full((3, 2), np.nan), "t")


def test_determinism():
    a = build_world("residential", 7, duration_s=6.0)
    b = build_world("residential", 7, duration_s=6.0)
    c = build_world("residential", 8, duration_s=25.0)
    assert [s.name for s in a.static] == [s.name for s in b.static]
    for sa, sb in zip(a.all_surfaces(), b.all_surfaces()):
        assert np.array_equal(sa.vertices, sb.vertices) and np.array_equal(sa.faces, sb.faces)
        assert np.array_equal(sa.uv, sb.uv) and sa.texture == sb.texture
    assert all(np.array_equal(a.textures[k], b.textures[k]) for k in a.textures)
    t = np.linspace(0, 6, 13)
    assert all(np.array_equal(ma.T_world_object(t), mb.T_world_object(t)) for ma, mb in zip(a.moving, b.moving))
    assert np.array_equal(a.sun_direction, b.sun_direction)
    # another seed: different layout and textures (the street geometry is the preset's)
    va = np.concatenate([s.vertices for s in a.static if s.category == "building"])
    vc = np.concatenate([s.vertices for s in c.static if s.category == "building"])
    assert va.shape != vc.shape or not np.allclose(va, vc)
    assert not np.array_equal(a.textures["asphalt"], c.textures["asphalt"])
    # a longer duration extends the road to 80 m beyond the ego's last pose; the plan is the preset's
    ys = [np.concatenate([s.vertices for s in w.static if s.texture == "asphalt"])[:, 1].min() for w in (a, c)]
    assert ys[1] < ys[0] and ys[1] <= c.ego.T_world_vehicle(25.0)[1, 3] - 80.0
    assert math.isclose(a.stats["ego_events"]["turn_end_s"], c.stats["ego_events"]["turn_end_s"])


# build_world("city", 3) recorded on main at 3ea1056, before synth/scene.py was split into
# presets / meshes / props / streets / analytic: the split must not change a single draw.
# Structure (names, textures, categories, vertex counts, faces) is hashed exactly; floats are
# compared through moments (sum, index-weighted sum, sum of squares) at 1e-9 relative, which
# any moved vertex or changed draw breaks but last-bit BLAS/SIMD differences between CPUs do not.
CITY3_STRUCTURE_SHA256 = "86eef866126e82fccfb7b8b9c4f7c83c7ab39795037bac6f1194e2384f9369f2"
CITY3_MOMENTS = {
    "vertices": [4017312.593783085, -1878185.477330338, 854106.0394247194, 1897252.8634966332, -1035683.8149941331, 227737.81562012187, 369712293.3804031, 224908086.2536052, 12746166.307176683],
    "uv": [223104.4690367237, 207840.39988953772, 65819.30937393387, 50461.31153142171, 10006469.27535706, 2119017.5501438514],
    "textures": [618850.8092046268, 609606.4308169931, 516737.5713076098, 329145.8976610426, 320866.3530753497, 284888.82942638104, 21237766810.87808, 21071473551.642754, 16557606672.669363],
    "moving": [-73.56175435586549, 7566.033338144247, -14.427219788424907, -2378.3903132156843, 0.0, -39.985193509743965, 4037.9926079226034, -0.8620899953908758, -1872.4020280394507, 0.0, 134.53075794607417, 451964.80398391414, 96.46924205392581, 335130.8981613437, 0.0],
    "ego": [17.310107491275662, 386.5045415204974, -5.147384979939385, -137.49065823198927, 0.0, 7.587186159317503, 253.2064561460766, -4.598438271682706, -86.3541932499455, 0.0, 16.580894142017275, 8685.548720812125, 4.419105857982727, 1129.352632568199, 0.0],
    "sun": [-0.21387713411189782, 0.8620219022910172, 0.45953760615934086],
}


def _moments(a: np.ndarray) -> np.ndarray:
    """[sum, index-weighted sum, sum of squares] per column of a [N, K] float64 array."""
    a = np.asarray(a, np.float64).reshape(len(a), -1)
    w = np.arange(1, len(a) + 1, dtype=np.float64)[:, None] / len(a)
    return np.concatenate([a.sum(0), (w * a).sum(0), (a * a).sum(0)])


def _world_fingerprint(world: World) -> tuple[str, dict[str, list[float]]]:
    h = hashlib.sha256()
    surfaces = world.all_surfaces()
    for s in surfaces:
        h.update(f"{s.name}|{s.texture}|{s.category}|{s.vertices.shape}|".encode())
        h.update(s.faces.astype("<i8").tobytes())
    for m in world.moving:
        h.update(f"{m.object_id}|{m.kind}|{len(m.surfaces)}".encode())
    h.update(json.dumps(sorted(world.textures)).encode())
    t = np.linspace(0.0, world.duration_s, 21)
    cols = [0, 3, 4, 7, 11]  # cos(heading), x, sin(heading), y, z of each pose
    return h.hexdigest(), {
        "vertices": _moments(np.concatenate([s.vertices for s in surfaces])).tolist(),
        "uv": _moments(np.concatenate([s.uv for s in surfaces])).tolist(),
        "textures": _moments(np.stack([world.textures[k].reshape(-1, 3).astype(np.float64).sum(0)
                                       for k in sorted(world.textures)])).tolist(),
        "moving": _moments(np.concatenate([m.T_world_object(t).reshape(-1, 16) for m in world.moving])[:, cols]).tolist(),
        "ego": _moments(world.ego.T_world_vehicle(t).reshape(-1, 16)[:, cols]).tolist(),
        "sun": world.sun_direction.tolist(),
    }


def test_world_matches_the_recording_from_before_the_split():
    structure, moments = _world_fingerprint(build_world("city", 3))
    assert structure == CITY3_STRUCTURE_SHA256
    for key, expected in CITY3_MOMENTS.items():
        np.testing.assert_allclose(moments[key], expected, rtol=1e-9, atol=1e-9, err_msg=key)


# ----------------------------------------------------------------------------- presets differ

def _preset_file(name: str) -> dict:
    with open(SCENES_DIR / f"{name}.toml", "rb") as f:
        return tomllib.load(f)


def test_presets_differ_as_specified(worlds):
    measured = {}
    for preset, w in worlds.items():
        st = _preset_file(preset)["street"]
        half = st["lanes_per_direction"] * st["lane_width_m"] + st["parking_lane_m"]
        xj = w.stats["junction_xy"][0]
        # street width from the asphalt geometry of the ego's approach arm
        road = np.concatenate([s.vertices for s in w.static if s.texture == "asphalt"])
        arm = road[road[:, 0] < xj - 40.0]
        assert np.isclose(arm[:, 1].max() - arm[:, 1].min(), 2 * half), preset
        # facade distance from the curb = sidewalk + setback (window sills stand 8 cm proud)
        walls = np.concatenate([s.vertices for s in w.static if s.category == "building"])
        south = walls[(walls[:, 1] < 0) & (walls[:, 0] < xj - 30.0)]
        b = _preset_file(preset)["buildings"]
        assert np.isclose(-south[:, 1].max() - half, st["sidewalk_m"] + b["setback_m"] - 0.08, atol=1e-6), preset
        heights = np.array(w.stats["building_heights"])
        assert heights.min() >= b["height_m"][0] and heights.max() <= b["height_m"][1]
        roof_z = walls[:, 2].max() - st["curb_height_m"]
        assert heights.max() <= roof_z <= heights.max() + 4.0
        crowns = sum(len(s.faces) for s in w.static if s.texture.startswith("foliage")) // 320
        assert crowns == w.stats["trees"], preset
        hedges = [s for s in w.static if s.texture == "hedge"]
        measured[preset] = dict(
            height=heights.mean(), width=2 * half, lanes=st["lanes_per_direction"], crowns=crowns,
            hedge_tris=sum(len(s.faces) for s in hedges), setback=b["setback_m"],
            parked=w.stats["parked_cars"], moving=len(w.moving),
            windows=sum(len(s.faces) for s in w.static if s.texture == "window"),
        )
    city, res, sub = measured["city"], measured["residential"], measured["suburban"]
    assert city["height"] > res["height"] > sub["height"]
    assert city["width"] > res["width"] > sub["width"] and city["lanes"] > res["lanes"]
    assert city["setback"] < res["setback"] < sub["setback"]
    assert city["windows"] > res["windows"] > sub["windows"]
    assert res["crowns"] > city["crowns"] and sub["crowns"] > 0
    assert city["hedge_tris"] == 0 < res["hedge_tris"] and sub["hedge_tris"] > 0
    assert city["parked"] > res["parked"] > sub["parked"] > 0
    assert city["moving"] > res["moving"] > sub["moving"] >= 2


# ----------------------------------------------------------------------------- clearance

def test_ego_path_is_clear_of_static_geometry(worlds):
    for preset, w in worlds.items():
        tris, lo, hi = _all_static_tris(w)
        poses = w.ego.T_world_vehicle(_times(w, 0.1))
        assert _static_hits(w, poses, EGO_BOX_MIN, EGO_BOX_MAX, tris, lo, hi) == 0, preset
        # the check has teeth: the same box one lane further right hits parked cars or the curb
        shifted = poses @ np.array([[1, 0, 0, 0], [0, 1, 0, -3.0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        assert _static_hits(w, shifted, EGO_BOX_MIN, EGO_BOX_MAX, tris, lo, hi) > 0, preset


def test_ego_box_reference_camera_inside(front_extrinsic):
    """The clearance box holds the ego's front camera (WoodScape extrinsic) with 1.5 m ahead of it."""
    cam = front_extrinsic[:3, 3]
    assert np.all(cam > EGO_BOX_MIN) and np.all(cam < EGO_BOX_MAX)
    assert EGO_BOX_MAX[0] - cam[0] >= 1.5 - 1e-9


def test_traffic_does_not_collide(worlds):
    for preset, w in worlds.items():
        t = _times(w, 0.1)
        ego = w.ego.T_world_vehicle(t)
        tris, tlo, thi = _all_static_tris(w)
        boxes = {}
        for obj in w.moving:
            lo, hi = _object_box(obj)
            poses = obj.T_world_object(t)
            boxes[obj.object_id] = (poses, lo, hi)
            # against the ego volume (footprints in the ego frame)
            assert not _footprints_overlap(poses, lo, hi, ego, EGO_BOX_MIN, EGO_BOX_MAX).any(), (preset, obj.object_id)
            # against static geometry: cars drive on the road, clear of parked cars, curbs, poles
            car_lo = np.array([lo[0], lo[1], 0.05])
            assert _static_hits(w, poses[::3], car_lo, hi, tris, tlo, thi) == 0, (preset, obj.object_id)
        ids = sorted(boxes)
        for i in ids:
            for j in ids:
                if j > i:
                    overlap = _footprints_overlap(*boxes[j], *boxes[i])
                    assert not overlap.any(), (preset, i, j, t[overlap][:3])


def _footprints_overlap(P_a, lo_a, hi_a, P_b, lo_b, hi_b) -> np.ndarray:
    """Footprint rectangles of boxes a ([lo,hi] in frames P_a [N,4,4]) and b, per time -> bool [N]
    (separating-axis theorem in 2-D, expressed in the frames of b)."""
    corners = np.array([[lo_a[0], lo_a[1]], [hi_a[0], lo_a[1]], [hi_a[0], hi_a[1]], [lo_a[0], hi_a[1]]])
    world = np.einsum("nij,kj->nki", P_a[:, :2, :2], corners) + P_a[:, None, :2, 3]
    local = np.einsum("nji,nkj->nki", P_b[:, :2, :2], world - P_b[:, None, :2, 3])   # [N,4,2] in b
    box = np.array([[lo_b[0], lo_b[1]], [hi_b[0], lo_b[1]], [hi_b[0], hi_b[1]], [lo_b[0], hi_b[1]]])
    separated = np.zeros(len(P_a), dtype=bool)
    edge_axes = [local[:, 1] - local[:, 0], local[:, 3] - local[:, 0]]
    for axis in [np.broadcast_to([1.0, 0.0], (len(P_a), 2)), np.broadcast_to([0.0, 1.0], (len(P_a), 2))] + edge_axes:
        p = np.einsum("nki,ni->nk", local, axis)
        q = np.einsum("ki,ni->nk", box, axis)
        separated |= (p.max(1) < q.min(1)) | (q.max(1) < p.min(1))
    return ~separated


def test_footprints_overlap_reference():
    P = np.repeat(np.eye(4)[None], 3, axis=0)
    Q = P.copy()
    Q[:, 0, 3] = [1.0, 5.0, 3.2]
    Q[2, :2, :2] = [[np.cos(0.6), -np.sin(0.6)], [np.sin(0.6), np.cos(0.6)]]
    lo, hi = np.array([-2.0, -1.0, 0.0]), np.array([2.0, 1.0, 1.5])
    # overlapping, separated along x, rotated so that only an edge axis of the rotated box separates
    Q[2, 1, 3] = 2.9
    assert _footprints_overlap(Q, lo, hi, P, lo, hi).tolist() == [True, False, False]
    Q[2, 1, 3] = 1.5
    assert _footprints_overlap(Q, lo, hi, P, lo, hi)[2]


def test_world_covers_the_path(worlds):
    """Asphalt under the ego everywhere along the path and 80 m ahead of its last pose."""
    for preset, w in worlds.items():
        road = [s for s in w.static if s.category == "road" and s.texture == "asphalt"]
        tris = np.concatenate([s.vertices[s.faces][:, :, :2] for s in road])
        cover = w.stats["ego_events"]["cover_s"]
        T = w.ego.T_world_vehicle(np.append(_times(w, 0.5), cover))
        last = T[-1]
        ahead = last[:3, 3] + np.outer(np.arange(0.0, 81.0, 10.0), last[:3, 0])
        points = np.concatenate([T[:, :2, 3], ahead[:, :2]])
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]

        def cross(o, p, q):
            return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (p[..., 1] - o[..., 1]) * (q[..., 0] - o[..., 0])

        P = points[:, None, :]
        d1, d2, d3 = cross(a, b, P), cross(b, c, P), cross(c, a, P)
        inside = ((d1 >= 0) & (d2 >= 0) & (d3 >= 0)) | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0))
        assert inside.any(axis=1).all(), preset


# ----------------------------------------------------------------------------- ego motion

def test_ego_speed_profile_and_motion(worlds):
    for preset, w in worlds.items():
        e = w.ego
        t = np.arange(0.0, 10.0 + 1e-9, 0.1)   # the default 10 s sequence at 10 fps
        v = e.speed_mps(t)
        assert (v < 2 * KMH).sum() >= 5, preset                 # stopped for >= 5 frames
        assert v.max() > 20 * KMH and v[0] > 20 * KMH, preset    # and moving sections
        T = e.T_world_vehicle(t)
        assert np.allclose(T[:, 2, 3], 0.0) and np.allclose(T[:, :3, 2], [0, 0, 1])
        heading = _heading(T)
        assert np.degrees(heading[0] - heading[-1]) > 80.0, preset   # the right turn is inside 10 s
        # finite differences of the poses vs speed_mps (translation of the vehicle origin)
        h = 1e-3
        tt = np.arange(0.05, w.stats["ego_events"]["cover_s"], 0.05)
        fd = np.linalg.norm(e.T_world_vehicle(tt + h)[:, :3, 3] - e.T_world_vehicle(tt - h)[:, :3, 3], axis=1) / (2 * h)
        speed = e.speed_mps(tt)
        assert np.all(np.abs(fd - speed) <= 0.005 * speed + 1e-3), preset
        # the motion is along the vehicle x axis (no side slip of the rear axle)
        d = e.T_world_vehicle(tt + h)[:, :3, 3] - e.T_world_vehicle(tt - h)[:, :3, 3]
        lateral = np.einsum("ni,ni->n", d, e.T_world_vehicle(tt)[:, :3, 1]) / (2 * h)
        assert np.abs(lateral).max() < 0.01
        # yaw rate vs the finite-difference heading rate
        fd_yaw = np.degrees(_heading(e.T_world_vehicle(tt + h)) - _heading(e.T_world_vehicle(tt - h))) / (2 * h)
        assert np.allclose(e.yaw_rate_dps(tt), fd_yaw, atol=0.05, rtol=0.01), preset
        assert e.yaw_rate_dps(tt).min() < -20.0     # right turn: negative yaw rate
        # integrated speed equals the arc length travelled (polyline of the poses on a fine grid)
        tg = np.linspace(0.0, 10.0, 20001)
        path = e.T_world_vehicle(tg)[:, :2, 3]
        travelled = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
        integral = np.trapezoid(e.speed_mps(tg), tg)
        assert abs(travelled - integral) <= 0.005 * integral, preset
        # comfort: accelerations and lateral acceleration stay physical
        a_long = np.gradient(v, t)
        assert np.abs(a_long).max() < 6.0
        a_lat = np.abs(np.radians(e.yaw_rate_dps(tt)) * speed)
        assert a_lat.max() < 4.0, preset


def test_camera_pose(worlds, front_extrinsic):
    e = worlds["city"].ego
    T_wc = e.T_world_camera(2.0, front_extrinsic)
    assert np.allclose(T_wc, e.T_world_vehicle(2.0) @ front_extrinsic)
    assert abs(T_wc[2, 3] - 0.66017) < 1e-9          # camera 0.66 m above the ground
    many = e.T_world_camera(np.array([1.0, 2.0]), front_extrinsic)
    assert many.shape == (2, 4, 4) and np.allclose(many[1], T_wc)


def test_a_car_moves_with_the_ego(worlds):
    """At least one car keeps the ego's speed and direction (static in the image): automasking."""
    for preset, w in worlds.items():
        t = np.arange(0.1, 10.0, 0.1)
        h = 1e-3
        ego_v = w.ego.speed_mps(t)
        moving = ego_v > 1.0
        ego_dir = w.ego.T_world_vehicle(t)[:, :3, 0]
        found = False
        for obj in w.moving:
            d = obj.T_world_object(t + h)[:, :3, 3] - obj.T_world_object(t - h)[:, :3, 3]
            v = np.linalg.norm(d, axis=1) / (2 * h)
            same_speed = np.abs(v - ego_v) <= 0.01 * ego_v + 1e-3
            direction = np.einsum("ni,ni->n", d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12), ego_dir)
            # same speed at all times; heading aligned on the straight sections (before the turn)
            straight = t < w.stats["ego_events"]["brake_start_s"]
            if same_speed.all() and (direction[moving & straight] > 0.999).all():
                found = True
        assert found, preset
        kinds = {m.surfaces[0].name.split("_")[1].split("/")[0] for m in w.moving}
        assert {"lead", "oncoming"} <= kinds, preset


# ----------------------------------------------------------------------------- trajectories

def test_centreline_arc_and_offset():
    R, theta = 12.0, 1.2
    c = Centreline((0.0, 0.0), 0.0, [(5.0, 0.0, 0.0), (R * theta, 1 / R, 1 / R)])
    x, y, h, k = c.evaluate(np.linspace(5.0 + 1e-9, 5.0 + R * theta, 50))
    centre = np.array([5.0, R])
    assert np.allclose(np.hypot(x - centre[0], y - centre[1]), R, atol=1e-5)
    assert np.isclose(h[-1], theta) and np.allclose(k, 1 / R)
    inner = c.offset(2.0)   # 2 m to the left = towards the centre of this left turn
    assert np.isclose(inner.length, 5.0 + (R - 2.0) * theta, rtol=1e-5)
    xi, yi, _, ki = inner.evaluate(inner.length)
    assert np.isclose(np.hypot(xi[0] - centre[0], yi[0] - centre[1]), R - 2.0, atol=1e-5)
    assert np.isclose(ki[0], 1 / (R - 2.0))
    # straight extrapolation beyond the end
    xe, ye, he, _ = c.evaluate(c.length + 3.0)
    assert np.isclose(xe[0], x[-1] + 3 * np.cos(theta)) and np.isclose(ye[0], y[-1] + 3 * np.sin(theta))


def test_speed_profile_closed_form_integral():
    p = SpeedProfile(8.0, [SpeedPhase(1.0, 8.0), SpeedPhase(2.5, 0.0), SpeedPhase(1.0, 0.0),
                           SpeedPhase(2.0, 5.0), SpeedPhase(3.0, 12.0)])
    for t in (0.5, 2.2, 4.0, 6.3, 9.5, 12.0):
        ref, _ = quad(lambda s: float(p.speed(s)), 0.0, t, limit=200, points=list(p.t_start))
        assert np.isclose(p.distance(t), ref, rtol=1e-9, atol=1e-9)
    tt = np.linspace(0.01, 11, 300)
    fd = (p.speed(tt + 1e-6) - p.speed(tt - 1e-6)) / 2e-6
    assert np.allclose(p.acceleration(tt), fd, atol=1e-4)
    assert np.isclose(p.speed(3.5), 0.0) and p.distance(-1.0) == -8.0
    follower = PathFollower(Centreline((0, 0), 0.0, [(100.0, 0.0, 0.0)]), p, s0=2.0)
    assert np.isclose(follower.T_world_object(2.2)[0, 3], 2.0 + p.distance(2.2))


# ----------------------------------------------------------------------------- textures

@pytest.fixture(scope="module")
def textures() -> dict[str, np.ndarray]:
    return make_textures(np.random.default_rng(5))[0]


def _wrap_ratio(img: np.ndarray, axis: int) -> float:
    """Mean |difference| across the tile border / mean |difference| between interior neighbours."""
    interior = np.abs(np.diff(img, axis=axis)).mean()
    first, last = np.take(img, 0, axis=axis), np.take(img, -1, axis=axis)
    return float(np.abs(first - last).mean() / max(interior, 1e-12))


def test_textures_tileable(textures):
    for key, tex in textures.items():
        assert _wrap_ratio(tex, 1) < 2.5 and _wrap_ratio(tex, 0) < 2.5, key
    # the measure detects a seam: the same texture cut at 3/4 of its width is not tileable
    cut = textures["asphalt"][:, : 3 * textures["asphalt"].shape[1] // 4 + 7]
    assert _wrap_ratio(cut, 1) > 2.5


def _spectral_fractions(img: np.ndarray, cutoff: float) -> tuple[float, float]:
    """(energy above `cutoff` cycles per tile, energy in [cutoff/4, cutoff)) / total AC energy."""
    n = img.shape[0]
    F = np.abs(np.fft.fft2(img - img.mean(axis=(0, 1)), axes=(0, 1))) ** 2
    F = F.sum(axis=-1)
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(n, 1 / n), np.fft.fftfreq(n, 1 / n)))
    total = F.sum()
    return float(F[f >= cutoff].sum() / total), float(F[(f >= cutoff / 4) & (f < cutoff)].sum() / total)


def test_textures_band_limited_and_textured(textures):
    for key, tex in textures.items():
        spec = CATALOGUE[key][0]
        assert tex.shape == (spec.size_px, spec.size_px, 3)
        cutoff = spec.cutoff_cycles
        assert spec.tile_m / cutoff >= MIN_WAVELENGTH_M - 1e-12 and cutoff <= spec.size_px / 4
        above, band = _spectral_fractions(tex.astype(np.float64), cutoff)
        assert above < 1e-6, key
        if key in ("asphalt", "sidewalk", "concrete", "grass", "brick_red", "plaster_white", "foliage", "bark"):
            # photometric texture at the finest scales kept (4-16 cm), not only smooth shading
            assert band > 0.05, key
            assert tex.mean(axis=-1).std() > 0.015, key
    # the measure detects aliasing-prone content: white noise has ~90 % of its energy above n/4
    white = np.random.default_rng(0).random((128, 128, 3))
    assert _spectral_fractions(white, 32.0)[0] > 0.5


def test_textures_deterministic_and_scale():
    a, tiles = make_textures(np.random.default_rng(3), ["asphalt", "brick_red"])
    b, _ = make_textures(np.random.default_rng(3), ["brick_red", "asphalt"])
    c, _ = make_textures(np.random.default_rng(4), ["asphalt"])
    assert np.array_equal(a["asphalt"], b["asphalt"]) and np.array_equal(a["brick_red"], b["brick_red"])
    assert not np.array_equal(a["asphalt"], c["asphalt"])
    # texel size between 4 and 16 mm for the large surfaces
    for key in ("asphalt", "sidewalk", "brick_red", "grass"):
        texel = tiles.get(key, CATALOGUE[key][0].tile_m) / CATALOGUE[key][0].size_px
        assert 0.004 <= texel <= 0.016


# ----------------------------------------------------------------------------- presets: errors

def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


def _preset_error(preset) -> str:
    with pytest.raises(ConfigError) as err:
        load_preset(preset)
    return str(err.value)


def test_bad_preset_errors_name_file_and_field(tmp_path):
    """Each kind of mistake gives the one-line form ``FILE: section.field: what (got VALUE)``."""
    assert _preset_error("nowhere") == (f"{SCENES_DIR / 'nowhere.toml'}: unknown preset \"nowhere\" (known: city, "
                                        "residential, suburban; or pass a path to a .toml file)")
    path = _write(tmp_path, 'extends = "city"\n[street]\nlane_width_m = "wide"\n')
    with pytest.raises(ConfigError) as err:
        build_world(path, 0)
    assert str(err.value) == f'{path}: street.lane_width_m: must be a number in [2.5, 4.5] (got "wide")'
    cases = {
        "[traffic]\noncoming_carz = 3": "traffic.oncoming_carz: unknown key (known: parked_occupancy, "
                                        "driveway_parking, oncoming_cars, cross_cars, speed_kmh)",
        "[buildings]\nheight_m = [30.0, 10.0]":
            "buildings.height_m: must be [min, max] with 2.5 <= min <= max <= 120 (got [30.0, 10.0])",
        "[street]\nlanes_per_direction = 2.0": "street.lanes_per_direction: must be an integer in [1, 3] (got 2.0)",
        "[street]\nlanes_per_direction = 4": "street.lanes_per_direction: must be an integer in [1, 3] (got 4)",
        '[buildings]\nroof = "dome"': 'buildings.roof: must be one of "flat", "pitched" (got "dome")',
        "[buildings]\nshopfronts = 1": "buildings.shopfronts: must be true or false (got 1)",
        "[ego]\nlead_gap_m = 5.0": "ego.lead_gap_m: must be 0 (no lead car) or >= 10 (got 5.0)",
        "[street]\ncorner_radius_m = 3.0":
            "street.corner_radius_m: must be at least street.sidewalk_m + 0.5 = 4.5 (got 3.0)",
        "street = 1": "street: must be a table (got 1)",
    }
    for body, message in cases.items():
        path = _write(tmp_path, f'extends = "city"\n{body}\n')
        assert _preset_error(path) == f"{path}: {message}"
    cfg = _preset_file("suburban")
    del cfg["ego"]["brake_s"]
    assert _preset_error(cfg) == "<preset dict>: ego.brake_s: missing"
    path = _write(tmp_path, "[street\n")
    assert _preset_error(path).startswith(f"{path}: not valid TOML (")


def test_preset_path_and_extends(tmp_path):
    path = _write(tmp_path, 'extends = "suburban"\n[street]\nlanes_per_direction = 2\n')
    cfg, name = load_preset(path)
    assert name == "bad" and cfg["street"]["lanes_per_direction"] == 2
    assert cfg["buildings"] == load_preset("suburban")[0]["buildings"]
    same, _ = load_preset(SCENES_DIR / "suburban.toml")
    assert same == load_preset("suburban")[0]


# ----------------------------------------------------------------------------- analytic worlds

def test_analytic_worlds():
    w = analytic_world("plane", point=(10.0, 1.0, 2.0), normal=(-2.0, 0.0, 0.0), size_m=20.0)
    (plane,) = w.static
    assert np.allclose(plane.vertices[:, 0], 10.0)
    assert np.allclose(plane.vertices[:, 1:].min(0), [-9.0, -8.0]) and np.allclose(plane.vertices[:, 1:].max(0), [11.0, 12.0])
    n = np.cross(plane.vertices[1] - plane.vertices[0], plane.vertices[2] - plane.vertices[0])
    assert np.allclose(n / np.linalg.norm(n), [-1.0, 0.0, 0.0])   # front faces the ego
    assert np.isclose(np.ptp(plane.uv, axis=0), 20.0 / w.texture_tile_metres["checker"]).all()
    assert np.array_equal(w.ego.T_world_vehicle(3.0), np.eye(4)) and w.ego.speed_mps(1.0) == 0.0

    s = analytic_world("sphere", centre=(8.0, 1.0, 1.5), radius_m=1.5).static[0]
    r = np.linalg.norm(s.vertices - [8.0, 1.0, 1.5], axis=1)
    assert np.allclose(r, 1.5, atol=1e-12)
    tri = s.vertices[s.faces]
    centroid_r = np.linalg.norm(tri.mean(1) - [8.0, 1.0, 1.5], axis=1)
    err = analytic_world("sphere", radius_m=1.5).stats["max_radial_error_m"]
    assert 0 < 1.5 - centroid_r.min() <= err + 1e-12 and err < 1e-3

    pts = np.array([[5.0, 0.0, 1.0], [7.0, -2.0, 0.5]])
    m = analytic_world("markers", points=pts, marker_size_m=0.2)
    assert [x.name for x in m.static] == ["marker/000", "marker/001"]
    for p, surface in zip(pts, m.static):
        assert np.allclose(surface.vertices.min(0), p - 0.1) and np.allclose(surface.vertices.max(0), p + 0.1)
    mm = analytic_world("markers", points=pts, marker_shape="sphere", markers_moving=True)
    for (surface, T, oid), p in zip(mm.surfaces_at(0.7), pts):
        assert oid >= 1 and np.allclose(T[:3, 3], p)
        assert np.allclose(np.linalg.norm(surface.vertices, axis=1), 0.15)
    # given ego poses: interpolated, with finite-difference speed
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 0, 3] = [0.0, 1.0, 3.0]
    e = analytic_world("plane", ego_poses=(np.array([0.0, 0.5, 1.0]), poses)).ego
    assert np.isclose(e.T_world_vehicle(0.75)[0, 3], 2.0)
    assert np.isclose(e.speed_mps(0.25), 2.0) and np.isclose(e.speed_mps(0.75), 4.0)
    with pytest.raises(ValueError, match="kind"):
        analytic_world("torus")


def test_no_coplanar_overlaps_on_the_ground(worlds):
    """No point of the road, sidewalk or lot levels is covered twice (z-fighting), except by
    markings of one texture; markings lie on asphalt, 3 mm above it."""
    w = worlds["city"]
    xj = w.stats["junction_xy"][0]
    gx, gy = np.meshgrid(np.arange(xj - 40.0, xj + 40.0, 0.47), np.arange(-40.0, 40.0, 0.47))
    points = np.stack([gx.ravel(), gy.ravel()], -1)
    levels: dict[float, list[tuple[str, np.ndarray]]] = {}
    for s in w.static:
        tri = s.vertices[s.faces]
        flat = np.ptp(tri[:, :, 2], axis=1) < 1e-9
        for z in np.unique(np.round(tri[flat, 0, 2], 4)):
            if z < 0.2:
                levels.setdefault(float(z), []).append((s.texture, tri[flat & (np.round(tri[:, 0, 2], 4) == z)][:, :, :2]))

    def coverage(tris: np.ndarray) -> np.ndarray:
        count = np.zeros(len(points), dtype=np.int64)
        for chunk in np.array_split(tris, max(1, len(tris) // 64)):
            a, b, c = (chunk[:, i][None] for i in range(3))
            p = points[:, None]

            def cr(o, q, r):
                return (q[..., 0] - o[..., 0]) * (r[..., 1] - o[..., 1]) - (q[..., 1] - o[..., 1]) * (r[..., 0] - o[..., 0])

            d1, d2, d3 = cr(a, b, p), cr(b, c, p), cr(c, a, p)
            eps = 1e-9
            inside = ((d1 > eps) & (d2 > eps) & (d3 > eps)) | ((d1 < -eps) & (d2 < -eps) & (d3 < -eps))
            count += inside.sum(1)
        return count

    assert {0.0, 0.003, 0.14} <= set(levels), sorted(levels)
    for z, groups in levels.items():
        if np.isclose(z, 0.003):
            assert {t for t, _ in groups} == {"marking"}
            marked = coverage(np.concatenate([g for _, g in groups])) > 0
            road = coverage(np.concatenate([g for t, g in levels[0.0]]))
            assert np.all(road[marked] == 1)   # every marking lies on the asphalt
            continue
        counts = coverage(np.concatenate([g for _, g in groups]))
        assert counts.max() == 1, (z, int((counts > 1).sum()))
    # the check has teeth: the asphalt level plus a copy of itself overlaps
    doubled = np.concatenate([np.concatenate([g for _, g in levels[0.0]])] * 2)
    assert coverage(doubled).max() == 2
