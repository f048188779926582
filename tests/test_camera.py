"""Independent geometry suite for fdn.geometry.camera (FisheyeCamera, PinholeCamera).

Every check compares against a reference that does not use fdn.geometry.camera: the
documented WoodScape formula in float64 numpy (conftest.RadialPolyReference),
OpenCV's fisheye / pinhole projection where the models coincide, numpy.roots,
scipy rotations, closed-form resize/crop transforms and finite differences.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fdn.geometry.camera import CalibrationError, FisheyeCamera, PinholeCamera

PROPERTY = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def t64(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def npy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def grid_uv(width: int, height: int) -> np.ndarray:
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    return np.stack([u, v], axis=-1)


def fisheye(calib: dict) -> FisheyeCamera:
    return FisheyeCamera.from_woodscape(copy.deepcopy(calib))


def near_boundary(uv: np.ndarray, width: int, height: int, band: float) -> np.ndarray:
    u, v = uv[..., 0], uv[..., 1]
    return (
        (np.abs(u + 0.5) < band)
        | (np.abs(u - (width - 0.5)) < band)
        | (np.abs(v + 0.5) < band)
        | (np.abs(v - (height - 0.5)) < band)
    )


# ----------------------------------------------------------------------------
# Loading the real calibration, extrinsics
# ----------------------------------------------------------------------------


def test_front_json_loads_with_documented_principal_point(front_json_path, front_calibration):
    for source in (front_json_path, str(front_json_path), copy.deepcopy(front_calibration)):
        cam = FisheyeCamera.from_woodscape(source)
        intr = front_calibration["intrinsic"]
        assert (cam.width, cam.height) == (1280, 966)
        assert isinstance(cam.width, int) and isinstance(cam.height, int)
        for k in ("k1", "k2", "k3", "k4", "cx_offset", "cy_offset", "aspect_ratio"):
            assert getattr(cam, k) == pytest.approx(intr[k], abs=1e-12), k
        # cx = W/2 + cx_offset - 0.5 (integer-centre pixel convention)
        assert cam.cx == pytest.approx(640 + 3.942 - 0.5, abs=1e-12)
        assert cam.cy == pytest.approx(483 - 3.093 - 0.5, abs=1e-12)
        assert cam.name == "FV"


def test_front_extrinsics_scalar_last_quaternion(front_camera, front_calibration):
    T = np.asarray(front_camera.T_vehicle_camera)
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_allclose(T[3], [0, 0, 0, 1], atol=0)
    q = front_calibration["extrinsic"]["quaternion"]
    R_ref = Rotation.from_quat(q).as_matrix()  # scipy: scalar-last (x, y, z, w)
    np.testing.assert_allclose(T[:3, :3], R_ref, atol=1e-12)
    # the camera optical axis in the vehicle frame: forward, pitched ~23 deg down
    np.testing.assert_allclose(T[:3, 2], [0.918, 0.007, -0.397], atol=1e-3)
    np.testing.assert_allclose(T[:3, 3], [3.7484, 0.0, 0.66017], atol=1e-9)
    # a scalar-first reading would give a different, wrong axis
    wrong = Rotation.from_quat(np.roll(q, -1)).as_matrix()
    assert np.abs(wrong[:, 2] - T[:3, 2]).max() > 0.1


# ----------------------------------------------------------------------------
# Projection against the documented formula and OpenCV
# ----------------------------------------------------------------------------


def _random_points(directions, rng, n, theta_max=math.pi):
    d = directions(rng, n, 0.0, theta_max)
    return d * rng.uniform(0.05, 80.0, (n, 1))


def test_project_matches_reference_formula_float64(front_camera, front_reference, directions):
    rng = np.random.default_rng(0)
    pts = _random_points(directions, rng, 20000)
    uv, valid = front_camera.project(t64(pts))
    assert uv.dtype == torch.float64 and uv.shape == (20000, 2)
    assert valid.dtype == torch.bool and valid.shape == (20000,)
    uv_ref, theta, inside = front_reference.project(pts)
    in_fov = theta <= front_camera.theta_max
    np.testing.assert_allclose(npy(uv)[in_fov], uv_ref[in_fov], rtol=0, atol=1e-8)
    expected = inside & in_fov
    keep = ~near_boundary(uv_ref, 1280, 966, 1e-6)
    np.testing.assert_array_equal(npy(valid)[keep], expected[keep])
    # the sample really covers incidence angles beyond 90 degrees inside the image
    assert (expected & (theta > math.pi / 2)).sum() > 100


def test_project_float32_follows_input_dtype(front_camera, front_reference, directions):
    rng = np.random.default_rng(1)
    pts = _random_points(directions, rng, 20000)
    uv, valid = front_camera.project(torch.as_tensor(pts, dtype=torch.float32))
    assert uv.dtype == torch.float32
    uv_ref, theta, inside = front_reference.project(pts.astype(np.float32).astype(np.float64))
    ok = inside & (theta <= front_camera.theta_max)
    np.testing.assert_allclose(npy(uv)[ok], uv_ref[ok], rtol=0, atol=2e-3)
    keep = ~near_boundary(uv_ref, 1280, 966, 1e-2)
    np.testing.assert_array_equal(npy(valid)[keep], ok[keep])


def test_project_batched_shapes(front_camera, front_reference, directions):
    rng = np.random.default_rng(2)
    pts = _random_points(directions, rng, 2 * 3 * 5, theta_max=1.5).reshape(2, 3, 5, 3)
    uv, valid = front_camera.project(t64(pts))
    assert uv.shape == (2, 3, 5, 2) and valid.shape == (2, 3, 5)
    np.testing.assert_allclose(npy(uv), front_reference.project(pts)[0], atol=1e-8)


def test_project_matches_opencv_fisheye(make_calibration, reference_model, directions):
    """radial_poly with k2 = k4 = 0 is OpenCV's fisheye model with f = k1, D = (k3/k1, 0, 0, 0)."""
    k1, k3, aspect = 331.5, 41.25, 1.05
    calib = make_calibration(k1, 0.0, k3, 0.0, 1280, 966, aspect, 3.25, -2.75)
    cam = fisheye(calib)
    rng = np.random.default_rng(3)
    pts = _random_points(directions, rng, 5000, theta_max=math.radians(88))
    cx = 1280 / 2 + 3.25 - 0.5  # OpenCV's principal point uses integer pixel centres too
    cy = 966 / 2 - 2.75 - 0.5
    K = np.array([[k1, 0.0, cx], [0.0, k1 * aspect, cy], [0.0, 0.0, 1.0]])
    D = np.array([k3 / k1, 0.0, 0.0, 0.0])
    uv_cv, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    uv, _ = cam.project(t64(pts))
    np.testing.assert_allclose(npy(uv), uv_cv.reshape(-1, 2), rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------
# Unprojection: every pixel of the real camera, independent root finding
# ----------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 2e-3)])
def test_front_every_pixel_round_trip(front_camera, dtype, tol):
    W, H = 1280, 966
    rays, valid = front_camera.pixel_rays(dtype=dtype)
    assert rays.shape == (H, W, 3) and valid.shape == (H, W)
    assert rays.dtype == dtype and valid.dtype == torch.bool
    assert bool(valid.all()), "every pixel of front.json has a ray inside the monotonic range"
    np.testing.assert_allclose(npy(torch.linalg.norm(rays.double(), dim=-1)), 1.0, atol=10 * torch.finfo(dtype).eps)
    grid = grid_uv(W, H)
    uv, pvalid = front_camera.project(rays)
    assert uv.dtype == dtype
    assert float(np.abs(npy(uv).astype(np.float64) - grid).max()) <= tol
    assert bool(pvalid.all())
    # rays(uv) on the same grid agrees with pixel_rays and round-trips too
    rays2, valid2 = front_camera.rays(torch.as_tensor(grid, dtype=dtype))
    assert rays2.dtype == dtype and bool(valid2.all())
    np.testing.assert_allclose(npy(rays2), npy(rays), atol=50 * torch.finfo(dtype).eps)
    uv2, _ = front_camera.project(rays2)
    assert float(np.abs(npy(uv2).astype(np.float64) - grid).max()) <= tol


@pytest.mark.slow
def test_front_pixel_rays_match_reference_root_finding(front_camera, front_reference):
    rays, _ = front_camera.pixel_rays(dtype=torch.float64)
    ref = front_reference.rays(front_reference.pixel_grid())
    cos = np.clip(np.sum(npy(rays) * ref, axis=-1), -1.0, 1.0)
    angle = np.arccos(cos)
    assert float(angle.max()) < 1e-7  # arccos near 1 amplifies rounding; 1e-7 rad is ~3e-5 px
    np.testing.assert_allclose(npy(rays), ref, atol=1e-9)


@pytest.mark.parametrize("aspect", [1.0, 1.07])
def test_unprojection_theta_is_smallest_positive_root(front_calibration, reference_model, aspect):
    calib = copy.deepcopy(front_calibration)
    calib["intrinsic"]["aspect_ratio"] = aspect
    cam = fisheye(calib)
    ref = reference_model(calib["intrinsic"])
    rng = np.random.default_rng(4)
    uv = np.stack([rng.uniform(-0.5, 1279.5, 200), rng.uniform(-0.5, 965.5, 200)], axis=-1)
    uv[0] = [ref.cx + 1e-3, ref.cy - 2e-3]  # next to the principal point
    rays, valid = cam.rays(t64(uv))
    assert bool(valid.all())
    r = npy(rays)
    theta_code = np.arctan2(np.hypot(r[:, 0], r[:, 1]), r[:, 2])
    phi_code = np.arctan2(r[:, 1], r[:, 0])
    xi, yi = uv[:, 0] - ref.cx, (uv[:, 1] - ref.cy) / aspect
    radius = np.hypot(xi, yi)
    k1, k2, k3, k4 = ref.k
    theta_roots = []
    for rad in radius:  # numpy.roots per sample pixel: the brute-force reference (200 only)
        roots = np.roots([k4, k3, k2, k1, -rad])
        real = roots[np.abs(roots.imag) < 1e-9].real
        theta_roots.append(real[real >= 0].min())
    theta_roots = np.array(theta_roots)
    np.testing.assert_allclose(theta_code, theta_roots, atol=1e-9)
    # rho(theta) = radius, evaluated here
    np.testing.assert_allclose(ref.rho(theta_code), radius, atol=1e-6)
    dphi = np.angle(np.exp(1j * (phi_code - np.arctan2(yi, xi))))
    assert float(np.abs(dphi[radius > 1.0]).max()) < 1e-9
    assert (theta_roots > math.pi / 2).any()


def test_rho_and_theta_from_rho(front_camera, front_reference):
    theta = torch.linspace(0.0, front_camera.theta_max, 1001, dtype=torch.float64)
    rho = front_camera.rho(theta)
    np.testing.assert_allclose(npy(torch.as_tensor(rho)), front_reference.rho(npy(theta)), rtol=1e-13, atol=1e-10)
    radius = torch.as_tensor(front_reference.rho(npy(theta)))
    back = front_camera.theta_from_rho(radius)
    np.testing.assert_allclose(npy(torch.as_tensor(back)), npy(theta), atol=1e-9)


def test_point_pixel_point_round_trip_beyond_90_degrees(front_camera, front_reference, directions):
    rng = np.random.default_rng(5)
    pts = _random_points(directions, rng, 20000, theta_max=math.radians(118))
    uv, valid = front_camera.project(t64(pts))
    v = npy(valid)
    dist = np.linalg.norm(pts, axis=-1)
    back = front_camera.unproject(uv[valid], t64(dist[v]))
    assert back.shape == (int(v.sum()), 3)
    np.testing.assert_allclose(npy(back), pts[v], rtol=0, atol=1e-9 * dist[v].max())
    theta = np.arctan2(np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2])
    assert (v & (theta > math.radians(100))).sum() > 100
    # float32 too, on the same points
    back32 = front_camera.unproject(uv[valid].float(), torch.as_tensor(dist[v], dtype=torch.float32))
    assert back32.dtype == torch.float32
    err = np.linalg.norm(npy(back32) - pts[v], axis=-1) / dist[v]
    assert float(err.max()) < 2e-5


def test_rays_outside_the_image_are_valid_within_the_fov(front_camera, front_reference):
    """rays() validity is the incidence angle only; the image bounds apply to project()."""
    uv = np.array([[-60.0, front_reference.cy], [front_reference.cx, 1000.0], [1300.0, -20.0]])
    rays, valid = front_camera.rays(t64(uv))
    assert bool(valid.all())
    np.testing.assert_allclose(npy(rays), front_reference.rays(uv), atol=1e-9)
    _, pvalid = front_camera.project(rays)
    assert not bool(pvalid.any())


def test_pixel_rays_device_argument_and_cache(front_camera):
    a, va = front_camera.pixel_rays("cpu", torch.float64)
    b, vb = front_camera.pixel_rays(device=torch.device("cpu"), dtype=torch.float64)
    c, _ = front_camera.pixel_rays(dtype=torch.float32)
    assert a.device.type == "cpu" and c.dtype == torch.float32 and a.dtype == torch.float64
    assert torch.equal(a, b) and torch.equal(va, vb)
    np.testing.assert_allclose(npy(c), npy(a), atol=1e-6)


def test_float32_jacobians_are_finite_on_the_axis(front_camera):
    pts = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, -3.0], [1e-20, 0.0, 1.0]], requires_grad=True)
    uv, valid = front_camera.project(pts)
    (uv * valid[:, None]).sum().backward()
    assert bool(torch.isfinite(pts.grad).all())
    uv0 = torch.tensor([[front_camera.cx, front_camera.cy]], dtype=torch.float32, requires_grad=True)
    front_camera.unproject(uv0, torch.tensor([2.0])).sum().backward()
    assert bool(torch.isfinite(uv0.grad).all())


def test_unproject_is_distance_times_ray(front_camera):
    rng = np.random.default_rng(6)
    uv = np.stack([rng.uniform(0, 1279, (4, 7)), rng.uniform(0, 965, (4, 7))], axis=-1)
    d = rng.uniform(0.5, 50.0, (4, 7))
    pts = front_camera.unproject(t64(uv), t64(d))
    rays, _ = front_camera.rays(t64(uv))
    assert pts.shape == (4, 7, 3)
    np.testing.assert_allclose(npy(pts), npy(rays) * d[..., None], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(npy(pts), axis=-1), d, rtol=1e-12)


# ----------------------------------------------------------------------------
# Validity
# ----------------------------------------------------------------------------


def test_origin_is_invalid_and_axis_point_projects_to_principal_point(front_camera):
    uv, valid = front_camera.project(t64([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0]]))
    assert not bool(valid[0])
    assert bool(valid[1])
    np.testing.assert_allclose(npy(uv[1]), [front_camera.cx, front_camera.cy], atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_points_on_the_negative_axis_are_invalid(front_camera, front_reference, dtype):
    """theta -> pi: the image radius tends to rho(pi) (~1547 px for front.json), far outside the image.

    A point on (or within rounding of) the negative optical axis must not be wrapped onto
    the principal point.
    """
    assert front_reference.rho(math.pi) > front_reference.max_image_radius()
    pts = torch.tensor([[0.0, 0.0, -3.0], [1e-17, 0.0, -3.0], [0.0, -1e-20, -1.0], [1e-12, 1e-12, -0.5]], dtype=dtype)
    _, valid = front_camera.project(pts)
    assert not bool(valid.any()), npy(valid)


def test_image_bounds_are_half_pixel_outside_the_centres(front_camera, front_reference):
    W, H = 1280, 966
    cx, cy = front_reference.cx, front_reference.cy
    uv = np.array(
        [
            [-0.49, cy], [-0.51, cy], [W - 0.51, cy], [W - 0.49, cy],
            [cx, -0.49], [cx, -0.51], [cx, H - 0.51], [cx, H - 0.49],
        ]
    )
    expected = np.array([True, False, True, False, True, False, True, False])
    pts = front_reference.rays(uv) * 7.0
    uv_code, valid = front_camera.project(t64(pts))
    np.testing.assert_allclose(npy(uv_code), uv, atol=1e-8)
    np.testing.assert_array_equal(npy(valid), expected)


def test_points_beyond_theta_max_are_never_wrapped(make_calibration, reference_model, directions):
    # rho = 300 t - 9.375 t^4 peaks at t = 2.0 (rho = 450 px), outside this 640x480 image
    # (corner radius 400 px), then falls back: rho(2.8) = 264 px would land inside it.
    calib = make_calibration(300.0, 0.0, 0.0, -9.375, 640, 480)
    cam = fisheye(calib)
    ref = reference_model(calib["intrinsic"])
    assert ref.theta_limit == pytest.approx(2.0, abs=1e-9)
    assert ref.theta_from_radius(np.array(ref.max_image_radius()))[()] <= cam.theta_max <= 2.0 + 1e-6
    rng = np.random.default_rng(7)
    d = directions(rng, 5000, 2.0 + 1e-3, math.pi - 1e-3) * rng.uniform(0.5, 20.0, (5000, 1))
    uv_wrapped, _, inside = ref.project(d)
    assert inside.sum() > 1000  # the naive polynomial would wrap these into the image
    _, valid = cam.project(t64(d))
    assert not bool(valid.any())
    # all pixels of this image are valid (their theta < 2.0)
    _, pvalid = cam.pixel_rays(dtype=torch.float64)
    assert bool(pvalid.all())


def test_pixels_outside_the_image_circle_have_no_ray(make_calibration, reference_model):
    # k1 = 200 px/rad: rho(pi) = 628 px < the corner radius ~800 px of a 1280x966 image
    calib = make_calibration(200.0, 0.0, 0.0, 0.0, 1280, 966)
    cam = fisheye(calib)
    ref = reference_model(calib["intrinsic"])
    rays, valid = cam.pixel_rays(dtype=torch.float64)
    radius = ref.radius(ref.pixel_grid())
    rim = 200.0 * math.pi
    band = np.abs(radius - rim) < 0.5
    np.testing.assert_array_equal(npy(valid)[~band], (radius <= rim)[~band])
    assert (~npy(valid)).sum() > 1000
    # valid rays project back into the image (valid-mask consistency)
    uv, pvalid = cam.project(rays[valid])
    assert bool(pvalid.all())
    g = grid_uv(1280, 966)[npy(valid)]
    assert float(np.abs(npy(uv) - g).max()) < 1e-6


# ----------------------------------------------------------------------------
# Bad calibrations
# ----------------------------------------------------------------------------


def test_non_monotonic_polynomial_inside_image_raises(make_calibration):
    # rho = 300 t - 31.64 t^4 turns over at t = 1.333 rad, rho = 300 px: well inside 1280x966
    with pytest.raises(CalibrationError):
        fisheye(make_calibration(300.0, 0.0, 0.0, -31.64, 1280, 966))


@pytest.mark.parametrize("field", ["k1", "k2", "k3", "k4", "cx_offset", "cy_offset", "aspect_ratio", "width", "height"])
def test_missing_intrinsic_field_is_named(front_calibration, field):
    calib = copy.deepcopy(front_calibration)
    del calib["intrinsic"][field]
    with pytest.raises(CalibrationError, match=field):
        FisheyeCamera.from_woodscape(calib)


@pytest.mark.parametrize("field,value", [("k1", float("nan")), ("k3", float("nan")), ("cx_offset", float("inf")),
                                         ("width", -1280.0), ("height", -5.0), ("width", 0.0),
                                         ("aspect_ratio", float("nan"))])
def test_bad_intrinsic_value_is_named(front_calibration, field, value):
    calib = copy.deepcopy(front_calibration)
    calib["intrinsic"][field] = value
    with pytest.raises(CalibrationError, match=field):
        FisheyeCamera.from_woodscape(calib)


@pytest.mark.parametrize("k4", [1e-300, 5e-324, -1e-200])
def test_tiny_polynomial_coefficients_load(make_calibration, reference_model, directions, k4):
    """A negligible (even subnormal) k4 is a valid calibration: it must load and behave as k4 = 0."""
    calib = make_calibration(320.0, -5.0, 12.0, k4, 640, 480)
    cam = fisheye(calib)
    plain = fisheye(make_calibration(320.0, -5.0, 12.0, 0.0, 640, 480))
    assert cam.theta_max == pytest.approx(plain.theta_max, abs=1e-9)
    pts = t64(_random_points(directions, np.random.default_rng(16), 500))
    np.testing.assert_allclose(npy(cam.project(pts)[0]), npy(plain.project(pts)[0]), atol=1e-9)


def test_calibration_error_is_a_value_error():
    assert issubclass(CalibrationError, ValueError)


def test_bad_file_names_file_and_field(front_calibration, tmp_path: Path):
    calib = copy.deepcopy(front_calibration)
    del calib["intrinsic"]["k2"]
    path = tmp_path / "broken_calibration.json"
    path.write_text(json.dumps(calib), encoding="utf-8")
    with pytest.raises(CalibrationError) as info:
        FisheyeCamera.from_woodscape(path)
    assert "k2" in str(info.value) and "broken_calibration.json" in str(info.value)
    calib = copy.deepcopy(front_calibration)
    calib["intrinsic"]["k1"] = float("nan")
    path2 = tmp_path / "nan_calibration.json"
    path2.write_text(json.dumps(calib), encoding="utf-8")  # json writes NaN as a bare token
    with pytest.raises(CalibrationError) as info:
        FisheyeCamera.from_woodscape(str(path2))
    assert "k1" in str(info.value) and "nan_calibration.json" in str(info.value)


def test_malformed_json_names_file(tmp_path: Path):
    path = tmp_path / "truncated.json"
    path.write_text('{"intrinsic": {"k1": 3', encoding="utf-8")
    with pytest.raises(CalibrationError, match="truncated.json"):
        FisheyeCamera.from_woodscape(path)
    with pytest.raises((CalibrationError, FileNotFoundError), match="does_not_exist.json"):
        FisheyeCamera.from_woodscape(tmp_path / "does_not_exist.json")


# ----------------------------------------------------------------------------
# Jacobians against finite differences (float64)
# ----------------------------------------------------------------------------


def _jacobian_points():
    return t64(
        [
            [0.7, -0.4, 3.0],  # generic
            [2e-5, -3e-5, 2.5],  # next to the optical axis (chi tiny)
            [2.0, 1.0, -0.6],  # theta > 90 degrees
            [-1.5, 0.3, -0.2],  # theta > 90 degrees
            [0.01, 0.02, 0.5],
        ]
    ).requires_grad_(True)


def test_project_gradcheck_points(front_camera):
    pts = _jacobian_points()
    assert torch.autograd.gradcheck(lambda p: front_camera.project(p)[0], (pts,), eps=1e-6, atol=1e-5, rtol=1e-5)


def test_project_jacobian_on_the_optical_axis(front_camera):
    """d(u, v)/d(x, y, z) at (0, 0, z) = [[k1/z, 0, 0], [0, k1 a/z, 0]] (rho/chi -> k1/z); must be finite."""
    z = 2.0
    jac = torch.autograd.functional.jacobian(lambda p: front_camera.project(p)[0], t64([0.0, 0.0, z]))
    k1, a = front_camera.k1, front_camera.aspect_ratio
    np.testing.assert_allclose(npy(jac), [[k1 / z, 0, 0], [0, k1 * a / z, 0]], atol=1e-6)


def test_unproject_gradcheck_uv_and_distance(front_camera):
    cx, cy = front_camera.cx, front_camera.cy
    uv = t64(
        [
            [300.25, 200.75],  # generic
            [cx + 1e-3, cy - 2e-3],  # next to the principal point
            [cx + 700.0, cy + 40.0],  # radius 700 px: theta > 90 degrees
            [20.0, 900.0],  # corner, theta ~ 110 degrees
        ]
    ).requires_grad_(True)
    dist = t64([3.0, 1.5, 10.0, 0.7]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: front_camera.unproject(a, b), (uv, dist), eps=1e-6, atol=1e-6, rtol=1e-5)
    assert torch.autograd.gradcheck(lambda a: front_camera.rays(a)[0], (uv,), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_unproject_jacobian_at_the_principal_point(front_camera):
    """At (cx, cy) the ray is the optical axis and d ray / d u = (1/k1, 0, 0): must be finite."""
    jac = torch.autograd.functional.jacobian(
        lambda uv: front_camera.unproject(uv, t64(2.0)), t64([front_camera.cx, front_camera.cy])
    )
    k1, a = front_camera.k1, front_camera.aspect_ratio
    np.testing.assert_allclose(npy(jac), [[2.0 / k1, 0], [0, 2.0 / (k1 * a)], [0, 0]], atol=1e-6)


# ----------------------------------------------------------------------------
# Resize, crop, WoodScape round trip
# ----------------------------------------------------------------------------


def _assert_transformed_projection(cam, cam2, pts, sx, sy, x0, y0):
    uv, valid = cam.project(t64(pts))
    uv2, valid2 = cam2.project(t64(pts))
    u, v = npy(uv)[:, 0], npy(uv)[:, 1]
    expected = np.stack([sx * (u - x0 + 0.5) - 0.5, sy * (v - y0 + 0.5) - 0.5], axis=-1)
    in_fov = np.arctan2(np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2]) <= cam.theta_max
    np.testing.assert_allclose(npy(uv2)[in_fov], expected[in_fov], atol=1e-8)
    inside = (
        (expected[:, 0] >= -0.5) & (expected[:, 0] <= cam2.width - 0.5)
        & (expected[:, 1] >= -0.5) & (expected[:, 1] <= cam2.height - 0.5)
    )
    keep = ~near_boundary(expected, cam2.width, cam2.height, 1e-6)
    np.testing.assert_array_equal(npy(valid2)[keep], (inside & in_fov)[keep])


@pytest.mark.parametrize("size", [(640, 483), (512, 400), (1000, 966), (333, 250)])
def test_resized_matches_closed_form(front_camera, directions, size):
    W2, H2 = size
    cam2 = front_camera.resized(W2, H2)
    sx, sy = W2 / 1280, H2 / 966
    assert (cam2.width, cam2.height) == (W2, H2)
    assert cam2.cx == pytest.approx(sx * (front_camera.cx + 0.5) - 0.5, abs=1e-10)
    assert cam2.cy == pytest.approx(sy * (front_camera.cy + 0.5) - 0.5, abs=1e-10)
    for k in ("k1", "k2", "k3", "k4"):
        assert getattr(cam2, k) == pytest.approx(sx * getattr(front_camera, k), rel=1e-12)
    assert cam2.aspect_ratio == pytest.approx(front_camera.aspect_ratio * sy / sx, rel=1e-12)
    assert cam2.theta_max == pytest.approx(front_camera.theta_max, abs=1e-9)
    np.testing.assert_allclose(cam2.T_vehicle_camera, front_camera.T_vehicle_camera, atol=0)
    rng = np.random.default_rng(8)
    pts = _random_points(directions, rng, 5000)
    _assert_transformed_projection(front_camera, cam2, pts, sx, sy, 0, 0)
    # pixel rays of the resized camera are the original rays at u = (u' + 0.5)/sx - 0.5
    rays2, valid2 = cam2.pixel_rays(dtype=torch.float64)
    g = grid_uv(W2, H2)
    g0 = np.stack([(g[..., 0] + 0.5) / sx - 0.5, (g[..., 1] + 0.5) / sy - 0.5], axis=-1)
    rays0, _ = front_camera.rays(t64(g0))
    np.testing.assert_allclose(npy(rays2), npy(rays0), atol=1e-10)
    assert bool(valid2.all())


def test_cropped_matches_closed_form(front_camera, directions):
    cam2 = front_camera.cropped(128, 227, 1024, 512)
    assert (cam2.width, cam2.height) == (1024, 512)
    assert cam2.cx == pytest.approx(front_camera.cx - 128, abs=1e-12)
    assert cam2.cy == pytest.approx(front_camera.cy - 227, abs=1e-12)
    for k in ("k1", "k2", "k3", "k4", "aspect_ratio"):
        assert getattr(cam2, k) == pytest.approx(getattr(front_camera, k), rel=1e-12)
    rng = np.random.default_rng(9)
    _assert_transformed_projection(front_camera, cam2, _random_points(directions, rng, 5000), 1.0, 1.0, 128, 227)


def test_paper_crop_then_resize_chain(front_camera, directions):
    """1280x966 -> crop 1024x512 -> resize 512x256: u'' = 0.5 (u - x0 + 0.5) - 0.5."""
    x0, y0 = 128, 227
    cam2 = front_camera.cropped(x0, y0, 1024, 512).resized(512, 256)
    assert (cam2.width, cam2.height) == (512, 256)
    rng = np.random.default_rng(10)
    _assert_transformed_projection(front_camera, cam2, _random_points(directions, rng, 5000), 0.5, 0.5, x0, y0)
    rays, valid = cam2.pixel_rays(dtype=torch.float64)
    assert bool(valid.all())
    uv, _ = cam2.project(rays)
    assert float(np.abs(npy(uv) - grid_uv(512, 256)).max()) < 1e-6


def test_woodscape_dict_round_trip(front_camera, front_calibration, directions):
    d = front_camera.to_woodscape()
    json.dumps(d)  # plain JSON types
    for k in ("k1", "k2", "k3", "k4", "cx_offset", "cy_offset", "aspect_ratio", "width", "height"):
        assert float(d["intrinsic"][k]) == pytest.approx(front_calibration["intrinsic"][k], abs=1e-10), k
    q = np.asarray(d["extrinsic"]["quaternion"], dtype=np.float64)
    q0 = np.asarray(front_calibration["extrinsic"]["quaternion"])
    assert min(np.abs(q - q0).max(), np.abs(q + q0).max()) < 1e-10
    np.testing.assert_allclose(d["extrinsic"]["translation"], front_calibration["extrinsic"]["translation"], atol=1e-12)
    # a cropped + anisotropically resized camera survives the round trip
    cam2 = front_camera.cropped(100, 150, 1000, 700).resized(500, 360)
    d2 = json.loads(json.dumps(cam2.to_woodscape()))
    assert float(d2["intrinsic"]["width"]) == 500 and float(d2["intrinsic"]["height"]) == 360
    assert float(d2["intrinsic"]["cx_offset"]) == pytest.approx(cam2.cx - 250 + 0.5, abs=1e-10)
    cam3 = FisheyeCamera.from_woodscape(d2)
    rng = np.random.default_rng(11)
    pts = t64(_random_points(directions, rng, 3000))
    uv2, v2 = cam2.project(pts)
    uv3, v3 = cam3.project(pts)
    np.testing.assert_allclose(npy(uv3), npy(uv2), atol=1e-9)
    np.testing.assert_array_equal(npy(v3), npy(v2))
    np.testing.assert_allclose(cam3.T_vehicle_camera, front_camera.T_vehicle_camera, atol=1e-12)


# ----------------------------------------------------------------------------
# Property tests over random calibrations
# ----------------------------------------------------------------------------


@st.composite
def calibrations(draw):
    # subnormal coefficients are covered by test_tiny_polynomial_coefficients_load
    k1 = draw(st.floats(200.0, 400.0, allow_subnormal=False))
    k2 = draw(st.floats(-20.0, 20.0, allow_subnormal=False))
    k3 = draw(st.floats(-10.0, 20.0, allow_subnormal=False))
    k4 = draw(st.floats(-2.0, 2.0, allow_subnormal=False))
    # shrink the higher-order terms until rho' >= 0.3 k1 on [0, pi]: monotonic everywhere
    t = np.linspace(0.0, math.pi, 512)
    for _ in range(40):
        if np.min(k1 + 2 * k2 * t + 3 * k3 * t**2 + 4 * k4 * t**3) >= 0.3 * k1:
            break
        k2, k3, k4 = 0.8 * k2, 0.8 * k3, 0.8 * k4
    width = draw(st.integers(64, 1280))
    height = draw(st.integers(48, 1000))
    aspect = draw(st.floats(0.9, 1.1))
    cxo = draw(st.floats(-10.0, 10.0))
    cyo = draw(st.floats(-10.0, 10.0))
    seed = draw(st.integers(0, 2**31 - 1))
    return dict(k1=k1, k2=k2, k3=k3, k4=k4, width=width, height=height, aspect_ratio=aspect,
                cx_offset=cxo, cy_offset=cyo), seed


@PROPERTY
@given(calibrations())
def test_property_projection_and_round_trips(make_calibration, reference_model, directions, drawn):
    params, seed = drawn
    calib = make_calibration(**params)
    cam = fisheye(calib)
    ref = reference_model(calib["intrinsic"])
    W, H = params["width"], params["height"]
    rng = np.random.default_rng(seed)
    assert cam.theta_max <= ref.theta_limit + 1e-9
    # projection == documented formula; validity == in FOV and in image
    pts = _random_points(directions, rng, 2000)
    uv, valid = cam.project(t64(pts))
    uv_ref, theta, inside = ref.project(pts)
    in_fov = theta <= cam.theta_max
    np.testing.assert_allclose(npy(uv)[in_fov], uv_ref[in_fov], atol=1e-8)
    keep = ~near_boundary(uv_ref, W, H, 1e-6)
    np.testing.assert_array_equal(npy(valid)[keep], (inside & in_fov)[keep])
    # pixel -> ray -> pixel
    uv_pix = np.stack([rng.uniform(-0.5, W - 0.5, 2000), rng.uniform(-0.5, H - 0.5, 2000)], axis=-1)
    rays, rvalid = cam.rays(t64(uv_pix))
    radius = ref.radius(uv_pix)
    has_theta = radius <= ref.rho(cam.theta_max)
    band = np.abs(radius - ref.rho(cam.theta_max)) < 1e-6
    np.testing.assert_array_equal(npy(rvalid)[~band], has_theta[~band])
    rv = npy(rvalid)
    uv_back, pvalid = cam.project(rays[rvalid])
    assert float(np.abs(npy(uv_back) - uv_pix[rv]).max(initial=0.0)) <= 1e-6
    assert bool(pvalid.all())
    np.testing.assert_allclose(npy(rays)[rv], ref.rays(uv_pix[rv]), atol=1e-9)
    # point -> pixel -> point
    dist = np.linalg.norm(pts, axis=-1)
    v = npy(valid)
    back = cam.unproject(uv[valid], t64(dist[v]))
    np.testing.assert_allclose(npy(back), pts[v], atol=1e-9 * max(dist.max(), 1.0))


@st.composite
def fov_limited_calibrations(draw):
    """rho turns over at t_m < pi: the image must stay inside rho(t_m) or loading must fail."""
    k1 = draw(st.floats(200.0, 400.0, allow_subnormal=False))
    k2 = draw(st.floats(-10.0, 10.0, allow_subnormal=False))
    k3 = draw(st.floats(-5.0, 5.0, allow_subnormal=False))
    t_m = draw(st.floats(1.7, 3.0))
    k4 = -(k1 + 2 * k2 * t_m + 3 * k3 * t_m**2) / (4 * t_m**3)  # rho'(t_m) = 0
    width = draw(st.integers(64, 1280))
    height = draw(st.integers(48, 1000))
    aspect = draw(st.floats(0.9, 1.1))
    seed = draw(st.integers(0, 2**31 - 1))
    return dict(k1=k1, k2=k2, k3=k3, k4=k4, width=width, height=height, aspect_ratio=aspect,
                cx_offset=draw(st.floats(-5.0, 5.0)), cy_offset=draw(st.floats(-5.0, 5.0))), seed


@PROPERTY
@given(fov_limited_calibrations())
def test_property_fov_limited_calibrations(make_calibration, reference_model, directions, drawn):
    params, seed = drawn
    calib = make_calibration(**params)
    ref = reference_model(calib["intrinsic"])
    rho_peak = float(ref.rho(ref.theta_limit))
    if ref.max_image_radius() > rho_peak * (1 + 1e-6):
        event("rho turns over inside the image: rejected")
        with pytest.raises(CalibrationError):
            fisheye(calib)  # rho turns over inside the image
        return
    assume(ref.max_image_radius() < rho_peak * (1 - 1e-6))
    event("loaded, theta_max < pi")
    cam = fisheye(calib)
    assert cam.theta_max == pytest.approx(ref.theta_limit, abs=1e-6)
    rng = np.random.default_rng(seed)
    pts = _random_points(directions, rng, 2000)
    uv, valid = cam.project(t64(pts))
    uv_ref, theta, inside = ref.project(pts)
    fov = theta <= ref.theta_limit
    np.testing.assert_allclose(npy(uv)[fov], uv_ref[fov], atol=1e-8)
    keep = ~near_boundary(uv_ref, params["width"], params["height"], 1e-6) & (np.abs(theta - ref.theta_limit) > 1e-6)
    np.testing.assert_array_equal(npy(valid)[keep], (inside & fov)[keep])  # beyond t_m: never wrapped
    rays, rvalid = cam.pixel_rays(dtype=torch.float64)
    assert bool(rvalid.all())
    np.testing.assert_allclose(npy(rays), ref.rays(ref.pixel_grid()), atol=1e-9)


@PROPERTY
@given(calibrations(), st.floats(0.2, 2.0), st.floats(0.2, 2.0))
def test_property_resize_and_crop(make_calibration, directions, drawn, fx, fy):
    params, seed = drawn
    cam = fisheye(make_calibration(**params))
    W, H = params["width"], params["height"]
    W2, H2 = max(8, round(W * fx)), max(8, round(H * fy))
    rng = np.random.default_rng(seed)
    pts = _random_points(directions, rng, 1000)
    _assert_transformed_projection(cam, cam.resized(W2, H2), pts, W2 / W, H2 / H, 0, 0)
    x0, y0 = int(rng.integers(0, W // 2)), int(rng.integers(0, H // 2))
    w, h = int(rng.integers(4, W - x0 + 1)), int(rng.integers(4, H - y0 + 1))
    _assert_transformed_projection(cam, cam.cropped(x0, y0, w, h), pts, 1.0, 1.0, x0, y0)


# ----------------------------------------------------------------------------
# Pinhole
# ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pinhole() -> PinholeCamera:
    return PinholeCamera(fx=718.9, fy=712.4, cx=607.2, cy=185.2, width=1242, height=375)


def test_pinhole_project_closed_form_and_opencv(pinhole):
    rng = np.random.default_rng(12)
    pts = np.stack([rng.uniform(-30, 30, 5000), rng.uniform(-10, 10, 5000), rng.uniform(-20, 60, 5000)], axis=-1)
    uv, valid = pinhole.project(t64(pts))
    x, y, z = pts.T
    u = 718.9 * x / z + 607.2
    v = 712.4 * y / z + 185.2
    front = z > 0
    np.testing.assert_allclose(npy(uv)[front], np.stack([u, v], -1)[front], rtol=1e-12, atol=1e-8)
    inside = front & (u >= -0.5) & (u <= 1241.5) & (v >= -0.5) & (v <= 374.5)
    np.testing.assert_array_equal(npy(valid), inside)
    assert inside.sum() > 500 and (~front).sum() > 500
    K = np.array([[718.9, 0, 607.2], [0, 712.4, 185.2], [0, 0, 1.0]])
    uv_cv, _ = cv2.projectPoints(pts[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, None)
    np.testing.assert_allclose(npy(uv)[front], uv_cv.reshape(-1, 2), atol=1e-6)


def test_pinhole_rays_unproject_round_trip(pinhole):
    g = grid_uv(1242, 375)
    rays, valid = pinhole.pixel_rays(dtype=torch.float64)
    assert rays.shape == (375, 1242, 3) and bool(valid.all())
    ref = np.stack([(g[..., 0] - 607.2) / 718.9, (g[..., 1] - 185.2) / 712.4, np.ones(g.shape[:2])], -1)
    ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
    np.testing.assert_allclose(npy(rays), ref, atol=1e-12)
    uv, pvalid = pinhole.project(rays)
    assert float(np.abs(npy(uv) - g).max()) < 1e-8 and bool(pvalid.all())
    rays2, _ = pinhole.rays(t64(g))
    np.testing.assert_allclose(npy(rays2), ref, atol=1e-12)
    d = np.random.default_rng(13).uniform(1, 80, g.shape[:2])
    pts = pinhole.unproject(t64(g), t64(d))
    np.testing.assert_allclose(npy(pts), ref * d[..., None], atol=1e-10)
    rays32, _ = pinhole.pixel_rays(dtype=torch.float32)
    uv32, _ = pinhole.project(rays32)
    assert uv32.dtype == torch.float32 and float(np.abs(npy(uv32) - g).max()) < 2e-3


def test_depth_distance_conversion(pinhole):
    from fdn.geometry.camera import depth_to_distance, distance_to_depth

    rng = np.random.default_rng(14)
    depth = rng.uniform(1.0, 80.0, (2, 1, 375, 1242))
    g = grid_uv(1242, 375)
    scale = np.sqrt(1 + ((g[..., 0] - 607.2) / 718.9) ** 2 + ((g[..., 1] - 185.2) / 712.4) ** 2)
    dist = depth_to_distance(t64(depth), pinhole)
    assert dist.shape == depth.shape
    np.testing.assert_allclose(npy(dist), depth * scale, rtol=1e-12)
    # ||X|| of the unprojected point is the distance; its z is the depth
    pts = pinhole.unproject(t64(g), dist[0, 0])
    np.testing.assert_allclose(npy(pts)[..., 2], depth[0, 0], rtol=1e-12)
    back = distance_to_depth(dist, pinhole)
    np.testing.assert_allclose(npy(back), depth, rtol=1e-12)
    d2 = depth_to_distance(t64(depth[0, 0]), pinhole)  # [H, W] works too
    np.testing.assert_allclose(npy(d2), depth[0, 0] * scale, rtol=1e-12)


def test_pinhole_resize_crop_closed_form(pinhole):
    rng = np.random.default_rng(15)
    pts = np.stack([rng.uniform(-30, 30, 3000), rng.uniform(-10, 10, 3000), rng.uniform(1, 60, 3000)], axis=-1)
    uv, _ = pinhole.project(t64(pts))
    u, v = npy(uv).T
    small = pinhole.resized(640, 192)
    sx, sy = 640 / 1242, 192 / 375
    assert (small.width, small.height) == (640, 192)
    uv2, _ = small.project(t64(pts))
    np.testing.assert_allclose(npy(uv2), np.stack([sx * (u + 0.5) - 0.5, sy * (v + 0.5) - 0.5], -1), atol=1e-8)
    crop = pinhole.cropped(100, 50, 800, 300)
    assert (crop.width, crop.height) == (800, 300)
    uv3, valid3 = crop.project(t64(pts))
    np.testing.assert_allclose(npy(uv3), np.stack([u - 100, v - 50], -1), atol=1e-8)
    e = np.stack([u - 100, v - 50], -1)
    inside = (e[:, 0] >= -0.5) & (e[:, 0] <= 799.5) & (e[:, 1] >= -0.5) & (e[:, 1] <= 299.5)
    np.testing.assert_array_equal(npy(valid3), inside)


def test_pinhole_gradcheck(pinhole):
    pts = t64([[0.5, -0.2, 4.0], [-3.0, 1.0, 10.0]]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: pinhole.project(p)[0], (pts,), eps=1e-6, atol=1e-5)
    uv = t64([[100.5, 20.25], [1200.0, 370.0]]).requires_grad_(True)
    d = t64([3.0, 40.0]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: pinhole.unproject(a, b), (uv, d), eps=1e-6, atol=1e-6)


# Cameras for the kernel / pure-torch equivalence: the real one (theta up to ~2 rad, past
# pi/2, where the kernel's sin/cos reflect), resized to an odd size, a non-square pixel
# with an offset principal point, rho peaking inside the monotonic range (theta_max < pi),
# and an image circle smaller than the image (invalid corners, radii past rho_limit).
KERNEL_CAMERAS = {
    "front": None,
    "front_333x251": (333, 251),
    "aspect_1.07": dict(k1=339.749, k2=-31.988, k3=48.275, k4=-7.201, aspect_ratio=1.07, cx_offset=17.3,
                        cy_offset=-9.1),
    "theta_max_2": dict(k1=300.0, k4=-9.375, width=640, height=480),
    "image_circle": dict(k1=200.0, width=1280, height=966),
}


@pytest.mark.parametrize("case", sorted(KERNEL_CAMERAS))
def test_pixel_rays_kernel_matches_torch_path_and_is_unit(front_calibration, make_calibration, case):
    """The C++ ray table (when built) against the pure-torch path of the same algorithm (rays and
    validity, float64 and float32), and the reference against the documented projection."""
    from fdn.nn import _ext

    spec = KERNEL_CAMERAS[case]
    if spec is None or isinstance(spec, tuple):
        cam = FisheyeCamera.from_woodscape(front_calibration)
        cam = cam.resized(*spec) if spec else cam
    else:
        cam = fisheye(make_calibration(**spec))
    torch_dirs, torch_valid = cam._pixel_rays_torch()
    assert torch_dirs.dtype == torch.float64 and torch_valid.dtype == torch.bool
    assert torch_dirs.shape == (cam.height, cam.width, 3) and torch_valid.shape == (cam.height, cam.width)
    if _ext.available():
        kernel_dirs, kernel_valid = cam._pixel_rays_tensors(torch.float64)
        assert kernel_dirs.dtype == torch.float64
        np.testing.assert_allclose(npy(kernel_dirs), npy(torch_dirs), rtol=0, atol=1e-13)
        assert torch.equal(kernel_valid, torch_valid)
        # float32 is stored from the same float64 arithmetic: exactly the float64 table rounded
        kernel32, valid32 = cam._pixel_rays_tensors(torch.float32)
        assert kernel32.dtype == torch.float32 and torch.equal(kernel32, kernel_dirs.float())
        assert torch.equal(valid32, kernel_valid)
    dirs = npy(torch_dirs)
    assert np.abs(np.linalg.norm(dirs, axis=-1) - 1.0).max() < 1e-12
    # validity: the image radius within rho(theta_max), from the documented formula
    grid = cam.pixel_grid()
    radius = np.hypot(grid[..., 0] - cam.cx, (grid[..., 1] - cam.cy) / cam.aspect_ratio)
    rim = float(cam.rho_numpy(cam.theta_max))
    band = np.abs(radius - rim) < 1e-6
    np.testing.assert_array_equal(npy(torch_valid)[~band], (radius <= rim)[~band])
    if case == "image_circle":
        assert (~npy(torch_valid)).sum() > 1000
    keep = npy(torch_valid)[::7, ::7].reshape(-1)
    uv, _ = cam.project(torch.from_numpy(dirs[::7, ::7].reshape(-1, 3)))
    assert np.abs(uv.numpy()[keep] - grid[::7, ::7].reshape(-1, 2)[keep]).max() < 1e-6


def test_pixel_rays_without_kernel_equal_the_torch_path(front_calibration):
    """With the C++ kernel disabled, pixel_rays is the pure-torch reference (the fallback where
    g++ is missing), in both dtypes."""
    from fdn.nn import _ext

    with _ext.disabled():
        cam = FisheyeCamera.from_woodscape(front_calibration).resized(320, 241)
        rays64, valid64 = cam.pixel_rays(dtype=torch.float64)
        rays32, valid32 = cam.pixel_rays(dtype=torch.float32)
        ref, ref_valid = cam._pixel_rays_torch()
    assert torch.equal(rays64, ref) and torch.equal(valid64, ref_valid)
    assert torch.equal(rays32, ref.float()) and torch.equal(valid32, ref_valid)
