"""fdn.geometry.warp against an analytic scene: a textured plane seen from two known poses.

All ground truth is computed here from the documented radial_poly model
(conftest.RadialPolyReference: its own root finding, never fdn.geometry.camera): the
target's per-pixel rays and distances (ray-plane intersection), both images (an
analytic texture evaluated at the intersections), the source pixel each target
pixel lands on, and the visibility (ego) mask.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fdn.geometry.camera import FisheyeCamera
from fdn.geometry.warp import backproject, inverse_warp, project_points, warp_distance

W, H = 320, 240
EVAL_CAP = 10.0  # metres: keep the evaluation away from the plane's horizon (texture aliasing)
NO_SURFACE = 50.0  # distance given to target pixels that see no plane (only for the mask test)


def npy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def small_front_calibration(front_calibration: dict, width: int = W, height: int = H) -> dict:
    """front.json rescaled to width x height in closed form (CONVENTIONS.md), written by hand."""
    calib = copy.deepcopy(front_calibration)
    intr = calib["intrinsic"]
    sx, sy = width / intr["width"], height / intr["height"]
    cx = intr["width"] / 2 + intr["cx_offset"] - 0.5
    cy = intr["height"] / 2 + intr["cy_offset"] - 0.5
    cx2, cy2 = sx * (cx + 0.5) - 0.5, sy * (cy + 0.5) - 0.5
    for k in ("k1", "k2", "k3", "k4"):
        intr[k] = intr[k] * sx
    intr["aspect_ratio"] = intr["aspect_ratio"] * sy / sx
    intr["cx_offset"] = cx2 - width / 2 + 0.5
    intr["cy_offset"] = cy2 - height / 2 + 0.5
    intr["width"], intr["height"] = float(width), float(height)
    return calib


class PlaneScene:
    """Plane n . X = d (target camera frame), texture in plane coordinates, two views."""

    def __init__(self, ref, R_st: np.ndarray, t_st: np.ndarray):
        self.ref = ref
        self.n = np.array([0.15, 0.55, 0.8])
        self.n /= np.linalg.norm(self.n)
        self.d = 2.5
        self.e1 = np.cross(self.n, [1.0, 0.0, 0.0])
        self.e1 /= np.linalg.norm(self.e1)
        self.e2 = np.cross(self.n, self.e1)
        self.R, self.t = R_st, t_st  # X_source = R X_target + t
        self.rays = ref.rays(ref.pixel_grid())  # [H, W, 3] independent of fdn.geometry.camera
        assert np.isfinite(self.rays).all()

    def texture(self, X_target: np.ndarray) -> np.ndarray:
        s = X_target @ self.e1
        q = X_target @ self.e2
        return np.stack(
            [
                0.5 + 0.25 * np.sin(2 * np.pi * s / 0.9 + 0.3) + 0.15 * np.cos(2 * np.pi * q / 1.3),
                0.5 + 0.3 * np.sin(2 * np.pi * (s + q) / 1.1),
                0.5 + 0.2 * np.cos(2 * np.pi * s / 1.7) * np.sin(2 * np.pi * q / 0.8 + 1.0),
            ],
            axis=0,
        )

    def target(self):
        """-> distance [H, W] (NO_SURFACE where no plane), hit [H, W], image [3, H, W]."""
        cos = self.rays @ self.n
        hit = cos > 1e-3
        dist = np.where(hit, self.d / np.where(hit, cos, 1.0), NO_SURFACE)
        X = self.rays * dist[..., None]
        image = np.where(hit, self.texture(X), 0.0)
        return dist, hit, image

    def source(self):
        """-> distance [H, W] (0 where no plane), image [3, H, W], rendered in the source camera."""
        n_s = self.R @ self.n
        d_s = self.d + n_s @ self.t
        assert d_s > 0
        cos = self.rays @ n_s
        hit = cos > 1e-3
        dist = np.where(hit, d_s / np.where(hit, cos, 1.0), 0.0)
        X_s = self.rays * dist[..., None]
        X_t = (X_s - self.t) @ self.R  # R^T (X_s - t)
        image = np.where(hit, self.texture(X_t), 0.0)
        return dist, image

    def correspondences(self, dist_t: np.ndarray):
        """Target pixels -> source points, uv, theta, visibility (reference model)."""
        X_t = self.rays * dist_t[..., None]
        X_s = X_t @ self.R.T + self.t
        uv, theta, inside = self.ref.project(X_s)
        return X_s, uv, theta, inside


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Reference bilinear sampling, zero outside, pixel centres at integers. image [C,H,W], uv [...,2]."""
    C, h, w = image.shape
    u, v = uv[..., 0], uv[..., 1]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    out = np.zeros((C,) + u.shape)
    for du, dv, wgt in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        uu, vv = u0 + du, v0 + dv
        ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        out += np.where(ok, image[:, np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)], 0.0) * wgt
    return out


def transform(R: np.ndarray, t: np.ndarray) -> torch.Tensor:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return torch.as_tensor(T)[None]


@pytest.fixture(scope="module")
def scene_setup(front_calibration, reference_model):
    calib = small_front_calibration(front_calibration)
    cam = FisheyeCamera.from_woodscape(calib)
    ref = reference_model(calib["intrinsic"])
    R = Rotation.from_euler("xyz", [0.02, 0.08, -0.015]).as_matrix()
    t = np.array([0.35, -0.04, 0.3])
    scene = PlaneScene(ref, R, t)
    dist_t, hit_t, image_t = scene.target()
    dist_s, image_s = scene.source()
    X_s, uv_s, theta_s, inside_s = scene.correspondences(dist_t)
    return dict(cam=cam, ref=ref, scene=scene, R=R, t=t, dist_t=dist_t, hit_t=hit_t, image_t=image_t,
                dist_s=dist_s, image_s=image_s, X_s=X_s, uv_s=uv_s, theta_s=theta_s, inside_s=inside_s)


def _warp(s, R, t, dist_t, dtype=torch.float64):
    source = torch.as_tensor(s["image_s"], dtype=dtype)[None]
    distance = torch.as_tensor(dist_t, dtype=dtype)[None, None]
    return inverse_warp(source, distance, transform(R, t).to(dtype), s["cam"])


def _eval_mask(s, valid):
    dist_src_of_target = np.linalg.norm(s["X_s"], axis=-1)
    return valid & s["hit_t"] & (s["dist_t"] < EVAL_CAP) & (dist_src_of_target < EVAL_CAP)


def test_scene_is_not_degenerate(scene_setup):
    s = scene_setup
    assert s["hit_t"].mean() > 0.5
    assert (s["dist_t"][s["hit_t"]] < EVAL_CAP).mean() > 0.5
    visible = s["inside_s"] & (s["theta_s"] <= s["cam"].theta_max)
    assert 0.02 < 1 - visible.mean() < 0.5  # part of the target falls outside the source image
    assert (s["theta_s"][visible] > math.pi / 2).any()  # correspondences beyond 90 degrees


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_inverse_warp_reproduces_target_of_textured_plane(scene_setup, dtype):
    s = scene_setup
    warped, valid = _warp(s, s["R"], s["t"], s["dist_t"], dtype)
    assert warped.shape == (1, 3, H, W) and warped.dtype == dtype
    assert valid.shape == (1, 1, H, W) and valid.dtype == torch.bool
    w, v = npy(warped)[0].astype(np.float64), npy(valid)[0, 0]
    # the ego mask is the analytic visibility, except on a thin band at the image border
    visible = s["inside_s"] & (s["theta_s"] <= s["cam"].theta_max)
    uv = s["uv_s"]
    band = (
        (np.abs(uv[..., 0] + 0.5) < 0.05) | (np.abs(uv[..., 0] - (W - 0.5)) < 0.05)
        | (np.abs(uv[..., 1] + 0.5) < 0.05) | (np.abs(uv[..., 1] - (H - 0.5)) < 0.05)
    )
    np.testing.assert_array_equal(v[~band], visible[~band])
    # same samples as an independent bilinear lookup at the reference source uv
    m = _eval_mask(s, v)
    inner = m & (uv[..., 0] > 0) & (uv[..., 0] < W - 1) & (uv[..., 1] > 0) & (uv[..., 1] < H - 1)
    ref_warp = bilinear(s["image_s"], uv)
    tol = 1e-7 if dtype == torch.float64 else 2e-3
    assert np.abs(w - ref_warp)[:, inner].max() < tol
    # and close to the analytically rendered target
    err = np.abs(w - s["image_t"])[:, m].mean()
    assert m.sum() > 0.3 * H * W
    assert err < 0.01, err
    # invalid pixels sample nothing (zeros padding)
    assert np.abs(w[:, ~v & ~band]).max() == 0.0 or (~v & ~band).sum() == 0


@pytest.mark.slow
def test_wrong_pose_or_distance_is_clearly_worse(scene_setup):
    s = scene_setup
    warped, valid = _warp(s, s["R"], s["t"], s["dist_t"])
    m = _eval_mask(s, npy(valid)[0, 0])
    base = np.abs(npy(warped)[0] - s["image_t"])[:, m].mean()
    errors = {}
    for name, axis in (("yaw", [0, 1, 0]), ("pitch", [1, 0, 0]), ("roll", [0, 0, 1])):
        dR = Rotation.from_rotvec(np.radians(1.0) * np.array(axis)).as_matrix()
        wr, vr = _warp(s, dR @ s["R"], s["t"], s["dist_t"])
        mm = m & npy(vr)[0, 0]
        errors[name] = np.abs(npy(wr)[0] - s["image_t"])[:, mm].mean()
    for scale in (0.85, 1.15):
        wd, vd = _warp(s, s["R"], s["t"], s["dist_t"] * scale)
        mm = m & npy(vd)[0, 0]
        errors[f"distance x{scale}"] = np.abs(npy(wd)[0] - s["image_t"])[:, mm].mean()
    for name, e in errors.items():
        assert e > 3 * base, (name, e, base)


@pytest.mark.slow
def test_warp_distance_true_geometry(scene_setup):
    s = scene_setup
    source_distance = torch.as_tensor(s["dist_s"])[None, None]
    distance = torch.as_tensor(s["dist_t"])[None, None]
    sampled, transformed, valid = warp_distance(source_distance, distance, transform(s["R"], s["t"]), s["cam"])
    for x in (sampled, transformed):
        assert x.shape == (1, 1, H, W)
    v = npy(valid)[0, 0]
    # transformed = ||R X_t + t||, from the reference rays
    np.testing.assert_allclose(npy(transformed)[0, 0], np.linalg.norm(s["X_s"], axis=-1), rtol=1e-9)
    uv = s["uv_s"]
    m = _eval_mask(s, v) & (uv[..., 0] > 0) & (uv[..., 0] < W - 1) & (uv[..., 1] > 0) & (uv[..., 1] < H - 1)
    rel = np.abs(npy(sampled)[0, 0] - npy(transformed)[0, 0])[m] / npy(transformed)[0, 0][m]
    assert m.sum() > 0.3 * H * W
    assert rel.mean() < 1e-3 and rel.max() < 2e-2, (rel.mean(), rel.max())
    # bilinear lookup of the source map, independently
    np.testing.assert_allclose(npy(sampled)[0, 0][m], bilinear(s["dist_s"][None], uv)[0][m], atol=1e-7)
    # the mask is the same as inverse_warp's
    _, valid_warp = _warp(s, s["R"], s["t"], s["dist_t"])
    np.testing.assert_array_equal(v, npy(valid_warp)[0, 0])


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 3e-3)])
def test_identity_pose_reproduces_source(scene_setup, dtype, tol):
    rng = np.random.default_rng(0)
    cam = scene_setup["cam"]
    source = torch.as_tensor(rng.uniform(0, 1, (2, 3, H, W)), dtype=dtype)
    distance = torch.as_tensor(rng.uniform(0.5, 30.0, (2, 1, H, W)), dtype=dtype)
    T = torch.eye(4, dtype=dtype).expand(2, 4, 4).contiguous()
    warped, valid = inverse_warp(source, distance, T, cam)
    assert bool(valid.all())
    assert float((warped - source).abs().max()) < tol


def test_rotation_warp_matches_reference_sampling_with_zero_padding(scene_setup):
    """Pure rotation (distance-independent): every valid pixel, border half-pixel band included."""
    s = scene_setup
    rng = np.random.default_rng(4)
    image = rng.uniform(0.2, 1.0, (3, H, W))
    R = Rotation.from_euler("xyz", [0.01, -0.02, 0.06]).as_matrix()
    distance = rng.uniform(1.0, 30.0, (H, W))
    warped, valid = inverse_warp(torch.as_tensor(image)[None], torch.as_tensor(distance)[None, None],
                                 transform(R, np.zeros(3)), s["cam"])
    v = npy(valid)[0, 0]
    uv, theta, inside = s["ref"].project(s["scene"].rays @ R.T)
    visible = inside & (theta <= s["cam"].theta_max)
    band = (np.abs(uv[..., 0] + 0.5) < 1e-6) | (np.abs(uv[..., 0] - (W - 0.5)) < 1e-6) \
        | (np.abs(uv[..., 1] + 0.5) < 1e-6) | (np.abs(uv[..., 1] - (H - 0.5)) < 1e-6)
    np.testing.assert_array_equal(v[~band], visible[~band])
    ref = bilinear(image, uv)  # zeros outside the image: grid_sample's zeros padding
    np.testing.assert_allclose(npy(warped)[0][:, v], ref[:, v], atol=1e-7)
    edge = v & ((uv[..., 0] < 0) | (uv[..., 0] > W - 1) | (uv[..., 1] < 0) | (uv[..., 1] > H - 1))
    assert edge.sum() > 20  # the zero-padded half-pixel band is exercised
    assert (~v).sum() > 500


def test_backproject_and_project_points(scene_setup):
    s = scene_setup
    rng = np.random.default_rng(1)
    dist = rng.uniform(0.5, 40.0, (2, 1, H, W))
    pts = backproject(torch.as_tensor(dist), s["cam"])
    assert pts.shape == (2, 3, H, W)
    ref = np.moveaxis(s["scene"].rays, -1, 0)[None] * dist
    np.testing.assert_allclose(npy(pts), ref, atol=1e-9)
    uv, valid = project_points(pts, s["cam"])
    assert uv.shape == (2, H, W, 2) and valid.shape == (2, 1, H, W)
    grid = s["ref"].pixel_grid()
    assert float(np.abs(npy(uv) - grid[None]).max()) < 1e-6
    assert bool(valid.all())
    # project_points of the true source points gives the reference correspondences
    X_s = torch.as_tensor(np.moveaxis(s["X_s"], -1, 0)[None])
    uv_s, valid_s = project_points(X_s, s["cam"])
    vis = s["inside_s"] & (s["theta_s"] <= s["cam"].theta_max)
    np.testing.assert_allclose(npy(uv_s)[0][vis], s["uv_s"][vis], atol=1e-8)


def test_batched_camera_list_equals_per_sample_calls(front_calibration, scene_setup):
    cam_a = scene_setup["cam"]
    calib_b = small_front_calibration(front_calibration)
    calib_b["intrinsic"]["k1"] *= 0.9
    calib_b["intrinsic"]["cx_offset"] += 3.0
    calib_b["intrinsic"]["aspect_ratio"] = 1.04
    cam_b = FisheyeCamera.from_woodscape(calib_b)
    rng = np.random.default_rng(2)
    source = torch.as_tensor(rng.uniform(0, 1, (2, 3, H, W)))
    distance = torch.as_tensor(rng.uniform(1.0, 20.0, (2, 1, H, W)))
    T = torch.cat([transform(Rotation.from_euler("xyz", a).as_matrix(), b)
                   for a, b in (([0.01, 0.05, 0.0], [0.2, 0.0, 0.5]), ([-0.02, 0.0, 0.03], [-0.3, 0.1, 0.2]))])
    warped, valid = inverse_warp(source, distance, T, [cam_a, cam_b])
    sampled, transformed, valid_d = warp_distance(distance, distance, T, [cam_a, cam_b])
    for i, cam in enumerate((cam_a, cam_b)):
        wi, vi = inverse_warp(source[i : i + 1], distance[i : i + 1], T[i : i + 1], cam)
        np.testing.assert_allclose(npy(warped[i : i + 1]), npy(wi), atol=1e-12)
        np.testing.assert_array_equal(npy(valid[i : i + 1]), npy(vi))
        si, ti, vdi = warp_distance(distance[i : i + 1], distance[i : i + 1], T[i : i + 1], cam)
        np.testing.assert_allclose(npy(sampled[i : i + 1]), npy(si), atol=1e-12)
        np.testing.assert_allclose(npy(transformed[i : i + 1]), npy(ti), atol=1e-12)
        np.testing.assert_array_equal(npy(valid_d[i : i + 1]), npy(vdi))
    # the two cameras really differ (the list is not ignored)
    w_same, _ = inverse_warp(source, distance, T, cam_a)
    assert float((w_same[1] - warped[1]).abs().max()) > 1e-2


def test_warp_gradients_are_finite_with_empty_pixels(scene_setup):
    """Zero distance (no surface) and points behind the source must not poison the gradients."""
    cam = scene_setup["cam"]
    rng = np.random.default_rng(3)
    source = torch.as_tensor(rng.uniform(0, 1, (1, 3, H, W)), dtype=torch.float32).requires_grad_(True)
    dist = rng.uniform(0.5, 20.0, (1, 1, H, W))
    dist[..., :20, :] = 0.0  # no measurement
    distance = torch.as_tensor(dist, dtype=torch.float32).requires_grad_(True)
    T = transform(Rotation.from_euler("xyz", [0.0, 0.3, 0.0]).as_matrix(), np.array([0.0, 0.0, 3.0])).float()
    T.requires_grad_(True)
    warped, valid = inverse_warp(source, distance, T, cam)
    assert not bool(valid[..., :20, :].any())
    assert bool(torch.isfinite(warped).all())
    (warped * valid).sum().backward()
    for g in (source.grad, distance.grad, T.grad):
        assert g is not None and bool(torch.isfinite(g).all())
    assert float(distance.grad[valid].abs().sum()) > 0
    assert float(distance.grad[~valid].abs().max()) == 0.0
