"""Rendered-oracle tests of synth.render: every check is against an independent
reference computed here in float64 numpy (closed-form ray-plane / ray-sphere /
ray-box intersections, the camera's projection, a bilinear texture lookup)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fdn.geometry.camera import FisheyeCamera
from synth.render import (AnalyticSphere, Renderer, SensorEffects, denoise_demodulated, srgb_decode, srgb_encode,
                          tonemap)
from synth.sequence import default_calibration_path
from synth.trajectory import Centreline, EgoTrajectory, PathFollower, SpeedProfile
from synth.world import MovingObject, Surface, World

SUN = np.array([0.35, -0.45, 0.82])


@pytest.fixture(scope="module")
def front() -> FisheyeCamera:
    return FisheyeCamera.from_woodscape(default_calibration_path())


@pytest.fixture(scope="module", params=["radial_poly", "kannala_brandt", "unified", "eucm", "double_sphere"])
def any_camera(request, front):
    """Every camera model the renderer must image exactly: WoodScape's polynomial and the central models."""
    from fdn.geometry.central import DoubleSphereCamera, ExtendedUnifiedCamera, UnifiedCamera, fit_kannala_brandt, on_image_of

    if request.param == "radial_poly":
        return front
    if request.param == "kannala_brandt":
        return fit_kannala_brandt(front)[0]
    kind, params, corner = {"unified": (UnifiedCamera, {"xi": 0.9}, 100.0),
                            "eucm": (ExtendedUnifiedCamera, (0.6, 1.1), 100.0),
                            "double_sphere": (DoubleSphereCamera, (-0.1, 0.55), 100.0)}[request.param]  # fmt: skip
    return on_image_of(kind, params, front, corner)


def _texture(seed: int = 0, n: int = 64) -> np.ndarray:
    """Smooth random tileable sRGB texture in [0.1, 0.9] (low-pass in Fourier space: periodic)."""
    rng = np.random.default_rng(seed)
    f = np.fft.fft2(rng.normal(size=(n, n, 3)), axes=(0, 1))
    k = np.fft.fftfreq(n)
    f *= np.exp(-(k[:, None, None] ** 2 + k[None, :, None] ** 2) / (2 * 0.06**2))
    t = np.fft.ifft2(f, axes=(0, 1)).real
    t = (t - t.min()) / (t.max() - t.min())
    return (0.1 + 0.8 * t).astype(np.float32)


def _quad(name: str, p0, e1, e2, tile: float, texture: str = "tex", category: str = "building") -> Surface:
    """Parallelogram p0 + a e1 + b e2, a, b in [0, 1]; uv = (a |e1|, b |e2|) / tile."""
    p0, e1, e2 = (np.asarray(x, dtype=np.float64) for x in (p0, e1, e2))
    V = np.stack([p0, p0 + e1, p0 + e1 + e2, p0 + e2])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64) * [np.linalg.norm(e1), np.linalg.norm(e2)] / tile
    return Surface(name, V, np.array([[0, 1, 2], [0, 2, 3]]), uv, texture, category)


def _world(static, moving=(), textures=None, speed=0.0) -> World:
    ego = EgoTrajectory(Centreline((0.0, 0.0), 0.0, [(400.0, 0.0, 0.0)]), SpeedProfile(speed, []))
    textures = textures or {"tex": _texture(0), "grey": np.full((4, 4, 3), 0.66, np.float32)}
    return World(list(static), list(moving), textures, {k: 1.0 for k in textures}, ego, SUN, "test", 0)


def _parallelogram_hit(o, d, p0, e1, e2):
    """Closed-form ray-parallelogram: t [N] (inf where missed), (a, b) [N, 2]."""
    n = np.cross(e1, e2)
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((p0 - o) @ n) / denom
    X = o + t[:, None] * d
    # dual basis of (e1, e2) in the plane
    G = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])
    ab = np.linalg.solve(G, np.stack([(X - p0) @ e1, (X - p0) @ e2]))
    a, b = ab
    inside = (t > 0) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & np.isfinite(t)
    margin = np.minimum.reduce([a, 1 - a, b, 1 - b])
    return np.where(inside, t, np.inf), np.stack([a, b], -1), margin


def _sphere_hit(o, d, c, r):
    oc = o - c
    A = np.einsum("ij,ij->i", d, d)
    B = d @ oc
    C = oc @ oc - r * r
    disc = B * B - A * C
    with np.errstate(invalid="ignore"):
        t = (-B - np.sqrt(disc)) / A
    return np.where((disc > 0) & (t > 0), t, np.inf)


def _rays(renderer: Renderer, time_s: float = 0.0):
    o, d, valid = renderer.world_rays(time_s)
    return o, d.reshape(-1, 3).astype(np.float64), valid.reshape(-1)


def test_plane_distance_closed_form(any_camera):
    """Ground and a tilted wall: distance == closed-form ray-plane t (rel <= 1e-5); sky == 0 (every camera model)."""
    cam = any_camera.resized(160, 120)
    ground = (np.array([-300.0, -300.0, 0.0]), np.array([600.0, 0, 0]), np.array([0, 600.0, 0]))
    wall = (np.array([18.0, -20.0, -1.0]), np.array([-6.0, 40.0, 0.0]), np.array([3.0, 1.0, 9.0]))
    world = _world([_quad("ground", *ground, 4.0, category="road"), _quad("wall", *wall, 3.0)])
    r = Renderer(world, cam, shading="albedo")
    f = r.frame(0.0, 0)
    o, d, valid = _rays(r)
    t_g, _, m_g = _parallelogram_hit(o, d, *ground)
    t_w, _, m_w = _parallelogram_hit(o, d, *wall)
    t = np.minimum(t_g, t_w)
    dist = f["distance"].reshape(-1).astype(np.float64)
    hit = np.isfinite(t) & valid
    # exclude rays within 1e-4 (relative) of a plane-plane tie or of a quad edge
    with np.errstate(invalid="ignore"):
        clear = (np.abs(t_g - t_w) > 1e-4 * t) & (np.where(t_g < t_w, m_g, m_w) > 1e-4)
    sel = hit & clear
    assert sel.sum() > 0.8 * cam.width * cam.height * 0.6
    rel = np.abs(dist[sel] - t[sel]) / t[sel]
    print(f"plane: max rel err {rel.max():.2e}, median {np.median(rel):.2e}, n={sel.sum()}")
    assert rel.max() <= 1e-5
    sky = ~np.isfinite(t) & valid
    assert sky.sum() > 100 and np.all(dist[sky] == 0)
    assert np.array_equal(f["surface"].reshape(-1)[sel], np.where(t_g < t_w, 0, 1)[sel])


def test_sphere_distance_closed_form(front):
    """Exact spheres in front, at the side and near the edge of the FOV (rel <= 1e-5)."""
    cam = front.resized(160, 120)
    T_wc = _world([]).ego.T_world_camera(0.0, cam.T_vehicle_camera)
    spheres = []
    for theta_deg, phi_deg, dist, rad in [(0, 0, 8.0, 1.5), (45, 30, 5.0, 1.0), (80, 200, 4.0, 0.8), (105, 330, 6.0, 1.0)]:
        th, ph = np.radians(theta_deg), np.radians(phi_deg)
        Xc = dist * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        spheres.append(AnalyticSphere(tuple(T_wc[:3, :3] @ Xc + T_wc[:3, 3]), rad, "tex"))
    r = Renderer(_world([]), cam, shading="albedo", spheres=spheres)
    f = r.frame(0.0, 0)
    o, d, valid = _rays(r)
    ts = np.stack([_sphere_hit(o, d, np.array(s.centre), s.radius) for s in spheres])
    t = ts.min(0)
    dist = f["distance"].reshape(-1).astype(np.float64)
    hit = np.isfinite(t) & valid
    for j in range(len(spheres)):
        assert (np.argmin(ts, 0)[hit] == j).sum() > 5, f"sphere {j} not visible"
    rel = np.abs(dist[hit] - t[hit]) / t[hit]
    print(f"sphere: max rel err {rel.max():.2e}, median {np.median(rel):.2e}, n={hit.sum()}")
    assert rel.max() <= 1e-5
    assert np.all(dist[~hit & valid] == 0)


def test_markers_land_on_projection(any_camera):
    """Centroid of each small marker's pixels == camera.project(X) within 0.5 px, up to the FOV edge (every model)."""
    cam = any_camera.resized(320, 240)
    T_wc = _world([]).ego.T_world_camera(0.0, cam.T_vehicle_camera)
    W, H = cam.width, cam.height
    # target pixels from the centre out to 7 px inside the corners (theta up to ~theta_max)
    pix = np.array(
        [[cam.cx, cam.cy], [200, 90], [60, 40], [280, 200], [W / 2, 8], [7, H / 2], [7.5, 7.0], [W - 8, 7.5], [7.0, H - 8], [W - 7.5, H - 7.5]]
    )
    pix = pix + np.random.default_rng(5).uniform(-0.5, 0.5, pix.shape)  # sub-pixel positions
    rays, ok = cam.rays(torch.tensor(pix, dtype=torch.float64))
    rays = rays.numpy()
    thetas = np.arccos(rays[:, 2])
    theta_edge = getattr(cam, "theta_image", cam.theta_max)  # largest incidence angle in the image
    assert bool(ok.all()) and thetas.max() > theta_edge - 0.1
    targets = []
    for i, (ray, theta) in enumerate(zip(rays, thetas)):
        dist = 4.0 + i
        # angular radius for a blob of ~25 px: area ~ pi r^2 rho'(theta) rho(theta) / sin(theta)
        h = 1e-5
        drho = (cam.rho_numpy(theta + h) - cam.rho_numpy(max(theta - h, 0.0))) / (theta + h - max(theta - h, 0.0))
        tang = cam.rho_numpy(theta) / np.sin(theta) if theta > 1e-6 else drho
        ang = np.sqrt(25.0 / (np.pi * drho * tang * cam.aspect_ratio))
        targets.append((dist * ray, dist * np.sin(ang)))
    spheres = [AnalyticSphere(tuple(T_wc[:3, :3] @ Xc + T_wc[:3, 3]), rad, "grey") for Xc, rad in targets]
    r = Renderer(_world([]), cam, shading="albedo", spheres=spheres)
    f = r.frame(0.0, 0)
    uv_true, ok = cam.project(torch.tensor(np.stack([x for x, _ in targets]), dtype=torch.float64))
    assert bool(ok.all())
    vv, uu = np.mgrid[0 : cam.height, 0 : cam.width]
    errors = []
    print("marker incidence angles (deg):", np.round(np.degrees(thetas), 1), "image edge", round(np.degrees(theta_edge), 1))
    for j in range(len(targets)):
        mask = f["surface"] == j  # spheres follow the (no) world surfaces
        n = int(mask.sum())
        assert 10 <= n <= 60, f"marker {j}: {n} px"
        centroid = np.array([uu[mask].mean(), vv[mask].mean()])
        errors.append(np.linalg.norm(centroid - uv_true[j].numpy()))
    print("marker centroid errors (px):", np.round(errors, 3))
    assert max(errors) <= 0.5


def test_albedo_is_bilinear_texture_lookup(front):
    """Albedo shading == sRGB(bilinear(linear texture) at the closed-form uv), repeat wrap."""
    cam = front.resized(128, 96)
    tex = _texture(3, 32)
    ground = (np.array([-200.0, -200.0, 0.0]), np.array([400.0, 0, 0]), np.array([0, 400.0, 0]))
    tile = 2.0
    world = _world([_quad("ground", *ground, tile, texture="t", category="road")], textures={"t": tex})
    r = Renderer(world, cam, shading="albedo", albedo_samples=1)  # the pixel-centre lookup
    f = r.frame(0.0, 0)
    o, d, valid = _rays(r)
    t, ab, _ = _parallelogram_hit(o, d, *ground)
    sel = np.isfinite(t) & valid & (t < 30)
    uv = ab[sel] * 400.0 / tile
    lin = srgb_decode(tex.astype(np.float64))
    H, W = tex.shape[:2]
    x = uv[:, 0] * W - 0.5  # texel centres at (i + 0.5) / W, row 0 at v = 0
    y = uv[:, 1] * H - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]

    def at(yy, xx):
        return lin[yy % H, xx % W]

    ref = (1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x0 + 1)) + fy * ((1 - fx) * at(y0 + 1, x0) + fx * at(y0 + 1, x0 + 1))
    ref8 = np.round(srgb_encode(ref) * 255)
    got8 = f["rgb8"].reshape(-1, 3)[sel].astype(np.float64)
    err = np.abs(got8 - ref8)
    print(f"albedo lookup: max {err.max()} /255, mean {err.mean():.3f}")
    assert err.max() <= 2 and err.mean() < 0.3
    sky = ~np.isfinite(t) & valid
    assert np.all(np.abs(f["rgb8"].reshape(-1, 3)[sky].astype(int) - np.round(np.array([0.55, 0.70, 0.90]) * 255)) <= 1)


def _ground_albedo_reference(cam, R, o, ground, tile, lin, uv_offsets):
    """Linear albedo [P, 3] of every pixel: mean over ``uv_offsets`` [K, 2] of the closed-form
    ground hit's bilinear (repeat-wrap) texture lookup, sky colour for misses; rays from camera.rays."""
    from synth.render import SKY_ALBEDO_SRGB

    H, W = cam.height, cam.width
    vv, uu = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    Ht, Wt = lin.shape[:2]
    sky = srgb_decode(np.asarray(SKY_ALBEDO_SRGB, dtype=np.float64))
    total, count = np.zeros((H * W, 3)), np.zeros((H * W, 1))
    for du, dv in uv_offsets:
        uv_px = torch.from_numpy(np.stack([uu + du, vv + dv], -1).reshape(-1, 2))
        rays, ok = cam.rays(uv_px)
        d = rays.numpy().astype(np.float64) @ R.T  # camera -> world
        ok = ok.numpy() & np.isfinite(d).all(-1)
        d = np.where(ok[:, None], d, 0.0)
        t, ab, _ = _parallelogram_hit(o, d, *ground)
        x = ab[:, 0] * 400.0 / tile * Wt - 0.5
        y = ab[:, 1] * 400.0 / tile * Ht - 0.5
        x = np.where(np.isfinite(t), x, 0.0)
        y = np.where(np.isfinite(t), y, 0.0)
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]

        def at(yy, xx):
            return lin[yy % Ht, xx % Wt]

        ref = (1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x0 + 1)) + fy * ((1 - fx) * at(y0 + 1, x0) + fx * at(y0 + 1, x0 + 1))
        ref = np.where(np.isfinite(t)[:, None], ref, sky)
        total += np.where(ok[:, None], ref, 0.0)
        count += ok[:, None]
    return total / np.maximum(count, 1.0)


def test_albedo_antialiased_is_mean_of_subpixel_lookups(front):
    """albedo_samples=K: each pixel == the mean (linear) of the closed-form bilinear texture lookups
    at K stratified sub-pixel positions (rays from camera.rays); the distance stays the pixel-centre one.
    A fine texture (2 texels per 0.25 m) aliases at 128x96: the pixel-centre render differs."""
    from synth.render import subpixel_offsets

    cam = front.resized(128, 96)
    tex = _texture(4, 16)
    ground = (np.array([-200.0, -200.0, 0.0]), np.array([400.0, 0, 0]), np.array([0, 400.0, 0]))
    tile = 0.25
    world = _world([_quad("ground", *ground, tile, texture="t", category="road")], textures={"t": tex})
    lin = srgb_decode(tex.astype(np.float64))
    r = Renderer(world, cam, shading="albedo", albedo_samples=9)
    f = r.frame(0.0, 0)
    centre = Renderer(world, cam, shading="albedo", albedo_samples=1).frame(0.0, 0)
    o, d, valid = _rays(r)
    assert np.array_equal(f["distance"], centre["distance"]) and np.array_equal(f["valid"], centre["valid"])
    # the offsets: a 3 x 3 grid of cell centres inside the pixel square
    offs = subpixel_offsets(9)
    assert np.allclose(np.sort(np.unique(offs[:, 0])), [-1 / 3, 0.0, 1 / 3]) and len(np.unique(offs, axis=0)) == 9
    with pytest.raises(ValueError, match="perfect square"):
        Renderer(world, cam, shading="albedo", albedo_samples=8)
    R = r.T_world_camera(0.0)[:3, :3]
    ref8 = np.round(srgb_encode(_ground_albedo_reference(cam, R, o, ground, tile, lin, offs)) * 255)
    sel = valid & (f["distance"].reshape(-1) < 30)  # the ground up to 30 m, and the sky (distance 0)
    got8 = f["rgb8"].reshape(-1, 3)[sel].astype(np.float64)
    err = np.abs(got8 - ref8[sel])
    print(f"anti-aliased albedo vs mean of sub-pixel lookups: max {err.max()} /255, mean {err.mean():.3f}")
    assert err.max() <= 2 and err.mean() < 0.05
    # the pixel-centre render is far from the box-filtered reference on this aliasing texture
    alias = np.abs(centre["rgb8"].reshape(-1, 3)[sel].astype(np.float64) - ref8[sel])
    print(f"pixel-centre albedo vs the same reference: max {alias.max()} /255, mean {alias.mean():.3f}")
    assert alias.mean() > 5 * max(err.mean(), 0.1)


def test_moving_box_mask_and_distance(front):
    """A moving car box: dynamic mask == closed-form ray-box hits, distance == slab t, at two times."""
    cam = front.resized(160, 120)
    half = np.array([2.25, 0.9, 0.75])
    Vb = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64) * half
    Vb[:, 2] += 0.75
    import trimesh

    hull = trimesh.convex.convex_hull(Vb)
    car = Surface("car", hull.vertices, hull.faces, hull.vertices[:, :2] / 2.0, "tex", "vehicle")
    path = PathFollower(Centreline((9.0, 1.5), 0.3, [(100.0, 0.0, 0.0)]), SpeedProfile(4.0, []))
    ground = _quad("ground", [-300, -300, 0], [600, 0, 0], [0, 600, 0], 4.0, category="road")
    world = _world([ground], [MovingObject(1, (car,), path)])
    r = Renderer(world, cam, shading="albedo")
    for time_s in (0.0, 0.75):
        f = r.frame(time_s, int(time_s * 30))
        o, d, valid = _rays(r, time_s)
        T = path.T_world_object(time_s)
        Ro, to = T[:3, :3], T[:3, 3]
        oo = Ro.T @ (o - to)
        dd = d @ Ro
        lo, hi = np.array([-2.25, -0.9, 0.0]), np.array([2.25, 0.9, 1.5])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - oo) / dd, (hi - oo) / dd
        tn = np.nanmax(np.minimum(t1, t2), axis=1)
        tf = np.nanmin(np.maximum(t1, t2), axis=1)
        box = (tn <= tf) & (tf > 0) & valid
        dyn = f["dynamic"].reshape(-1)
        assert box.sum() > 100
        mismatch = (box != dyn).sum()
        assert mismatch <= max(3, 0.02 * box.sum()), (time_s, mismatch, box.sum())
        both = box & dyn
        rel = np.abs(f["distance"].reshape(-1)[both] - tn[both]) / tn[both]
        assert np.median(rel) < 1e-6 and np.quantile(rel, 0.99) < 1e-5
        assert np.all(f["object_id"].reshape(-1)[both] == 1)
    # the box moved: the masks differ
    assert not np.array_equal(r.frame(0.0, 0)["dynamic"], f["dynamic"])


@pytest.mark.slow
def test_path_shading_exposure_shadow_noise_determinism(front):
    """Path shading: lit grey ground == sRGB(albedo) (the exposure definition), a box's
    shadow (closed form) is much darker, seeds give low noise, identical reruns."""
    cam = front.resized(128, 96)
    sun = SUN / np.linalg.norm(SUN)
    ground = (np.array([-400.0, -400.0, 0.0]), np.array([800.0, 0, 0]), np.array([0, 800.0, 0]))
    lo, hi = np.array([8.0, -4.0, 0.0]), np.array([10.0, 1.0, 6.0])
    box = trimesh_box(lo, hi)
    world = _world([_quad("ground", *ground, 4.0, texture="grey", category="road"), box])
    r = Renderer(world, cam, shading="path", spp=16, seed=0)
    f = r.frame(0.0, 0)
    o, d, valid = _rays(r)
    t, _, _ = _parallelogram_hit(o, d, *ground)
    X = o + t[:, None] * d
    # shadow rays from the ground points towards the sun against the box (slab test)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - X) / sun, (hi - X) / sun
    shadow = np.nanmax(np.minimum(t1, t2), 1) <= np.nanmin(np.maximum(t1, t2), 1)
    surf = f["surface"].reshape(-1)
    on_ground = (surf == 0) & valid & np.isfinite(t) & (t < 40)
    lum = f["rgb"].reshape(-1, 3).mean(1)
    lit = on_ground & ~shadow
    dark = on_ground & shadow
    assert lit.sum() > 500 and dark.sum() > 50
    lit_value = np.median(lum[lit])
    expected = float(srgb_encode(srgb_decode(np.array(0.66))))  # white horizontal in full sun -> 1.0
    print(f"lit ground {lit_value:.3f} (expected ~{expected:.3f}), shadow {np.median(lum[dark]):.3f}")
    assert abs(lit_value - expected) < 0.04
    assert srgb_decode(np.median(lum[dark])) < 0.5 * srgb_decode(lit_value)
    # sky is bright and blue-ish where nothing is hit
    sky = (surf == -1) & valid
    assert sky.sum() > 100 and np.median(f["rgb"].reshape(-1, 3)[sky][:, 2]) > np.median(f["rgb"].reshape(-1, 3)[sky][:, 0])
    # determinism and noise
    f2 = Renderer(world, cam, shading="path", spp=16, seed=0).frame(0.0, 0)
    assert np.array_equal(f["rgb8"], f2["rgb8"]) and np.array_equal(f["distance"], f2["distance"])
    f3 = Renderer(world, cam, shading="path", spp=16, seed=1).frame(0.0, 0)
    diff = np.abs(f["rgb"] - f3["rgb"])[valid.reshape(cam.height, cam.width)]
    print(f"path noise (16 spp, denoised): mean abs diff {diff.mean():.4f}")
    assert 0 < diff.mean() < 0.02


def trimesh_box(lo, hi) -> Surface:
    import trimesh

    b = trimesh.creation.box(bounds=np.stack([lo, hi]))
    return Surface("box", b.vertices, b.faces, b.vertices[:, :2] / 2.0, "tex", "building")


def test_bad_options(front):
    world = _world([_quad("g", [-1, -1, 0], [2, 0, 0], [0, 2, 0], 1.0)])
    with pytest.raises(ValueError, match="shading"):
        Renderer(world, front.resized(32, 24), shading="phong")
    with pytest.raises(ValueError, match="spp"):
        Renderer(world, front.resized(32, 24), spp=0)
    with pytest.raises(ValueError, match="exposure_ev applies to path shading only"):
        Renderer(world, front.resized(32, 24), shading="albedo", exposure_ev=1.0)
    for bad in (float("nan"), 9.0, "bright"):
        with pytest.raises(ValueError, match="exposure_ev must be"):
            Renderer(world, front.resized(32, 24), exposure_ev=bad)


def test_exposure_ev_is_a_gain_on_linear_radiance(front):
    """+1 / -1 stop doubles / halves the linear radiance of every pixel below the tone curve's knee
    (same sampler seeds, so the same paths): checked through the sRGB decode of the 8-bit output,
    and the shoulder compresses instead of clipping at +2 stops."""
    cam = front.resized(64, 48)
    world = _world([_quad("ground", [-300, -300, 0], [600, 0, 0], [0, 600, 0], 4.0, texture="grey", category="road"),
                    trimesh_box(np.array([6.0, -3.0, 0.0]), np.array([8.0, 1.0, 5.0]))])
    lin = {ev: srgb_decode(Renderer(world, cam, shading="path", spp=4, seed=3, exposure_ev=ev).frame(0.0, 0)["rgb"])
           for ev in (-1.0, 0.0, 1.0, 2.0)}
    valid = Renderer(world, cam, shading="albedo").valid
    mid = valid[..., None] & (lin[0.0] > 0.03) & (lin[0.0] < 0.25)  # x2 stays below the knee (0.6)
    assert mid.sum() > 300
    # 8-bit sRGB steps are ~1% of linear value at these levels; a wrong gain (2^0.9, 2^1.1) is 7% off
    assert np.median(lin[1.0][mid] / lin[0.0][mid]) == pytest.approx(2.0, rel=0.01)
    assert np.abs(lin[1.0][mid] / lin[0.0][mid] - 2.0).max() < 0.1
    assert np.median(lin[-1.0][mid] / lin[0.0][mid]) == pytest.approx(0.5, rel=0.02)
    # at +2 stops much of the scene is past the knee: the tone curve's shoulder, not a clip at 1
    lit = valid[..., None] & (lin[0.0] > 0.03) & (lin[0.0] < 0.3)  # 0.12-1.2 exposed
    shoulder = lit & (lin[0.0] > 0.2)
    assert shoulder.sum() > 50 and lin[2.0][shoulder].max() < 0.95
    assert np.abs(lin[2.0][lit] - tonemap(4.0 * lin[0.0][lit])).max() < 0.03


def test_sensor_effects(front):
    """Off by default; Gaussian noise of the given sigma, deterministic per frame; vignetting law; JPEG."""
    cam = front.resized(96, 72)
    world = _world([_quad("g", [-300, -300, 0], [600, 0, 0], [0, 600, 0], 4.0, texture="grey", category="road")])
    clean = Renderer(world, cam, shading="albedo").frame(0.0, 0)["rgb"]
    noisy = Renderer(world, cam, shading="albedo", sensor=SensorEffects(noise_sigma=0.03))
    a, b = noisy.frame(0.0, 0)["rgb"], noisy.frame(0.0, 0)["rgb"]
    assert np.array_equal(a, b)
    assert not np.array_equal(a, noisy.frame(0.0, 1)["rgb"])
    resid = (a - clean)[(clean > 0.1) & (clean < 0.9)]
    assert abs(resid.std() - 0.03) < 0.004 and abs(resid.mean()) < 0.003
    v = 0.4
    vig = Renderer(world, cam, shading="albedo", sensor=SensorEffects(vignetting=v)).frame(0.0, 0)["rgb"]
    theta = np.arccos(np.clip(cam.pixel_rays(dtype=torch.float64)[0][..., 2].numpy(), -1, 1))
    gain = 1 - v * (theta / getattr(cam, "theta_image", cam.theta_max)) ** 2
    sel = clean.mean(-1) > 0.2
    ratio = srgb_decode(vig).mean(-1)[sel] / srgb_decode(clean).mean(-1)[sel]  # a gain on linear light
    assert np.abs(ratio - gain[sel]).max() < 0.03
    jpg = Renderer(world, cam, shading="albedo", sensor=SensorEffects(jpeg_quality=30)).frame(0.0, 0)["rgb"]
    assert 0 < np.abs(jpg - clean).mean() < 0.05


def _denoise_reference(radiance, albedo, coverage, distance, surface, radius=3, sigma_spatial=2.0, sigma_distance=0.02):
    """The documented cross-bilateral filter, per pixel and per tap in float64 (no torch, no padding tricks)."""
    H, W, _ = radiance.shape
    full = (coverage >= 1.0 - 1e-6) & (surface >= 0) & (albedo.min(axis=2) > 1e-3)
    out = radiance.astype(np.float64).copy()
    for i in range(H):
        for j in range(W):
            if not full[i, j]:
                continue
            num, den = np.zeros(3), 0.0
            for a in range(max(0, i - radius), min(H, i + radius + 1)):
                for b in range(max(0, j - radius), min(W, j + radius + 1)):
                    if not full[a, b] or surface[a, b] != surface[i, j]:
                        continue
                    w = math.exp(-((a - i) ** 2 + (b - j) ** 2) / (2 * sigma_spatial**2))
                    w *= math.exp(-(((distance[a, b] - distance[i, j]) / distance[i, j]) ** 2) / (2 * sigma_distance**2))
                    num += w * radiance[a, b] / np.maximum(albedo[a, b], 1e-3)
                    den += w
            out[i, j] = num / den * albedo[i, j]
    return out


def test_denoiser_matches_the_per_pixel_formula():
    """denoise_demodulated (shifted views, float32 accumulation) against the formula evaluated pixel by
    pixel: surfaces split the window, distance edges down-weight, uncovered / sky / black pixels pass."""
    rng = np.random.default_rng(11)
    H, W = 23, 31
    radiance = rng.uniform(0.0, 2.0, (H, W, 3))
    albedo = rng.uniform(0.05, 0.9, (H, W, 3))
    albedo[3, 4] = 0.0  # no albedo: left as is
    coverage = np.where(rng.uniform(size=(H, W)) < 0.9, 1.0, 0.5)
    distance = np.where(np.arange(W)[None, :] < 15, 5.0, 5.3) * rng.uniform(0.99, 1.01, (H, W))
    surface = np.where(np.arange(H)[:, None] < 11, 0, 1) + np.zeros((1, W), int)
    surface[:2, :3] = -1  # sky
    out = denoise_demodulated(radiance, albedo, coverage, distance.astype(np.float32), surface.astype(np.int32))
    ref = _denoise_reference(radiance, albedo, coverage, distance.astype(np.float32).astype(np.float64), surface)
    assert out.shape == (H, W, 3) and out.dtype == np.float64
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
    untouched = (coverage < 1) | (surface < 0) | (albedo.min(-1) <= 1e-3)
    assert np.array_equal(out[untouched], radiance[untouched])


@pytest.mark.slow
def test_denoiser_reduces_error_without_blurring_texture(front):
    """16 spp + denoiser is closer to a 256 spp reference than raw 16 spp, on a textured scene."""
    cam = front.resized(96, 72)
    ground = (np.array([-400.0, -400.0, 0.0]), np.array([800.0, 0, 0]), np.array([0, 800.0, 0]))
    world = _world([_quad("ground", *ground, 1.0, texture="tex", category="road"), trimesh_box(np.array([6.0, -3.0, 0.0]), np.array([8.0, 1.0, 4.0]))])
    ref = Renderer(world, cam, shading="path", spp=256, seed=5, denoise=False).frame(0.0, 0)["rgb"]
    raw = Renderer(world, cam, shading="path", spp=16, seed=6, denoise=False).frame(0.0, 0)["rgb"]
    den = Renderer(world, cam, shading="path", spp=16, seed=6, denoise=True).frame(0.0, 0)["rgb"]
    e_raw, e_den = np.abs(raw - ref).mean(), np.abs(den - ref).mean()
    print(f"vs 256 spp: raw 16 spp {e_raw:.4f}, denoised 16 spp {e_den:.4f}")
    assert e_den < 0.7 * e_raw
    # texture detail survives: the high-pass energy of the reference is kept (not smoothed away)
    import cv2

    def highpass(img):
        g = img.mean(-1).astype(np.float32)
        return g - cv2.GaussianBlur(g, (0, 0), 1.5)

    hp_ref, hp_den = highpass(ref), highpass(den)
    corr = np.corrcoef(hp_ref.ravel(), hp_den.ravel())[0, 1]
    assert corr > 0.8 and hp_den.std() > 0.7 * hp_ref.std()


def test_analytic_world_plane_from_scene_builder(front):
    """synth.analytic.analytic_world('plane') (the scene builder's validation world) renders the closed form."""
    from synth.analytic import analytic_world

    cam = front.resized(160, 120)
    world = analytic_world("plane")
    r = Renderer(world, cam, shading="albedo")
    f = r.frame(0.0, 0)
    o, d, valid = _rays(r)
    p0, n = np.array([10.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((p0 - o) @ n) / (d @ n)
    X = o + t[:, None] * d
    inside = (t > 0) & (np.abs(X[:, 1]) < 30 - 1e-3) & (np.abs(X[:, 2]) < 30 - 1e-3) & valid
    dist = f["distance"].reshape(-1).astype(np.float64)
    assert inside.sum() > 1000
    rel = np.abs(dist[inside] - t[inside]) / t[inside]
    assert rel.max() <= 1e-5
    outside = valid & ~((t > 0) & (np.abs(X[:, 1]) <= 30 + 1e-3) & (np.abs(X[:, 2]) <= 30 + 1e-3))
    assert np.all(dist[outside] == 0)
