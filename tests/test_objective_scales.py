"""The multi-scale objective (fdn.objective.objective, loss.scale_resolution) on an analytic road.

A fisheye camera 0.8 m above a textured ground plane drives forward 0.5 m per frame (the
benchmark's 27 km/h at 15 fps). Everything is computed here in closed form from the
documented radial_poly model (conftest.RadialPolyReference, never fdn.geometry.camera): the rays of
every pixel, the distance to the plane, and the three frames (the texture, a sum of
sinusoids with wavelengths from 3 cm to 3 m, integrated over 3x3 sub-pixel rays). Close to
the camera the road's ground-truth flow is 24 pixels (median) at 256x192: far outside the
one-pixel reach of the bilinear sampler's gradient, and 3 pixels at 1/8 of the resolution.

1. Exact pyramid: at its own resolution a scale's images (area-averaged) and camera
   (fdn.geometry.camera resized, CONVENTIONS.md) agree: at the true distance and poses the error is
   lowest with that camera, and higher with its principal point moved by a fraction of a
   pixel (a naive resize that drops the half-pixel term moves it by (1 - 2^-s) / 2).
2. The reach of the coarse scale (the paper's reason for 4 scales): with the distance
   map = truth x k, the coarsest scale's loss at its own resolution falls monotonically
   toward k = 1 from both sides and gradient descent on k from 0.6, 1.6 or 2.0 reaches the
   truth to within 10%; the same map upsampled to the input resolution (monodepth2,
   scale_resolution="input") stalls from 1.6 and 2.0.
3. The static-pixel mask's limit (loss.automask_identity_limit): a far road estimated far too
   near is partly removed by Eq. (10) and wholly kept with the limit, while a patch that
   moves with the camera is removed either way.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fdn.geometry.camera import FisheyeCamera
from fdn.objective import objective

W, H = 256, 192
CAMERA_HEIGHT = 0.8  # metres above the road (camera y points down)
STEP = 0.5  # metres travelled per frame
NEAR = 4.0  # metres: the evaluated road (the far road's flow is small at any resolution)
COARSEST = 3
#: photometric terms only: no automask (the identity warp is no competitor here), no clipping
OPTIONS = dict(automask=False, percentile=None, csdcl=False, beta=0.0)


def _texture(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(0)
    wavelengths = np.exp(rng.uniform(math.log(0.03), math.log(3.0), 32))
    value = np.zeros_like(x)
    norm = 0.0
    for lam in wavelengths:
        angle, phase, amplitude = rng.uniform(0, math.pi), rng.uniform(0, 2 * math.pi), math.sqrt(lam)
        value += amplitude * np.sin(2 * math.pi * (math.cos(angle) * x + math.sin(angle) * z) / lam + phase)
        norm += amplitude**2 / 2
    return np.clip(0.5 + 0.15 * value / math.sqrt(norm), 0.0, 1.0)


@pytest.fixture(scope="module")
def road(front_calibration, reference_model):
    """(camera, images [1,3,3,H,W], truth {frame: [1,1,H,W]}, poses, keep) of three frames."""
    camera = FisheyeCamera.from_woodscape(front_calibration).resized(W, H)
    ref = reference_model(camera.to_woodscape()["intrinsic"])
    grid = ref.pixel_grid()
    centres = (-STEP, 0.0, STEP)  # camera z of frames 0, 1, 2 (the world is frame 1's camera)
    offsets = (np.arange(3) + 0.5) / 3 - 0.5
    images, truth = [], []
    for cz in centres:
        colour = np.zeros((H, W))
        for oy in offsets:
            for ox in offsets:
                rays = ref.rays(grid + np.array([ox, oy]))
                down = rays[..., 1] > 1e-3
                lam = np.where(down, CAMERA_HEIGHT / np.where(down, rays[..., 1], 1.0), 0.0)
                hit = rays * lam[..., None]
                colour += np.where(down, _texture(hit[..., 0], hit[..., 2] + cz), 0.5)
        images.append(np.repeat((colour / offsets.size**2)[None], 3, 0))
        rays = ref.rays(grid)
        lam = np.where(rays[..., 1] > 1e-3, CAMERA_HEIGHT / np.maximum(rays[..., 1], 1e-3), 0.0)
        truth.append(torch.tensor(lam, dtype=torch.float32)[None, None])
    poses = {}
    for a, ca in enumerate(centres):
        for b, cb in enumerate(centres):
            if a != b:  # X_a = X_b + (c_b - c_a) along z: no rotation
                T = torch.eye(4)[None]
                T[0, 2, 3] = cb - ca
                poses[(a, b)] = T
    keep = {f: (d > 0) & (d < NEAR) for f, d in enumerate(truth)}
    return camera, torch.tensor(np.stack(images), dtype=torch.float32)[None], truth, poses, keep


def _maps(truth: dict, k: torch.Tensor | float, scale: int) -> dict[int, dict[int, torch.Tensor]]:
    """{scale: {frame: truth x k, area-averaged to the scale}} (no surface: 50 m, never kept)."""
    maps = {}
    for f, d in enumerate(truth):
        d = torch.where(d > 0, d, torch.full_like(d, 50.0))
        maps[f] = (F.interpolate(d, scale_factor=0.5**scale, mode="area") if scale else d) * k
    return {scale: maps}


def _loss(road, k: torch.Tensor | float, scale: int, mode: str, camera=None) -> torch.Tensor:
    cam, images, truth, poses, keep = road
    options = objective.ObjectiveOptions(scale_resolution=mode, **OPTIONS)
    return objective.objective(images, _maps(truth, k, scale), poses, camera or cam, options, keep=keep).total


def test_the_road_moves_far_beyond_the_bilinear_reach(road):
    """The premise: near the camera the ground-truth flow is many pixels, at 1/8 resolution about one."""
    from fdn.geometry.warp import backproject, project_points, transform_map

    cam, _, truth, poses, keep = road
    uv, _ = project_points(transform_map(poses[(0, 1)], backproject(truth[1], cam)), cam)
    grid = torch.stack(torch.meshgrid(torch.arange(W, dtype=torch.float32), torch.arange(H, dtype=torch.float32),
                                      indexing="xy"), -1)  # fmt: skip
    flow = (uv[0] - grid).norm(dim=-1)[keep[1][0, 0]]
    print(f"near road flow: median {float(flow.median()):.1f} px, p90 {float(torch.quantile(flow, 0.9)):.1f} px")
    assert float(flow.median()) > 16.0  # measured 23.6 px
    assert float(flow.median()) / 2**COARSEST < 4.0  # a few pixels at scale 3


@pytest.mark.parametrize("scale", [1, 2, 3])
def test_each_scale_at_its_own_resolution_is_consistent_with_its_camera(road, scale):
    """At the truth a scale's term at its own resolution is lowest with the camera the objective
    resizes for it (u' = s (u + 0.5) - 0.5, CONVENTIONS.md): moving that camera's principal point
    by a quarter or half a pixel, or to where a naive resize u' = s u puts it, makes it worse."""
    cam, *_ = road
    size = (H // 2**scale, W // 2**scale)
    right = objective.camera_at(cam, size)
    assert right is objective.camera_at(cam, size)  # cached: one resize per camera and size
    naive = 0.5 * (1 - 0.5**scale)  # s (u + 0.5) - 0.5 - s u, in pixels of the scale
    original = FisheyeCamera.at_size
    errors = {}
    for offset in (-0.5, -0.25, 0.0, 0.25, 0.5, naive):
        moved = right._copy(cx_offset=right.cx_offset - offset, cy_offset=right.cy_offset - offset)
        try:  # route the objective's camera_at to the moved camera
            FisheyeCamera.at_size = lambda self, w, h: moved if (w, h) == (size[1], size[0]) else original(self, w, h)
            errors[offset] = float(_loss(road, 1.0, scale, "own"))
        finally:
            FisheyeCamera.at_size = original
    print(f"scale {scale}: term at the truth by principal-point offset: " +
          ", ".join(f"{k:+.3f} px {v:.4f}" for k, v in errors.items()))  # fmt: skip
    assert min(errors, key=errors.get) == 0.0, errors
    assert errors[naive] > 1.02 * errors[0.0], errors


KS = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.15, 1.3, 1.5, 1.75, 2.0)


def test_the_coarse_scale_at_its_own_resolution_is_a_bowl_around_the_truth(road):
    own = [float(_loss(road, k, COARSEST, "own")) for k in KS]
    print("own:", [f"{v:.4f}" for v in own])
    print("input:", [f"{float(_loss(road, k, COARSEST, 'input')):.4f}" for k in KS])
    at = KS.index(1.0)
    assert all(a > b for a, b in zip(own[:at], own[1 : at + 1])), own  # falling toward k = 1 from below
    assert all(a < b for a, b in zip(own[at:], own[at + 1 :])), own  # and rising beyond it


def _descend(road, start: float, mode: str, steps: int = 60) -> float:
    """Adam on log k for the coarsest scale's term alone; returns the final k."""
    log_k = torch.tensor(math.log(start), requires_grad=True)
    optimiser = torch.optim.Adam([log_k], lr=0.03)
    for _ in range(steps):
        loss = _loss(road, log_k.exp(), COARSEST, mode)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return float(log_k.detach().exp())


@pytest.mark.parametrize("start", [0.6, 1.6, 2.0])
def test_gradient_descent_on_the_coarse_scale_reaches_the_truth_at_its_own_resolution(road, start):
    own = _descend(road, start, "own")
    print(f"from k = {start}: own resolution -> {own:.3f}")
    # the coarse scale locates the truth to its own precision; the finer scales refine it
    assert abs(own - 1.0) < 0.1, own


@pytest.mark.parametrize("start", [1.6, 2.0])
def test_upsampled_to_the_input_the_coarse_scale_stalls_beyond_a_pixel(road, start):
    """monodepth2's variant (scale_resolution="input"): the same maps, warped at full resolution,
    leave the loss a valley about a pixel wide and a floor beyond it; descent stalls on the floor.
    (From k = 0.6 it happens to slope down to the truth on this texture: measured 0.99.)"""
    upsampled = _descend(road, start, "input")
    print(f"from k = {start}: upsampled -> {upsampled:.3f}")
    assert abs(upsampled - 1.0) > 0.15, upsampled




def test_the_identity_limit_keeps_a_far_surface_estimated_too_near(road):
    """Eq. (10) removes every pixel that the warp fits worse than no warp at all. A far surface
    whose distance is far too small (the constant start: 6 m for 20-40 m) is often such a
    pixel: removed, it gets no gradient and cannot learn (issue 17's far range). With
    loss.automask_identity_limit it counts as long as it changes between frames, its gradient
    that of no automask; a patch that moves with the camera (the same pixels in every frame,
    a car at the ego's speed) is removed either way. Scale 0, the distance 0.3x the truth."""
    cam, images, truth, poses, _ = road
    images = images.clone()
    far = (truth[1] > 8.0) & (truth[1] < 30.0)
    rows, cols = torch.nonzero(far[0, 0], as_tuple=True)
    r0, c0 = int(rows.float().median()), int(cols.float().median())
    car = torch.zeros_like(far)
    car[..., r0 - 3 : r0 + 3, c0 - 12 : c0 + 12] = True
    images[0, 0][:, car[0, 0]] = images[0, 1][:, car[0, 0]]  # the same pixels in every frame
    images[0, 2][:, car[0, 0]] = images[0, 1][:, car[0, 0]]
    inside = torch.zeros_like(far)  # the car less a 2-px border (in the SSIM windows of counted pixels)
    inside[..., r0 - 1 : r0 + 1, c0 - 10 : c0 + 10] = True
    near_car = F.max_pool2d(car.float(), 9, 1, 4) > 0
    road_far = far & ~near_car
    assert int(road_far.sum()) > 500

    def gradient(**options) -> torch.Tensor:
        maps = {f: torch.where(d > 0, d, torch.full_like(d, 50.0)) * 0.3 for f, d in enumerate(truth)}
        maps[1] = maps[1].clone().requires_grad_(True)
        opts = objective.ObjectiveOptions(**{**OPTIONS, **options})
        objective.objective(images, {0: maps}, poses, cam, opts, keep={f: d > 0 for f, d in enumerate(truth)}).total.backward()
        return maps[1].grad

    eq10, limit, none = gradient(automask=True), gradient(automask=True, automask_identity_limit=0.02), gradient()
    counted = {name: float((g[road_far] != 0).float().mean()) for name, g in (("eq10", eq10), ("limit", limit))}
    cosine = float(F.cosine_similarity(limit[road_far], none[road_far], dim=0))
    print(f"far road counted: Eq. 10 {counted['eq10']:.2f}, with the limit {counted['limit']:.2f}; "
          f"cosine to no automask's gradient {cosine:.4f}")
    assert counted["eq10"] < 0.8 and counted["limit"] == 1.0  # measured 0.74
    assert cosine > 0.999  # the far road's identity errors are all above the limit (median 0.35)
    assert torch.all(limit[inside] == 0) and torch.all(eq10[inside] == 0)  # the car: removed by both
    assert bool((none[inside] != 0).any())  # which without the automask it is not



def test_the_identity_limit_from_a_scale_leaves_the_finer_scales_to_eq_10(road):
    """automask_identity_limit_from_scale = 2: scales 0-1 are Eq. (10)'s terms, scales 2-3 the limit's."""
    cam, images, truth, poses, keep = road
    maps = {s: _maps(truth, 0.3, s)[s] for s in range(4)}
    keep = {f: d > 0 for f, d in enumerate(truth)}

    def terms(**options):
        opts = objective.ObjectiveOptions(**{**OPTIONS, "automask": True, **options})
        return objective.objective(images, maps, poses, cam, opts, keep=keep).terms

    eq10, everywhere = terms(), terms(automask_identity_limit=0.02)
    coarse = terms(automask_identity_limit=0.02, automask_identity_limit_from_scale=2)
    for s in range(4):
        for name, value in coarse[s].items():
            expected = (eq10 if s < 2 else everywhere)[s][name]
            assert torch.equal(value, expected), (s, name)
            if name == "photometric_forward":
                assert not torch.equal(eq10[s][name], everywhere[s][name]), s  # the limit changes every scale
    with pytest.raises(ValueError, match="automask_identity_limit_from_scale must be >= 0"):
        objective.ObjectiveOptions(automask_identity_limit_from_scale=-1)
