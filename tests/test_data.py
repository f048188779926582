"""fdn.data.snippets: snippets, static filtering, displacement, exact crop/resize, colour jitter, collate.

The sequence folders here are written directly in the WoodScape schema with
numpy (known ramps, speeds and timestamps), so every expectation is computed
independently: closed-form displacement, pixel mapping of a crop + resize,
OpenCV's HSV for the hue jitter.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fdn.config import load_config
from fdn.data.preprocessing import (
    DataError,
    color_jitter,
    resample_nearest,
    sample_jitter_params,
    scaled_crop,
)
from fdn.data.snippets import SnippetDataset, collate_snippets
from fdn.geometry.camera import FisheyeCamera
from fdn.data.subsets import evenly_spaced_items
from fdn.objective.poses import ground_truth_poses, snippet_poses
from fdn.training.train import Trainer

W, H = 160, 120  # recorded size of the fake sequences


def write_sequence(
    folder: Path,
    calibration: dict,
    speeds_kmh: list[float],
    timestamps_us: list[int] | None = None,
    seed: int = 0,
    ramp: bool = False,
) -> Path:
    """A WoodScape-schema sequence folder of random (or ramp) images with the given speeds."""
    rng = np.random.default_rng(seed)
    n = len(speeds_kmh)
    timestamps_us = timestamps_us or [1_000_000 + 100_000 * i for i in range(n)]
    w, h = int(calibration["intrinsic"]["width"]), int(calibration["intrinsic"]["height"])
    for sub in ("rgb", "distance", "dynamic", "vehicle_data"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    (folder / "calibration.json").write_text(json.dumps(calibration))
    poses = []
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    for i in range(n):
        if ramp:
            # R = column ramp, G = row ramp, B = frame: linear, so area resampling keeps it exactly
            rgb = np.stack([uu * (255.0 / (w - 1)), vv * (255.0 / (h - 1)), np.full_like(uu, 20.0 * i)], -1)
            rgb = np.round(rgb).astype(np.uint8)
        else:
            rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / "rgb" / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        dist = (uu + 1000.0 * vv + 1.0).astype(np.float32)  # encodes the source pixel
        dist[0, :] = 0.0  # "no surface" row
        np.save(folder / "distance" / f"{i:06d}.npy", dist)
        cv2.imwrite(str(folder / "dynamic" / f"{i:06d}.png"), np.zeros((h, w), np.uint8))
        (folder / "vehicle_data" / f"{i:06d}.json").write_text(
            json.dumps({"timestamp": int(timestamps_us[i]), "ego_speed": float(speeds_kmh[i]), "yaw_rate": 0.0})
        )
        T = np.eye(4)
        T[0, 3] = 0.1 * i  # camera moves along world x
        poses.append({"frame": i, "T_world_camera": T.tolist(), "T_world_vehicle": T.tolist()})
    (folder / "poses.json").write_text(json.dumps(poses))
    (folder / "meta.json").write_text(json.dumps({"preset": "test", "seed": seed}))
    return folder


@pytest.fixture(scope="module")
def small_calibration(front_json_path):
    """The real front camera resized to the fake recording size, as a WoodScape dict."""
    return FisheyeCamera.from_woodscape(front_json_path).resized(W, H).to_woodscape()


def _cfg(sequences, *overrides):
    cfg = load_config("smoke", [f"data.sequences={json.dumps([str(s) for s in sequences])}", *overrides])
    return cfg


def test_static_snippets_dropped(tmp_path, small_calibration):
    speeds = [10.0, 10.0, 1.0, 10.0, 10.0, 10.0, 10.0]  # frame 2 is static (< 2 km/h)
    seq = write_sequence(tmp_path / "s", small_calibration, speeds)
    ds = SnippetDataset.from_config(_cfg([seq]), augment=False)
    assert ds.num_static_dropped == 3  # windows starting at 0, 1, 2 contain frame 2
    assert [ds[i]["frames"].tolist() for i in range(len(ds))] == [[3, 4, 5], [4, 5, 6]]
    # exactly 2 km/h is moving (threshold is strict: below 2 km/h is static)
    seq2 = write_sequence(tmp_path / "s2", small_calibration, [2.0, 2.0, 2.0])
    assert len(SnippetDataset.from_config(_cfg([seq2]), augment=False)) == 1
    seq3 = write_sequence(tmp_path / "s3", small_calibration, [0.0, 0.0, 0.0, 0.0])
    with pytest.raises(DataError, match="static"):
        SnippetDataset.from_config(_cfg([seq3]), augment=False)


def test_displacement_closed_form(tmp_path, small_calibration):
    speeds = [18.0, 36.0, 54.0]
    stamps = [5_000_000, 5_100_000, 5_250_000]
    seq = write_sequence(tmp_path / "s", small_calibration, speeds, stamps)
    sample = SnippetDataset.from_config(_cfg([seq]), augment=False)[0]
    v = np.array(speeds) / 3.6
    t = np.array(stamps) * 1e-6
    expected = 0.5 * (v[:, None] + v[None, :]) * np.abs(t[None, :] - t[:, None])
    np.testing.assert_allclose(sample["dx"].numpy(), expected, rtol=1e-6, atol=1e-7)
    assert sample["dx"][0, 1].item() == pytest.approx(0.5 * (5.0 + 10.0) * 0.1)  # 0.75 m
    np.testing.assert_allclose(sample["dx_consecutive"].numpy(), [expected[0, 1], expected[1, 2]], rtol=1e-6)
    # ground-truth relative pose T_gt[a, b] = T_a_b: camera b -> camera a (camera moves +0.1 m in x)
    T01 = sample["T_gt"][0, 1].numpy()
    np.testing.assert_allclose(T01[:3, 3], [0.1, 0.0, 0.0], atol=1e-6)
    assert sample["has_pose"]


def test_crop_resize_camera_and_pixels_exact(tmp_path, small_calibration):
    seq = write_sequence(tmp_path / "s", small_calibration, [20.0] * 3, ramp=True)
    cfg = _cfg([seq])  # smoke: crop [128, 64, 1024, 512] of a 1280x966 frame -> 96x64
    ds = SnippetDataset.from_config(cfg, augment=False)
    sample = ds[0]
    # the crop scaled from the 1280x966 reference to 160x120, by hand
    x0, y0 = round(128 * W / 1280), round(64 * H / 966)
    cw, ch = round(1024 * W / 1280), round(512 * H / 966)
    assert scaled_crop(cfg.data, W, H) == ds.sequences[0].crop
    assert (ds.sequences[0].crop.x0, ds.sequences[0].crop.y0, ds.sequences[0].crop.width,
            ds.sequences[0].crop.height) == (x0, y0, cw, ch)  # fmt: skip
    original = FisheyeCamera.from_woodscape(small_calibration)
    expected_camera = original.cropped(x0, y0, cw, ch).resized(96, 64)
    assert sample["camera"] == expected_camera
    # independent check of the pixel mapping: project points with the recorded camera,
    # map the pixels through crop + resize by hand, compare with the network camera
    rng = np.random.default_rng(1)
    pts = torch.as_tensor(rng.normal(size=(200, 3)) + np.array([0, 0, 3.0]), dtype=torch.float64)
    uv, ok = original.project(pts)
    uv_net, ok_net = sample["camera"].project(pts)
    sx, sy = 96 / cw, 64 / ch
    by_hand = torch.stack([sx * (uv[:, 0] - x0 + 0.5) - 0.5, sy * (uv[:, 1] - y0 + 0.5) - 0.5], -1)
    both = ok & ok_net
    assert both.sum() > 50
    torch.testing.assert_close(uv_net[both], by_hand[both], rtol=0, atol=1e-6)
    # the image went through the same mapping: the R/G ramps at output pixel (u', v')
    # equal the ramps at the source pixel (u' + 0.5) / sx - 0.5 + x0 (linear ramps survive area averaging)
    img = sample["images"][0].numpy()
    u_src = (np.arange(96) + 0.5) / sx - 0.5 + x0
    v_src = (np.arange(64) + 0.5) / sy - 0.5 + y0
    np.testing.assert_allclose(img[0, 10, :], u_src * (1.0 / (W - 1)), atol=1.5 / 255)
    np.testing.assert_allclose(img[1, :, 10], v_src * (1.0 / (H - 1)), atol=1.5 / 255)
    assert img.shape == (3, 64, 96) and img.dtype == np.float32 and 0 <= img.min() and img.max() <= 1
    # ground truth: nearest source pixel (value encodes u + 1000 v + 1), 0 kept as "no value"
    d = sample["distance"][0, 0].numpy()
    cols = np.floor((np.arange(96) + 0.5) * cw / 96).astype(int) + x0
    rows = np.floor((np.arange(64) + 0.5) * ch / 64).astype(int) + y0
    np.testing.assert_array_equal(d, (cols[None, :] + 1000.0 * rows[:, None] + 1.0).astype(np.float32))


def test_resample_nearest_centres():
    a = np.arange(12).reshape(3, 4)
    # 4 -> 2 columns: source column floor((u + 0.5) * 4 / 2) = 1, 3
    np.testing.assert_array_equal(resample_nearest(a, 2, 3), a[:, [1, 3]])
    np.testing.assert_array_equal(resample_nearest(a, 8, 3), a[:, [0, 0, 1, 1, 2, 2, 3, 3]])


def test_crop_that_does_not_fit_names_the_field(tmp_path, small_calibration):
    seq = write_sequence(tmp_path / "s", small_calibration, [20.0] * 3)
    cfg = _cfg([seq], "data.crop=[100, 0, 100, 50]", "data.crop_reference=[]")
    with pytest.raises(DataError, match="data.crop"):
        SnippetDataset.from_config(cfg, augment=False)


def test_augmentation_identical_across_frames(tmp_path, small_calibration):
    seq = write_sequence(tmp_path / "s", small_calibration, [20.0] * 5)
    # brightness only: every frame and pixel scaled by the same factor (where nothing clips)
    cfg = _cfg([seq], "data.augmentation_probability=1.0", "data.contrast=0", "data.saturation=0", "data.hue=0")
    ds = SnippetDataset.from_config(cfg, augment=True)
    s = ds[1]
    a, b = s["images_aug"].numpy(), s["images"].numpy()
    ok = (b > 0.05) & (a < 0.999)
    ratio = a[ok] / b[ok]
    assert abs(ratio.mean() - 1.0) > 1e-3  # something was applied
    assert ratio.std() < 2e-6 * ratio.mean() + 1e-6
    # hue only: the same hue shift in every frame, measured with OpenCV's HSV
    cfg = _cfg([seq], "data.augmentation_probability=1.0", "data.brightness=0", "data.contrast=0",
               "data.saturation=0", "data.hue=0.1")  # fmt: skip
    ds = SnippetDataset.from_config(cfg, augment=True)
    s = ds[0]
    shifts = []
    for k in range(3):
        h0 = cv2.cvtColor(s["images"][k].permute(1, 2, 0).numpy(), cv2.COLOR_RGB2HSV)
        h1 = cv2.cvtColor(s["images_aug"][k].permute(1, 2, 0).numpy(), cv2.COLOR_RGB2HSV)
        sat = h0[..., 1] > 0.3
        dh = (h1[..., 0] - h0[..., 0] + 180.0) % 360.0 - 180.0  # degrees
        shifts.append(np.median(dh[sat]))
        assert np.percentile(np.abs(dh[sat] - shifts[-1]), 95) < 1.0
    assert abs(shifts[0]) > 0.5
    np.testing.assert_allclose(shifts, shifts[0], atol=0.2)
    # deterministic per (seed, epoch, index); another epoch draws another jitter
    again = ds[0]["images_aug"]
    torch.testing.assert_close(again, s["images_aug"], rtol=0, atol=0)
    ds.set_epoch(1)
    assert not torch.equal(ds[0]["images_aug"], s["images_aug"])
    # the loss images are never jittered
    torch.testing.assert_close(ds[0]["images"], s["images"], rtol=0, atol=0)


def test_color_jitter_matches_definitions():
    rng = np.random.default_rng(3)
    x = torch.as_tensor(rng.uniform(0.1, 0.9, (2, 3, 8, 8)), dtype=torch.float32)
    gray = 0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]
    p = {"brightness": 1.0, "contrast": 1.0, "saturation": 0.5, "hue": 0.0, "order": [2]}
    torch.testing.assert_close(color_jitter(x, p), (0.5 * x + 0.5 * gray).clamp(0, 1))
    p = {"brightness": 1.0, "contrast": 0.7, "saturation": 1.0, "hue": 0.0, "order": [1]}
    mean = gray.mean(dim=(1, 2, 3), keepdim=True)  # per frame
    torch.testing.assert_close(color_jitter(x, p), ((x - mean) * 0.7 + mean).clamp(0, 1))
    # a full hue turn is the identity
    p = {"brightness": 1.0, "contrast": 1.0, "saturation": 1.0, "hue": 0.5, "order": [3]}
    once = color_jitter(color_jitter(x, p), p)
    torch.testing.assert_close(once, x, atol=1e-5, rtol=0)
    params = sample_jitter_params(np.random.default_rng(0), load_config("smoke").data)
    assert 0.8 <= params["brightness"] <= 1.2 and -0.1 <= params["hue"] <= 0.1
    assert sorted(params["order"]) == [0, 1, 2, 3]


def test_collate_shares_or_lists_cameras(tmp_path, small_calibration):
    s1 = write_sequence(tmp_path / "a", small_calibration, [20.0] * 3, seed=1)
    s2 = write_sequence(tmp_path / "b", small_calibration, [20.0] * 3, seed=2)
    other = json.loads(json.dumps(small_calibration))
    other["intrinsic"]["k1"] *= 1.05
    s3 = write_sequence(tmp_path / "c", other, [20.0] * 3, seed=3)
    ds = SnippetDataset.from_config(_cfg([s1, s2, s3]), augment=False)
    same = collate_snippets([ds[0], ds[1]])
    assert not isinstance(same["camera"], list)
    assert same["images"].shape == (2, 3, 3, 64, 96)
    assert same["dx"].shape == (2, 3, 3) and same["frames"].shape == (2, 3)
    assert same["sequence"] == [str(s1), str(s2)]
    mixed = collate_snippets([ds[0], ds[2]])
    assert isinstance(mixed["camera"], list) and len(mixed["camera"]) == 2
    assert mixed["camera"][1] != mixed["camera"][0]


def test_manifest_split(tmp_path, small_calibration):
    write_sequence(tmp_path / "ds" / "seq_a", small_calibration, [20.0] * 3)
    write_sequence(tmp_path / "ds" / "seq_b", small_calibration, [20.0] * 4)
    (tmp_path / "ds" / "manifest.json").write_text(json.dumps({"splits": {"train": ["seq_a"], "test": ["seq_b"]}}))
    cfg = load_config("smoke", [f"data.dataset={tmp_path / 'ds'}"])
    assert len(SnippetDataset.from_config(cfg)) == 1
    assert len(SnippetDataset.from_config(cfg, split="test")) == 2
    with pytest.raises(DataError, match="val"):
        SnippetDataset.from_config(cfg, split="val")


def _random_poses(n: int, seed: int = 1) -> np.ndarray:
    """n random rigid camera -> world poses [n, 4, 4] (scipy rotations, metres)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(0.0, 3.0, (n, 3))
    return T


def test_ground_truth_is_read_only_when_asked(tmp_path, small_calibration):
    seq = write_sequence(tmp_path / "s", small_calibration, [20.0] * 3)
    plain = SnippetDataset.from_config(_cfg([seq]), augment=False, load_distance=False, load_pose=False)[0]
    assert not plain["has_distance"] and not plain["has_pose"]
    assert not plain["distance"].any()
    assert torch.equal(plain["T_world_camera"], torch.eye(4, dtype=torch.float64).expand(3, 4, 4))
    assert torch.equal(plain["T_gt"], torch.eye(4).expand(3, 3, 4, 4))
    full = SnippetDataset.from_config(_cfg([seq]), augment=False, load_distance=True, load_pose=True)[0]
    assert full["has_distance"] and full["has_pose"] and full["distance"].any()
    # the self-supervised trainer asks for neither
    trainer = Trainer(_cfg([seq], "model.deformable=false"), tmp_path / "run")
    assert not trainer.dataset.load_distance and not trainer.dataset.load_pose
    s = trainer.dataset[0]
    assert not s["has_distance"] and not s["has_pose"]


def test_ground_truth_poses_match_the_objective_composition(tmp_path, small_calibration):
    """poses.json T_world_camera -> the relative poses the objective composes (T_a_b: b -> a)."""
    n = 5
    seq = write_sequence(tmp_path / "s", small_calibration, [20.0] * n)
    T_wc = _random_poses(n)
    (seq / "poses.json").write_text(json.dumps(
        [{"frame": i, "T_world_camera": T_wc[i].tolist(), "T_world_vehicle": T_wc[i].tolist()} for i in range(n)]
    ))  # fmt: skip
    ds = SnippetDataset.from_config(_cfg([seq], "data.snippet_length=5"), augment=False, load_pose=True)
    sample = ds[0]
    assert sample["has_pose"] and sample["T_world_camera"].dtype == torch.float64
    np.testing.assert_array_equal(sample["T_world_camera"].numpy(), T_wc)
    batch = collate_snippets([sample])
    assert batch["T_world_camera"].shape == (1, n, 4, 4)
    gt = ground_truth_poses(batch["T_world_camera"], dtype=torch.float64)
    # independent reference: a world point seen from camera i and from camera j
    X_w = np.array([1.5, -2.0, 7.0, 1.0])
    for i in range(n - 1):
        j = i + 1  # consecutive frames, both directions
        X_i, X_j = np.linalg.inv(T_wc[i]) @ X_w, np.linalg.inv(T_wc[j]) @ X_w
        np.testing.assert_allclose(gt[(j, i)][0].numpy() @ X_i, X_j, atol=1e-10)  # T_j_i: camera i -> camera j
        np.testing.assert_allclose(gt[(i, j)][0].numpy() @ X_j, X_i, atol=1e-10)
        np.testing.assert_allclose(sample["T_gt"][j, i].numpy(), gt[(j, i)][0].numpy(), atol=1e-5)
    # the paper's T_{t->t'} = T_source_target: composing the centre's poses gives every pair
    c = n // 2
    composed = snippet_poses({s: gt[(s, c)] for s in range(n) if s != c}, c)
    assert set(composed) == set(gt)
    for key, T in gt.items():
        np.testing.assert_allclose(composed[key].numpy(), T.numpy(), atol=1e-10, err_msg=str(key))


def test_evenly_spaced_items_keep_the_ends_and_spread_the_rest():
    assert evenly_spaced_items(list(range(10)), 4) == [0, 3, 6, 9]
    assert evenly_spaced_items(list(range(10)), 0) == list(range(10))
    assert evenly_spaced_items(list(range(3)), 5) == [0, 1, 2]
