"""fdn.sources.kitti + the KITTI data path: a tiny raw-KITTI drive written here from scratch.

The drive is an analytic scene (a textured ground plane and a textured wall, seen
by a pinhole camera driving forward at known speeds), so every expectation below
comes from closed forms written in this file: the camera from the numbers written
to calib_cam_to_cam.txt, speed = 3.6 vf, timestamps parsed by numpy's datetime64,
distance = depth |(x, y, 1)|, dx = 0.5 (v_i + v_j) |t_j - t_i|, the Eigen crop
from monodepth2's constants and the metrics through fdn.evaluation.metrics on arrays read
back from disk by hand.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fdn.config import ConfigError, load_config
from fdn.evaluation.metrics import METRIC_NAMES, distance_metrics
from fdn.geometry.camera import CalibrationError, PinholeCamera
from fdn.sources.base import FormatError
from fdn.sources.kitti import DEPTH_DIR, OXTS_FIELDS, KittiDrive, is_kitti_drive, parse_timestamp_us, read_oxts

W, H = 256, 128  # recorded (rectified) size
FX, FY, CX, CY = 118.0, 121.0, 127.3, 60.2  # off-centre principal point: catches half-pixel slips
CAM_HEIGHT = 1.6  # m above the ground
WALL_Z = 22.0  # m, world z of the wall in front of the start position
VF = np.array([8.0, 8.6, 9.1, 9.9, 10.4])  # forward speed, m/s
VL = np.array([0.3, -0.2, 0.1, 0.05, -0.4])  # lateral speed (index 9): a wrong index reads these
DATE, DRIVE = "2011_09_26", "2011_09_26_drive_0001_sync"
# Image timestamps (ns digits chosen so that the microsecond rounding matters and float
# seconds since the epoch would lose the last digit); oxts ones a few ms off.
IMAGE_STAMPS = [
    "2011-09-26 13:02:25.964389445",
    "2011-09-26 13:02:26.068001501",
    "2011-09-26 13:02:26.171603999",
    "2011-09-26 13:02:26.275230500",
    "2011-09-26 13:02:26.378841123",
]
OXTS_STAMPS = [s[:-9] + f"{int(s[-9:]) + 3_000_000:09d}" for s in IMAGE_STAMPS]


def _expected_us(stamp: str) -> int:
    """Independent parse: numpy datetime64 in ns, rounded half-up to microseconds."""
    ns = int(np.datetime64(stamp.replace(" ", "T"), "ns").astype(np.int64))
    return (ns + 500) // 1000


def _albedo(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smooth RGB texture [..., 3] in (0, 1) of surface coordinates a, b (metres)."""
    chans = []
    for k, phase in enumerate((0.0, 1.3, 2.6)):
        chans.append(0.5 + 0.22 * np.sin(2 * np.pi * a / 1.7 + phase) * np.cos(2 * np.pi * b / 1.1 - phase)
                     + 0.12 * np.sin(2 * np.pi * (a + 0.6 * b) / 0.8 + k))  # fmt: skip
    return np.clip(np.stack(chans, -1), 0.0, 1.0)


def _positions() -> np.ndarray:
    """Camera forward position s_k (m): trapezoid rule of VF over the image timestamps."""
    t = np.array([_expected_us(s) for s in IMAGE_STAMPS], dtype=np.float64) / 1e6
    return np.concatenate([[0.0], np.cumsum(0.5 * (VF[1:] + VF[:-1]) * np.diff(t))])


def render_frame(s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scene from forward position s: (rgb uint8 [H, W, 3], depth z [H, W], distance [H, W])."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    dx, dy = (u - CX) / FX, (v - CY) / FY  # ray (dx, dy, 1): depth is the ray parameter
    z_ground = np.where(dy > 1e-9, CAM_HEIGHT / np.maximum(dy, 1e-9), np.inf)
    z_wall = WALL_Z - s
    on_ground = z_ground < z_wall
    depth = np.minimum(z_ground, z_wall)
    x, y = dx * depth, dy * depth
    rgb = np.where(on_ground[..., None], _albedo(x, depth + s), _albedo(x + 50.0, y))
    distance = depth * np.sqrt(dx * dx + dy * dy + 1.0)
    return (rgb * 255 + 0.5).astype(np.uint8), depth, distance


def _calib_text(p_rect_02: str | None = None, s_rect_02: str | None = "2.560000e+02 1.280000e+02") -> str:
    p02 = p_rect_02 if p_rect_02 is not None else (
        f"{FX:e} 0.000000e+00 {CX:e} 4.485728e+01 0.000000e+00 {FY:e} {CY:e} 2.163791e-01 "
        "0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03")  # fmt: skip
    lines = [
        "calib_time: 09-Jan-2012 13:57:47",
        "corner_dist: 9.950000e-02",
        "S_00: 1.392000e+03 5.120000e+02",
        "P_rect_00: 7.0e+02 0.0e+00 6.0e+02 0.0e+00 0.0e+00 7.0e+02 1.7e+02 0.0e+00 0.0e+00 0.0e+00 1.0e+00 0.0e+00",
        "S_02: 1.392000e+03 5.120000e+02",
        "K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0 0 1",
    ]
    if s_rect_02 is not None:
        lines.append(f"S_rect_02: {s_rect_02}")
    lines += [
        "R_rect_02: 1 0 0 0 1 0 0 0 1",
        f"P_rect_02: {p02}",
        "S_rect_03: 1.242000e+03 3.750000e+02",
        "P_rect_03: 7.2e+02 0.0e+00 6.1e+02 -3.4e+02 0.0e+00 7.2e+02 1.7e+02 2.2e+00 0.0e+00 0.0e+00 1.0e+00 2.7e-03",
    ]
    return "\n".join(lines) + "\n"


def write_drive(root: Path, depth_gt: bool = True, seed: int = 0) -> Path:
    """A raw-KITTI-layout drive with len(VF) frames under root; returns the drive folder."""
    rng = np.random.default_rng(seed)
    day = root / DATE
    drive = day / DRIVE
    for sub in ("image_02/data", "oxts/data", "proj_depth/groundtruth/image_02"):
        (drive / sub).mkdir(parents=True, exist_ok=True)
    (day / "calib_cam_to_cam.txt").write_text(_calib_text())
    (drive / "image_02" / "timestamps.txt").write_text("\n".join(IMAGE_STAMPS) + "\n")
    (drive / "oxts" / "timestamps.txt").write_text("\n".join(OXTS_STAMPS) + "\n")
    for k, s in enumerate(_positions()):
        name = f"{k:010d}"
        rgb, depth, _ = render_frame(s)
        cv2.imwrite(str(drive / "image_02" / "data" / f"{name}.png"), rgb[:, :, ::-1])
        oxts = rng.uniform(-1, 1, 30)
        oxts[:3] = (49.0, 8.4, 112.0)
        oxts[6:8] = (VF[k] * 0.6, VF[k] * 0.8)  # vn, ve: the same speed, other axes
        oxts[8], oxts[9] = VF[k], VL[k]
        oxts[25:] = (4, 10, 5, 5, 6)
        (drive / "oxts" / "data" / f"{name}.txt").write_text(" ".join(f"{x:.6f}" for x in oxts) + "\n")
        if depth_gt:
            sparse = np.where(rng.random((H, W)) < 0.4, depth, 0.0)  # lidar-like: 40 % of the pixels
            png = np.round(np.clip(sparse, 0, 80.0) * 256).astype(np.uint16)
            cv2.imwrite(str(drive / "proj_depth" / "groundtruth" / "image_02" / f"{name}.png"), png)
    return drive


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    return write_drive(tmp_path_factory.mktemp("kitti"))


# ----------------------------------------------------------------------------- the reader


def test_reader_camera_speed_timestamps(drive):
    d = KittiDrive(drive)
    assert is_kitti_drive(drive) and d.frames == list(range(len(VF)))
    cam = d.camera
    assert isinstance(cam, PinholeCamera) and (cam.width, cam.height) == (W, H)
    np.testing.assert_array_equal(cam.K, [[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    # projecting a point with the reader's camera = K from P_rect_02 by hand
    X = torch.tensor([[1.5, 0.7, 9.0]], dtype=torch.float64)
    uv, ok = cam.project(X)
    np.testing.assert_allclose(uv[0].numpy(), [FX * 1.5 / 9 + CX, FY * 0.7 / 9 + CY], rtol=0, atol=1e-12)
    assert bool(ok[0])
    assert d.rgb(0).shape == (H, W, 3) and d.rgb(0).dtype == np.uint8
    for k in d.frames:
        vd = d.vehicle(k)
        assert vd["ego_speed"] == pytest.approx(VF[k] * 3.6, abs=1e-9)
        assert isinstance(vd["timestamp"], int) and vd["timestamp"] == _expected_us(IMAGE_STAMPS[k])
    # the rounding and the digits that float seconds would lose
    assert parse_timestamp_us("2011-09-26 13:02:26.068001501") == 1317042146068002
    assert parse_timestamp_us("2011-09-26 13:02:26.171603999") == 1317042146171604
    assert parse_timestamp_us("2011-09-26 13:02:26.378841") == 1317042146378841
    assert parse_timestamp_us("1970-01-01 00:00:00.000000499") == 0


def test_reader_depth_and_distance_ground_truth(drive):
    d = KittiDrive(drive)
    assert d.has_depth and d.ground_truth == "depth"
    _, depth, distance = render_frame(_positions()[2])
    z = d.depth(2)
    hit = z > 0
    assert 0.3 < hit.mean() < 0.5  # the sparse pattern survived, 0 = none
    np.testing.assert_allclose(z[hit], depth[hit], atol=0.5 / 256 + 1e-6)
    dist = d.distance(2)
    assert ((dist > 0) == hit).all()
    # distance = z |(x, y, 1)|: within the PNG's 1/256 m quantisation scaled by the ray length
    np.testing.assert_allclose(dist[hit], distance[hit], rtol=0, atol=0.5 / 256 * 2.0)


def test_malformed_files_name_the_file_and_the_field(tmp_path):
    drive = write_drive(tmp_path / "a", depth_gt=False)
    calib = drive.parent / "calib_cam_to_cam.txt"
    calib.write_text(_calib_text(p_rect_02="7.2e+02 0 6.1e+02 0 0 7.2e+02 1.7e+02 0 0 0 1"))  # 11 numbers
    with pytest.raises(CalibrationError, match=r"calib_cam_to_cam\.txt: line \d+: field 'P_rect_02' needs 12"):
        KittiDrive(drive).camera
    calib.write_text(_calib_text(p_rect_02="7.2e+02 0 6.1e+02 0 0 7.2e+02 x 0 0 0 1 0"))
    with pytest.raises(CalibrationError, match=r"calib_cam_to_cam\.txt: line \d+: field 'P_rect_02' is not"):
        KittiDrive(drive).camera
    calib.write_text(_calib_text(s_rect_02=None))
    with pytest.raises(CalibrationError, match=rf"{calib}: missing field 'S_rect_02'"):
        KittiDrive(drive).camera
    bad = drive / "oxts" / "data" / "0000000001.txt"
    bad.write_text(" ".join(["1.0"] * 29) + "\n")
    with pytest.raises(FormatError, match=rf"{bad}: line 1: expected 30 numbers, got 29"):
        read_oxts(bad)
    bad.write_text(" ".join(["1.0"] * 8 + ["fast"] + ["1.0"] * 21) + "\n")
    with pytest.raises(FormatError, match=rf"{bad}: line 1: field 'vf' \(value 8\) is not a number"):
        KittiDrive(drive).vehicle(1)
    stamps = drive / "image_02" / "timestamps.txt"
    stamps.write_text(IMAGE_STAMPS[0] + "\n2011-09-26 13:02:26,068\n")
    with pytest.raises(FormatError, match=rf"{stamps}: line 2: expected"):
        KittiDrive(drive).vehicle(0)
    with pytest.raises(ConfigError, match="data.format"):
        load_config("kitti", ["data.format=nuscenes"])


def _set_oxts(drive: Path, k: int, **fields: float) -> None:
    p = drive / "oxts" / "data" / f"{k:010d}.txt"
    values = p.read_text().split()
    for name, value in fields.items():
        values[OXTS_FIELDS.index(name)] = f"{value:.6f}"
    p.write_text(" ".join(values) + "\n")


def test_validate_before_work(tmp_path):
    """KittiDrive.validate: image sizes against S_rect_02, timestamps, speeds (what fdn.data.snippets runs first)."""
    drive = write_drive(tmp_path / "a")
    KittiDrive(drive).validate()
    # a standing car's velocity noise reads as 0 km/h; backwards driving is an error naming the file and 'vf'
    _set_oxts(drive, 2, vf=-0.05)
    assert KittiDrive(drive).vehicle(2)["ego_speed"] == 0.0
    KittiDrive(drive).validate()
    _set_oxts(drive, 2, vf=-1.5)
    with pytest.raises(FormatError, match=r"oxts/data/0000000002\.txt: line 1: field 'vf' is -1\.5 m/s: driving backwards"):
        KittiDrive(drive).validate()
    _set_oxts(drive, 2, vf=VF[2])
    # one image of another size: named with the calibration field it contradicts
    img = drive / "image_02" / "data" / "0000000003.png"
    cv2.imwrite(str(img), np.zeros((H, W + 2, 3), np.uint8))
    with pytest.raises(FormatError, match=rf"{img}: image is {W + 2}x{H} but .*calib_cam_to_cam\.txt: field 'S_rect_02'"):
        KittiDrive(drive).validate()
    cv2.imwrite(str(img), render_frame(_positions()[3])[0][:, :, ::-1])
    depth = drive / DEPTH_DIR / "0000000001.png"
    cv2.imwrite(str(depth), np.zeros((H // 2, W // 2), np.uint16))
    with pytest.raises(FormatError, match=rf"{depth}: depth map is {W // 2}x{H // 2}"):
        KittiDrive(drive).validate()
    depth.unlink()
    # duplicate and backwards timestamps, and too few lines
    stamps = drive / "image_02" / "timestamps.txt"
    for lines, match in (
        ([*IMAGE_STAMPS[:2], IMAGE_STAMPS[1], *IMAGE_STAMPS[3:]], r"line 3: field 'timestamp'.*duplicate"),
        ([*IMAGE_STAMPS[:2], IMAGE_STAMPS[0], *IMAGE_STAMPS[3:]], r"line 3: field 'timestamp'.*backwards"),
        (IMAGE_STAMPS[:4], r"no line for frame 4"),
    ):
        stamps.write_text("\n".join(lines) + "\n")
        with pytest.raises(FormatError, match=rf"{stamps}: {match}"):
            KittiDrive(drive).validate()
    # the data path validates before any work
    from fdn.data.snippets import SnippetDataset

    with pytest.raises(FormatError, match=rf"{stamps}"):
        SnippetDataset.from_config(_kitti_cfg(drive), augment=False)


# ----------------------------------------------------------------------------- the data path


def _kitti_cfg(drive: Path, *overrides: str):
    return load_config("kitti", [f"data.sequences={json.dumps([str(drive)])}", "data.width=128", "data.height=64",
                                 "train.batch_size=1", "train.device=cpu", "train.num_workers=0",
                                 "train.progress=false", *overrides])  # fmt: skip


def test_preset_and_snippets(drive):
    from fdn.data.snippets import SnippetDataset

    cfg = load_config("kitti")
    assert cfg.model.output == "depth" and not cfg.model.deformable and cfg.data.format == "kitti"
    assert (cfg.model.min_distance, cfg.model.max_distance) == (0.1, 100.0)
    assert (cfg.data.width, cfg.data.height, cfg.data.crop, cfg.train.batch_size) == (640, 192, [], 12)
    assert (cfg.optim.lr, cfg.optim.lr_final, cfg.optim.final_fraction, cfg.train.epochs) == (1e-4, 1e-5, 0.2, 25)

    for fmt in ("kitti", "auto"):
        ds = SnippetDataset(_kitti_cfg(drive, f"data.format={fmt}").data.sequences,
                            _kitti_cfg(drive, f"data.format={fmt}").data, augment=False)  # fmt: skip
        assert len(ds) == len(VF) - 2
    t_us = np.array([_expected_us(s) for s in IMAGE_STAMPS], dtype=np.int64)
    for index in range(len(ds)):
        sample = ds[index]
        frames = sample["frames"].numpy()
        v, t = VF[frames], t_us[frames]
        expected = 0.5 * (v[:, None] + v[None, :]) * np.abs(t[None, :] - t[:, None]) / 1e6
        np.testing.assert_allclose(sample["dx"].numpy(), expected, rtol=1e-6, atol=1e-6)
        assert sample["images"].shape == (3, 3, 64, 128)
    cam = sample["camera"]
    # a second drive of the same day shares the calibration: one camera object, one batch camera
    import shutil

    from fdn.data.snippets import collate_snippets

    twin = drive.parent / DRIVE.replace("0001", "0002")
    if not twin.exists():
        shutil.copytree(drive, twin)
    both = SnippetDataset([drive, twin], _kitti_cfg(drive).data, augment=False)
    assert both.cameras[0] is both.cameras[1]
    assert collate_snippets([both[0], both[len(both) - 1]])["camera"] is both.cameras[0]
    sx, sy = 128 / W, 64 / H
    assert isinstance(cam, PinholeCamera) and (cam.width, cam.height) == (128, 64)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy],
                               [sx * FX, sy * FY, sx * (CX + 0.5) - 0.5, sy * (CY + 0.5) - 0.5], rtol=0, atol=1e-12)  # fmt: skip
    # the KITTI ground truth becomes distance in the snippets (z |(x, y, 1)|, nearest at pixel centres)
    assert sample["has_distance"]
    d = sample["distance"][1, 0].numpy()
    f = int(frames[1])
    rows = np.floor((np.arange(64) + 0.5) / sy).astype(int)
    cols = np.floor((np.arange(128) + 0.5) / sx).astype(int)
    _, _, dist = render_frame(_positions()[f])
    ref = dist[rows[:, None], cols[None, :]]
    hit = d > 0
    np.testing.assert_allclose(d[hit], ref[hit], atol=0.5 / 256 * 2.0)


def test_depth_network_is_warped_as_distance(drive):
    """The analytic scene, its true depth and the true motion: the trainer's warp of the
    source reproduces the target only because depth becomes distance before warping."""
    from fdn.geometry.warp import inverse_warp
    from fdn.training.train import _depth_to_distance

    cam = KittiDrive(drive).camera
    s = _positions()
    rgb0, depth0, distance0 = render_frame(s[1])
    rgb1, _, _ = render_frame(s[2])
    to_t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).double()  # noqa: E731
    z = to_t(depth0)[None, None]
    np.testing.assert_allclose(_depth_to_distance(z, cam)[0, 0].numpy(), distance0, rtol=1e-12)
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, 2, 3] = -(s[2] - s[1])  # camera 1 -> camera 2: the world moves back by the displacement
    src = to_t(rgb1).permute(2, 0, 1)[None] / 255
    tgt = to_t(rgb0).permute(2, 0, 1)[None] / 255
    near = (z < 8).expand(1, 3, H, W)  # near ground: texture well sampled (no aliasing)
    err_ok, err_bad = [], []
    for dist in (_depth_to_distance(z, cam), z):
        warped, valid = inverse_warp(src, dist, T, cam)
        m = near & valid.expand(1, 3, H, W)
        (err_ok if dist is not z else err_bad).append(float((warped - tgt).abs()[m].mean()))
    assert err_ok[0] < 0.015 and err_bad[0] > 4 * err_ok[0], (err_ok, err_bad)


def test_two_training_steps_are_finite(drive, tmp_path):
    from fdn.training.train import Trainer

    cfg = _kitti_cfg(drive, "train.max_steps=2", "train.epochs=100", "train.log_every=1",
                     "train.image_log_every=0", "data.max_snippets=2")  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "run")
    trainer.train()
    assert len(trainer.history) == 2
    assert all(math.isfinite(h["loss"]) for h in trainer.history), trainer.history


def test_evaluation_compares_depth_with_median_scaling_and_eigen_crop(drive, tmp_path):
    from fdn.training.train import build_networks, save_model_checkpoint
    from fdn_cli.eval import main

    cfg = _kitti_cfg(drive)
    torch.manual_seed(3)
    net, _ = build_networks(cfg)
    net.eval()
    ckpt = tmp_path / "ckpt.pt"
    save_model_checkpoint(ckpt, cfg, net)
    out = tmp_path / "eval"
    assert main(["--checkpoint", str(ckpt), "--data", str(drive), "--out", str(out), "--caps", "80",
                 "--save-predictions", "--pictures", "1", "--device", "cpu"]) == 0  # fmt: skip
    result = json.loads((out / "metrics.json").read_text())
    assert result["median_scaling"] and result["eigen_crop"] and result["quantity"] == "depth"
    assert result["frames"] == len(VF)
    crop = np.zeros((H, W), dtype=bool)  # monodepth2's Garg/Eigen crop, by hand
    crop[int(0.40810811 * H) : int(0.99189189 * H), int(0.03594771 * W) : int(0.96405229 * W)] = True
    per_image = []
    for k, record in enumerate(result["per_image"]):
        seq, frame = record["name"].split("/")
        pred = np.load(out / "predictions" / f"{seq}_{frame}.npy")
        gt = cv2.imread(str(drive / "proj_depth" / "groundtruth" / "image_02" / f"{int(frame):010d}.png"),
                        cv2.IMREAD_UNCHANGED).astype(np.float64) / 256  # fmt: skip
        assert pred.shape == gt.shape == (H, W)
        if k == 0:  # the prediction is the network's DEPTH, upsampled: an independent pipeline
            rgb = cv2.imread(str(drive / "image_02" / "data" / f"{int(frame):010d}.png"))[:, :, ::-1]
            small = cv2.resize(rgb.astype(np.float32) / 255, (128, 64), interpolation=cv2.INTER_AREA)
            with torch.no_grad():
                p = net(torch.from_numpy(small).permute(2, 0, 1)[None])[0]
            up = F.interpolate(p, size=(H, W), mode="bilinear", align_corners=False)[0, 0].numpy()
            np.testing.assert_allclose(pred, up, rtol=1e-5, atol=1e-5)
        sel = crop & (gt > 1e-3) & (gt <= 80)
        scaled = pred * np.median(gt[sel] / pred[sel])
        expected = distance_metrics(scaled, gt, 80.0, valid=crop)
        for key in (*METRIC_NAMES, "count"):
            assert record["metrics"]["80"][key] == pytest.approx(expected[key], rel=1e-5, abs=1e-9), (frame, key)
        per_image.append(expected)
    for key in METRIC_NAMES:
        assert result["metrics"]["80"][key] == pytest.approx(np.mean([m[key] for m in per_image]), rel=1e-5)
    md = (out / "metrics.md").read_text()
    # proj_depth of raw drives is not the paper's split: no paper row beside it (fdn/evaluation/kitti_eigen.py has that)
    assert "Paper (KITTI" not in md and "0.117" not in md and "not comparable" in md
    assert "Eigen crop" in md and "median scaling" in md


def test_trainer_warps_a_depth_network_with_distance(drive, tmp_path, monkeypatch):
    """A depth network predicting z = 5 m everywhere: fdn.training.train hands the warp 5 |(x, y, 1)|, at every
    scale with the rays of that scale's resolution (loss.scale_resolution = "own")."""
    import fdn.objective.objective as objective
    import fdn.training.train as train
    from fdn.data.snippets import collate_snippets

    cfg = _kitti_cfg(drive, "data.max_snippets=1", "data.color_augmentation=false")
    trainer = train.Trainer(cfg, tmp_path / "run")

    class Constant(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> dict[int, torch.Tensor]:
            b, _, h, w = x.shape
            return {s: torch.full((b, 1, h >> s, w >> s), 5.0) for s in range(4)}

    trainer.distance_net = Constant()
    seen: list[torch.Tensor] = []
    real = objective.sample_grid  # every warp of the objective (fdn.objective.objective) starts here

    def spy(distance, T, camera):
        seen.append(distance.detach())
        return real(distance, T, camera)

    monkeypatch.setattr(objective, "sample_grid", spy)
    trainer.compute_losses(collate_snippets([trainer.dataset[0]]))
    sizes = set()
    for d in seen:
        h, w = d.shape[-2:]
        sizes.add((w, h))
        sx, sy = w / W, h / H  # the closed-form resize of K (CONVENTIONS.md)
        fx, fy, cx, cy = sx * FX, sy * FY, sx * (CX + 0.5) - 0.5, sy * (CY + 0.5) - 0.5
        u, v = np.meshgrid(np.arange(float(w)), np.arange(float(h)))
        expected = 5.0 * np.sqrt(((u - cx) / fx) ** 2 + ((v - cy) / fy) ** 2 + 1.0)
        np.testing.assert_allclose(d[0, 0].numpy(), expected, rtol=1e-5)
    assert sizes == {(128 >> s, 64 >> s) for s in range(4)}
