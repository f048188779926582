"""The central fisheye models (fdn.geometry.central): Kannala-Brandt, unified (Mei), EUCM, double sphere.

References independent of the implementation: OpenCV (``cv2.fisheye`` for Kannala-Brandt;
``cv2.projectPoints`` with radial-tangential distortion for Mei, whose projection is the
pinhole projection of (x, y, z + xi |X|)), the identities between the models (unified xi
= 0 is a pinhole, unified xi is EUCM alpha = xi / (1 + xi), beta = 1 with f / (1 + xi),
double sphere xi = 0 is EUCM beta = 1), the valid-region angles of Usenko et al. (2018)
in closed form, and finite differences for the Jacobians.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from fdn.geometry.camera import CalibrationError, FisheyeCamera, PinholeCamera
from fdn.geometry.central import (CENTRAL_MODELS, CentralCamera, DoubleSphereCamera, ExtendedUnifiedCamera,
                                  KannalaBrandtCamera, UnifiedCamera, fit_kannala_brandt)  # fmt: skip

W, H = 640, 480


def _cameras() -> dict[str, CentralCamera]:
    q, t = [0.5, -0.5, 0.5, -0.5], [3.7, 0.0, 0.66]  # a front camera's extrinsic
    return {
        "kannala_brandt": KannalaBrandtCamera(W, H, 205.0, 204.0, 321.3, 238.7, (0.03, -0.004, 0.0012, -0.0002),
                                              quaternion=q, translation=t),  # fmt: skip
        "unified": UnifiedCamera(W, H, 380.0, 379.0, 318.2, 241.1, {"xi": 1.1, "k1": -0.05, "k2": 0.01,
                                                                   "p1": 0.0008, "p2": -0.0005}),  # fmt: skip
        "eucm": ExtendedUnifiedCamera(W, H, 190.0, 190.5, 320.4, 239.2, (0.62, 1.05)),
        "double_sphere": DoubleSphereCamera(W, H, 150.0, 150.2, 319.8, 240.3, (-0.18, 0.59)),
    }


@pytest.fixture(scope="module", params=list(CENTRAL_MODELS))
def camera(request) -> CentralCamera:
    return _cameras()[request.param]


def _grid(w: int, h: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([u, v], -1)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 2e-3)])
def test_every_valid_pixel_round_trips(camera, dtype, tol):
    rays, valid = camera.pixel_rays(dtype=dtype)
    assert rays.dtype == dtype and valid.float().mean() > 0.5
    np.testing.assert_allclose(torch.linalg.norm(rays[valid].double(), dim=-1).numpy(), 1.0, atol=10 * torch.finfo(dtype).eps)
    uv, pvalid = camera.project(rays[valid])
    assert uv.dtype == dtype and bool(pvalid.all())
    assert float((uv.double() - torch.from_numpy(_grid(W, H))[valid]).abs().max()) <= tol
    # the angle of every valid pixel is within theta_max, and the image reaches theta_image
    theta = np.degrees(camera.pixel_theta()[valid.numpy()])
    assert theta.max() <= math.degrees(camera.theta_max) + 1e-6 and theta.max() == pytest.approx(
        math.degrees(camera.theta_image), abs=0.2) or not bool(valid.all())  # fmt: skip


def test_points_beyond_the_valid_region_are_invalid(camera):
    theta = np.linspace(0.0, math.pi, 721)
    pts = torch.from_numpy(np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], -1))
    small = camera._copy(width=4001, height=4001, cx=2000.0, cy=2000.0)  # an image large enough for every angle
    _, valid = small.project(pts * 5.0)
    inside = theta <= small.theta_max
    assert np.array_equal(valid.numpy(), inside)


def test_kannala_brandt_is_opencv_fisheye():
    cam = _cameras()["kannala_brandt"]
    rng = np.random.default_rng(0)
    theta = rng.uniform(0.0, math.radians(85.0), 500)
    phi = rng.uniform(-math.pi, math.pi, 500)
    pts = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1) * rng.uniform(1, 30, (500, 1))
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    D = np.array([cam.params[k] for k in ("k1", "k2", "k3", "k4")])
    ref, _ = cv2.fisheye.projectPoints(pts[:, None, :], np.zeros(3), np.zeros(3), K, D)
    uv, valid = cam.project(torch.from_numpy(pts))
    keep = valid.numpy()
    assert keep.mean() > 0.9
    np.testing.assert_allclose(uv.numpy()[keep], ref[:, 0][keep], atol=1e-6)
    # and back: cv2.fisheye.undistortPoints gives x / z of the ray
    und = cv2.fisheye.undistortPoints(ref[keep].reshape(-1, 1, 2), K, D, criteria=(3, 100, 1e-14))[:, 0]
    rays, ok = cam.rays(torch.from_numpy(ref[keep, 0]))
    assert bool(ok.all())
    np.testing.assert_allclose((rays[:, :2] / rays[:, 2:]).numpy(), und, atol=1e-7)


def test_mei_is_a_distorted_pinhole_of_the_shifted_point():
    cam = _cameras()["unified"]
    p = cam.params
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(400, 3)) * [1.0, 1.0, 0.4] + [0.0, 0.0, 0.6]
    pts = pts[(pts[:, 2] > -0.3 * np.linalg.norm(pts, axis=1))]
    shifted = pts + np.stack([0 * pts[:, 0], 0 * pts[:, 0], p["xi"] * np.linalg.norm(pts, axis=1)], -1)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    ref, _ = cv2.projectPoints(shifted, np.zeros(3), np.zeros(3), K, np.array([p["k1"], p["k2"], p["p1"], p["p2"]]))
    uv, valid = cam.project(torch.from_numpy(pts))
    keep = valid.numpy()
    assert keep.mean() > 0.5
    np.testing.assert_allclose(uv.numpy()[keep], ref[:, 0][keep], atol=1e-6)


def test_the_models_reduce_to_each_other():
    rng = np.random.default_rng(2)
    pts = torch.from_numpy(rng.normal(size=(300, 3)) * [1, 1, 0.3] + [0, 0, 1.0])
    pin = PinholeCamera(300.0, 310.0, 320.0, 240.0, W, H)
    ucm0 = UnifiedCamera(W, H, 300.0, 310.0, 320.0, 240.0, {"xi": 0.0})
    for a, b in ((pin.project(pts), ucm0.project(pts)),):
        keep = a[1] & b[1]
        np.testing.assert_allclose(a[0][keep].numpy(), b[0][keep].numpy(), atol=1e-9)
    xi, f = 0.8, 400.0
    ucm = UnifiedCamera(W, H, f, f, 320.0, 240.0, {"xi": xi})
    alpha = xi / (1 + xi)
    eucm = ExtendedUnifiedCamera(W, H, f / (1 + xi), f / (1 + xi), 320.0, 240.0, (alpha, 1.0))
    ds0 = DoubleSphereCamera(W, H, f / (1 + xi), f / (1 + xi), 320.0, 240.0, (0.0, alpha))
    (u1, v1), (u2, v2), (u3, v3) = ucm.project(pts), eucm.project(pts), ds0.project(pts)
    assert bool((v1 == v2).all()) and bool((v2 == v3).all())
    np.testing.assert_allclose(u1[v1].numpy(), u2[v1].numpy(), atol=1e-9)
    np.testing.assert_allclose(u2[v1].numpy(), u3[v1].numpy(), atol=1e-9)
    assert ucm.theta_max == pytest.approx(eucm.theta_max, abs=1e-9)


def test_valid_region_angles_are_usenkos_closed_forms():
    # the radius is flat at the boundary, so theta_max is found to ~1e-7 rad
    ucm = UnifiedCamera(W, H, 300.0, 300.0, 320.0, 240.0, {"xi": 1.6})  # xi > 1: w = 1 / xi
    assert ucm.theta_max == pytest.approx(math.acos(-1 / 1.6), abs=1e-6)
    ds = _cameras()["double_sphere"]
    xi, a = ds.params["xi"], ds.params["alpha"]
    w1 = (1 - a) / a
    w2 = (w1 + xi) / math.sqrt(2 * w1 * xi + xi * xi + 1)
    assert ds.theta_max == pytest.approx(math.acos(-w2), abs=1e-6)
    eu = _cameras()["eucm"]
    a, b = eu.params["alpha"], eu.params["beta"]
    w = (1 - a) / a  # z = -w sqrt(beta r^2 + z^2) on the boundary: tan^2 = (1 - w^2) / (w^2 beta), z < 0
    assert eu.theta_max == pytest.approx(math.pi - math.atan(math.sqrt((1 - w * w) / (w * w * b))), abs=1e-6)


def test_project_jacobian_matches_finite_differences(camera):
    rng = np.random.default_rng(3)
    d, ok = camera.rays(torch.from_numpy(rng.uniform([40, 40], [W - 40, H - 40], (20, 2))))
    pts = (d[ok] * torch.from_numpy(rng.uniform(2, 20, (int(ok.sum()), 1)))).detach()
    jac = torch.autograd.functional.jacobian(lambda p: camera.project(p)[0].sum(0), pts)  # [2, N, 3]
    h = 1e-6
    for k in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[k] = h
        fd = (camera.project(pts + e)[0] - camera.project(pts - e)[0]) / (2 * h)
        np.testing.assert_allclose(jac[:, :, k].T.numpy(), fd.numpy(), rtol=1e-5, atol=1e-5)


def test_resize_and_crop_are_exact(camera):
    rng = np.random.default_rng(4)
    d, ok = camera.rays(torch.from_numpy(rng.uniform([20, 20], [W - 20, H - 20], (50, 2))))
    uv, _ = camera.project(d[ok])
    half = camera.resized(W // 2, H // 3)
    uv2, _ = half.project(d[ok])
    np.testing.assert_allclose(uv2[:, 0].numpy(), 0.5 * (uv[:, 0].numpy() + 0.5) - 0.5, atol=1e-9)
    np.testing.assert_allclose(uv2[:, 1].numpy(), (uv[:, 1].numpy() + 0.5) / 3 - 0.5, atol=1e-9)
    crop = camera.cropped(10, 7, 300, 200)
    uv3, _ = crop.project(d[ok])
    np.testing.assert_allclose(uv3.numpy(), uv.numpy() - [10, 7], atol=1e-9)


def test_calibration_dict_round_trips_and_bad_fields_name_themselves(camera):
    data = camera.to_woodscape()
    back = CentralCamera.from_dict(data)
    assert back == camera and back.to_woodscape() == data and type(back) is type(camera)
    if camera.has_extrinsic:
        np.testing.assert_allclose(back.T_vehicle_camera, camera.T_vehicle_camera)
    bad = {**data, "intrinsic": {k: v for k, v in data["intrinsic"].items() if k != "fx"}}
    with pytest.raises(CalibrationError, match="missing field 'intrinsic.fx'"):
        CentralCamera.from_dict(bad, source="cam.json")
    extra = {**data, "intrinsic": {**data["intrinsic"], "zeta": 1.0}}
    with pytest.raises(CalibrationError, match="cam.json: field 'intrinsic.zeta' is not a parameter"):
        CentralCamera.from_dict(extra, source="cam.json")
    with pytest.raises(CalibrationError, match="'intrinsic.model' is 'fancy'"):
        CentralCamera.from_dict({"intrinsic": {**data["intrinsic"], "model": "fancy"}})


def test_parameters_out_of_range_are_refused():
    with pytest.raises(CalibrationError, match="'intrinsic.alpha' must lie in"):
        DoubleSphereCamera(W, H, 150.0, 150.0, 320.0, 240.0, (0.1, 1.4))
    with pytest.raises(CalibrationError, match="'intrinsic.beta' must be positive"):
        ExtendedUnifiedCamera(W, H, 150.0, 150.0, 320.0, 240.0, (0.5, -1.0))
    with pytest.raises(CalibrationError, match="missing field 'intrinsic.xi'"):
        UnifiedCamera(W, H, 150.0, 150.0, 320.0, 240.0, {})


def test_a_kannala_brandt_fit_reproduces_the_woodscape_front_camera(front_camera):
    kb, res = fit_kannala_brandt(front_camera)
    assert isinstance(kb, KannalaBrandtCamera) and (kb.width, kb.height) == (1280, 966)
    assert res["pixels_compared"] == 1280 * 966  # every pixel of the front camera, in both models
    assert res["reprojection_max_px"] < 1.0 and res["ray_angle_max_deg"] < 0.2 and res["ray_angle_median_deg"] < 0.05
    np.testing.assert_allclose(kb.T_vehicle_camera, front_camera.T_vehicle_camera)


KITTI360_IMAGE_02 = """%YAML:1.0
model_type: MEI
camera_name: image_02
image_width: 1400
image_height: 1400
mirror_parameters:
   xi: 2.2134047507854890e+00
distortion_parameters:
   k1: 1.6798235660113681e-02
   k2: 1.6548773243373522e+00
   p1: 4.2223943394772046e-04
   p2: 4.2462134260997584e-04
projection_parameters:
   gamma1: 1.3363220825849971e+03
   gamma2: 1.3357883350012958e+03
   u0: 7.1694323510126321e+02
   v0: 7.0576498308221585e+02
"""


def test_calibration_files_of_every_format(tmp_path):
    from fdn.sources.calibration import load_camera

    k360 = tmp_path / "image_02.yaml"
    k360.write_text(KITTI360_IMAGE_02)
    cam = load_camera(k360)
    assert isinstance(cam, UnifiedCamera) and (cam.width, cam.height) == (1400, 1400) and cam.name == "image_02"
    assert cam.params["xi"] == pytest.approx(2.2134047507854890) and cam.params["k2"] == pytest.approx(1.6548773243373522)
    assert (cam.fx, cam.cx) == pytest.approx((1336.3220825849971, 716.94323510126321))
    assert math.degrees(cam.theta_image) > 90.0  # KITTI-360's side fisheyes see beyond the hemisphere
    # OpenCV fisheye, YAML as cv::FileStorage writes it, and JSON
    kb = _cameras()["kannala_brandt"]
    K = np.array([[kb.fx, 0, kb.cx], [0, kb.fy, kb.cy], [0, 0, 1.0]])
    D = np.array([[kb.params[k] for k in ("k1", "k2", "k3", "k4")]])
    fs = cv2.FileStorage(str(tmp_path / "fisheye.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", W)
    fs.write("image_height", H)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", D)
    fs.release()
    for path in (tmp_path / "fisheye.yaml",):
        got = load_camera(path)
        assert isinstance(got, KannalaBrandtCamera) and got.params == kb.params and (got.fx, got.cy) == (kb.fx, kb.cy)
    (tmp_path / "fisheye.json").write_text(json.dumps({"K": K.tolist(), "D": D[0].tolist(), "width": W, "height": H}))
    assert load_camera(tmp_path / "fisheye.json").params == kb.params
    # the WoodScape layout of any model, and WoodScape's own polynomial
    (tmp_path / "ds.json").write_text(json.dumps(_cameras()["double_sphere"].to_woodscape()))
    assert load_camera(tmp_path / "ds.json") == _cameras()["double_sphere"]
    # bad fields: one line naming the file and the field
    (tmp_path / "bad.yaml").write_text(KITTI360_IMAGE_02.replace("   xi: 2.2134047507854890e+00", "   eta: 1.0"))
    with pytest.raises(CalibrationError, match="bad.yaml: missing field 'mirror_parameters.xi'"):
        load_camera(tmp_path / "bad.yaml")
    (tmp_path / "badk.json").write_text(json.dumps({"K": [[1, 0, 0], [0, 1, 0]], "D": [0, 0, 0, 0], "width": W, "height": H}))
    with pytest.raises(CalibrationError, match="badk.json: field 'camera_matrix' must be 3x3 finite numbers"):
        load_camera(tmp_path / "badk.json")
    (tmp_path / "broken.yaml").write_text("model_type: MEI\nmirror_parameters:\ndistortion_parameters: [\n")
    with pytest.raises(CalibrationError, match="broken.yaml: not a readable YAML calibration"):
        load_camera(tmp_path / "broken.yaml")


def test_front_camera_loads_as_before(front_json_path, front_camera):
    from fdn.sources.calibration import load_camera

    cam = load_camera(front_json_path)
    assert isinstance(cam, FisheyeCamera) and cam == front_camera


def test_eucm_and_double_sphere_follow_usenkos_equations():
    """Projection written out from Usenko et al. (2018), Eqs. (40) (EUCM) and (45)-(46) (double sphere), in numpy."""
    rng = np.random.default_rng(7)
    X = rng.normal(size=(500, 3)) * [1.0, 1.0, 0.5] + [0.0, 0.0, 0.8]
    x, y, z = X.T
    eu, ds = _cameras()["eucm"], _cameras()["double_sphere"]
    a, b = eu.params["alpha"], eu.params["beta"]
    d = np.sqrt(b * (x * x + y * y) + z * z)
    den = a * d + (1 - a) * z
    want = np.stack([eu.fx * x / den + eu.cx, eu.fy * y / den + eu.cy], -1)
    uv, valid = eu.project(torch.from_numpy(X))
    np.testing.assert_allclose(uv.numpy()[valid.numpy()], want[valid.numpy()], rtol=1e-12, atol=1e-9)
    xi, a = ds.params["xi"], ds.params["alpha"]
    d1 = np.sqrt(x * x + y * y + z * z)
    d2 = np.sqrt(x * x + y * y + (xi * d1 + z) ** 2)
    den = a * d2 + (1 - a) * (xi * d1 + z)
    want = np.stack([ds.fx * x / den + ds.cx, ds.fy * y / den + ds.cy], -1)
    uv, valid = ds.project(torch.from_numpy(X))
    assert valid.float().mean() > 0.2
    np.testing.assert_allclose(uv.numpy()[valid.numpy()], want[valid.numpy()], rtol=1e-12, atol=1e-9)
