"""KITTI as released (fdn/evaluation/kitti_eigen.py): tiny folders in the exact raw / depth-benchmark
layouts, a synthetic Velodyne scan whose points are built backwards from the pixels and
depths they must land on (so the expected ground-truth map is known without projecting),
and the monodepth2 evaluation protocol recomputed by hand."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fdn.errors import UserError
from fdn.evaluation.kitti_eigen import evaluate_split
from fdn.evaluation.report import kitti_markdown
from fdn.sources.kitti_eigen import KittiEigenSplit, read_test_files, velodyne_depth_map
from fdn.sources.base import FormatError, MissingDataError

W, H = 64, 40
DATE = "2011_09_26"
DRIVES = ("2011_09_26_drive_0002_sync", "2011_09_26_drive_0009_sync")
FX, FY, CX, CY = 50.0, 48.0, 31.2, 19.7
P_RECT_02 = np.array([[FX, 0, CX, 44.857], [0, FY, CY, 0.2164], [0, 0, 1, 2.7e-3]])
R_RECT_00 = Rotation.from_euler("xyz", [0.3, -0.5, 0.2], degrees=True).as_matrix()
# velodyne (x forward, y left, z up) -> camera 0 (x right, y down, z forward), slightly off-axis
R_VELO = Rotation.from_euler("xyz", [1.0, -0.7, 0.4], degrees=True).as_matrix() @ np.array(
    [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]
)
T_VELO = np.array([0.04, -0.076, -0.27])


def _velo_to_image() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_VELO, T_VELO
    R = np.eye(4)
    R[:3, :3] = R_RECT_00
    return P_RECT_02 @ R @ T  # [3, 4]


def _point_at(u: float, v: float, x: float) -> np.ndarray:
    """The velodyne point with forward coordinate x that projects to image position (u, v)."""
    M = _velo_to_image()
    A = np.stack([M[:, 1], M[:, 2], -np.array([u, v, 1.0])], axis=1)
    y, z, _ = np.linalg.solve(A, -(M[:, 0] * x + M[:, 3]))
    return np.array([x, y, z, 0.5])


def _scan(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points and the depth map the export must make of them (0 = none)."""
    expected = np.zeros((H, W), np.float32)
    points = []
    pixels = rng.choice(W * H, 60, replace=False)
    for k in pixels:
        r, c = divmod(int(k), W)
        d = float(rng.uniform(2.0, 60.0))
        # the export's pixel is round(u) - 1: aim at u = c + 1 (+ under half a pixel)
        points.append(_point_at(c + 1 + rng.uniform(-0.3, 0.3), r + 1 + rng.uniform(-0.3, 0.3), d))
        expected[r, c] = d
    r, c = int(pixels[0]) // W, int(pixels[0]) % W
    points.append(_point_at(c + 1.1, r + 0.9, expected[r, c] + 5.0))  # farther, same pixel: not kept
    points.append(_point_at(c + 0.8, r + 1.2, expected[r, c] - 1.0))  # nearer: kept
    expected[r, c] -= 1.0
    r2, c2 = divmod(int(pixels[1]), W)
    points.append(_point_at(c2 + 1, r2 + 1, -4.0))  # behind the sensor (x < 0) on a measured pixel: dropped
    points.append(_point_at(W + 1.0, 10.0, 9.0))  # right of the image: dropped
    points.append(_point_at(0.2, 10.0, 9.0))  # round(0.2) - 1 = -1: dropped
    return np.asarray(points, np.float32), expected


def _write_calib(day: Path) -> None:
    fmt = lambda a: " ".join(f"{x:.12e}" for x in np.ravel(a))  # noqa: E731
    day.mkdir(parents=True, exist_ok=True)
    (day / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
        f"R_rect_00: {fmt(R_RECT_00)}\nP_rect_00: {fmt(np.hstack([P_RECT_02[:, :3], np.zeros((3, 1))]))}\n"
        f"S_rect_02: {W:.6e} {H:.6e}\nR_rect_02: {fmt(np.eye(3))}\nP_rect_02: {fmt(P_RECT_02)}\n"
    )
    (day / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {fmt(R_VELO)}\nT: {fmt(T_VELO)}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n"
    )


@pytest.fixture
def kitti(tmp_path: Path) -> dict:
    rng = np.random.default_rng(3)
    raw, bench = tmp_path / "raw", tmp_path / "data_depth_annotated"
    _write_calib(raw / DATE)
    lines, truth = [], {}
    for drive, frame, sub in ((DRIVES[0], 69, "train"), (DRIVES[0], 54, "train"), (DRIVES[1], 16, "val")):
        d = raw / DATE / drive
        for sub_dir in ("image_02/data", "velodyne_points/data"):
            (d / sub_dir).mkdir(parents=True, exist_ok=True)
        name = f"{frame:010d}"
        cv2.imwrite(str(d / "image_02" / "data" / f"{name}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        points, expected = _scan(rng)
        points.tofile(d / "velodyne_points" / "data" / f"{name}.bin")
        # the benchmark's denser map, in its own tree (train/ or val/ by drive)
        dense = np.where(rng.random((H, W)) < 0.5, rng.uniform(1.0, 90.0, (H, W)), 0.0)
        png = bench / sub / drive / "proj_depth" / "groundtruth" / "image_02" / f"{name}.png"
        png.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(png), np.round(dense * 256).astype(np.uint16))
        lines.append(f"{DATE}/{drive} {name} l")
        truth[(drive, frame)] = (expected, np.round(dense * 256) / 256)
    split = tmp_path / "test_files.txt"
    split.write_text("\n".join(lines) + "\n")
    return {"raw": raw, "bench": bench, "split": split, "truth": truth}


def test_velodyne_projection_follows_the_export(kitti) -> None:
    rng = np.random.default_rng(11)
    points, expected = _scan(rng)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_VELO, T_VELO
    got = velodyne_depth_map(points, T, R_RECT_00, P_RECT_02, W, H)
    assert got.dtype == np.float32 and got.shape == (H, W)
    np.testing.assert_array_equal(got, expected)
    # through the files: calibration parsed from the two calib files of the date folder
    split = KittiEigenSplit(kitti["raw"], "eigen", kitti["split"])
    for it in split.items:
        np.testing.assert_array_equal(split.ground_truth(it), kitti["truth"][(it.drive, it.frame)][0])


def _crop(h: int, w: int) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[int(0.40810811 * h) : int(0.99189189 * h), int(0.03594771 * w) : int(0.96405229 * w)] = True
    return m


def _by_hand(gts: list[np.ndarray], masks: list[np.ndarray], preds: list[np.ndarray]) -> dict[str, float]:
    """monodepth2's protocol written out: ratio median(gt) / median(pred), clamp, means over images."""
    rows = []
    for gt, mask, pred in zip(gts, masks, preds):
        g, p = gt[mask].astype(np.float64), pred[mask].astype(np.float64)
        p = np.clip(p * (np.median(g) / np.median(p)), 1e-3, 80.0)
        thresh = np.maximum(g / p, p / g)
        rows.append([np.mean(np.abs(g - p) / g), np.mean((g - p) ** 2 / g), np.sqrt(np.mean((g - p) ** 2)),
                     np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)), np.mean(thresh < 1.25),
                     np.mean(thresh < 1.25**2), np.mean(thresh < 1.25**3)])  # fmt: skip
    return dict(zip(("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"), np.mean(rows, axis=0)))


# a prediction at the ground truth's size (no resampling), varying across the image
_RAMP = (5.0 + 0.3 * np.arange(W)[None, :] + 0.1 * np.arange(H)[:, None]).astype(np.float32)


def test_eigen_protocol_crop_median_scaling_and_report(kitti) -> None:
    split = KittiEigenSplit(kitti["raw"], "eigen", kitti["split"])
    gts = [kitti["truth"][(it.drive, it.frame)][0] for it in split.items]
    masks = [(g > 1e-3) & (g < 80) & _crop(H, W) for g in gts]
    # a constant of another size (resized to the ground truth's), then a varying one
    res = evaluate_split(split, lambda rgb, it: np.full((24, 80), 7.0, np.float32))
    for k, v in _by_hand(gts, masks, [np.full((H, W), 7.0)] * 3).items():
        assert res["metrics"][k] == pytest.approx(v, rel=1e-9), k
    ramp = evaluate_split(split, lambda rgb, it: _RAMP)
    for k, v in _by_hand(gts, masks, [_RAMP] * 3).items():
        assert ramp["metrics"][k] == pytest.approx(v, rel=1e-5), k
    assert res["images"] == 3 and res["standard_images"] == 697
    # a prediction equal to the ground truth up to scale is exact after median scaling
    exact = evaluate_split(split, lambda rgb, it: 3.0 * np.where(kitti["truth"][(it.drive, it.frame)][0] > 0,
                                                              kitti["truth"][(it.drive, it.frame)][0], 1.0))  # fmt: skip
    assert exact["metrics"]["abs_rel"] < 1e-6 and exact["metrics"]["a1"] == 1.0
    text = kitti_markdown(res)
    assert "eigen (Velodyne" in text and "| 3 |" in text and "Paper" in text and "0.117" in text
    assert "not the same set" in text


def test_eigen_benchmark_reads_the_separate_tree_without_crop(kitti) -> None:
    with pytest.raises(MissingDataError, match="data_depth_annotated|--benchmark"):
        KittiEigenSplit(kitti["raw"], "eigen_benchmark", kitti["split"])  # not merged into raw
    split = KittiEigenSplit(kitti["raw"], "eigen_benchmark", kitti["split"], benchmark=kitti["bench"])
    res = evaluate_split(split, lambda rgb, it: _RAMP)
    gts = [kitti["truth"][(it.drive, it.frame)][1] for it in split.items]
    want = _by_hand(gts, [g > 0 for g in gts], [_RAMP] * 3)  # every pixel with ground truth, beyond 80 m too
    for k, v in want.items():
        assert res["metrics"][k] == pytest.approx(v, rel=1e-6), k
    text = kitti_markdown(res)
    assert "eigen_benchmark" in text and "652" in text
    assert "| Paper" not in text and "no paper figure" in text


def test_bad_split_files_and_missing_files_name_them(kitti, tmp_path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{DATE}/{DRIVES[0]} 0000000069 l\n{DATE}/{DRIVES[0]} 0000000054 r\n")
    with pytest.raises(FormatError, match=r"bad.txt: line 2: side 'r'"):
        read_test_files(bad)
    bad.write_text(f"{DATE}/{DRIVES[0]} 0000000099 l\n")
    with pytest.raises(MissingDataError, match=r"0000000099.png: image not found \(.*bad.txt: line 1\)"):
        KittiEigenSplit(kitti["raw"], "eigen", bad)
    (kitti["raw"] / DATE / DRIVES[1] / "velodyne_points" / "data" / "0000000016.bin").unlink()
    with pytest.raises(MissingDataError, match="0000000016.bin: Velodyne scan not found"):
        KittiEigenSplit(kitti["raw"], "eigen", kitti["split"])
    with pytest.raises(UserError, match="unknown KITTI split"):
        KittiEigenSplit(kitti["raw"], "eigen_full", kitti["split"])


def test_checkpoint_evaluation_end_to_end(kitti, tmp_path) -> None:
    from fdn.checkpoint import build_networks, save_model_checkpoint
    from fdn.config import load_config
    from fdn.evaluation.kitti_eigen import evaluate_checkpoint
    from fdn_cli.eval import main

    cfg = load_config("kitti", ["data.width=64", "data.height=32", "train.device=cpu"])
    net, _ = build_networks(cfg)
    save_model_checkpoint(tmp_path / "ckpt.pt", cfg, net)
    res = evaluate_checkpoint(tmp_path / "ckpt.pt", kitti["raw"], "eigen", kitti["split"], device="cpu")
    assert res["images"] == 3 and all(np.isfinite(v) for v in res["metrics"].values())
    # through `fdn eval --kitti-split`
    assert main(["--checkpoint", str(tmp_path / "ckpt.pt"), "--data", str(kitti["raw"]), "--kitti-split", "eigen_benchmark",
                 "--split-file", str(kitti["split"]), "--benchmark", str(kitti["bench"]), "--device", "cpu",
                 "--out", str(tmp_path / "out")]) == 0  # fmt: skip
    assert "eigen_benchmark" in (tmp_path / "out" / "metrics.md").read_text()
