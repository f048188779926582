"""The WoodScape release as published: the synthetic writer (synth/release.py), the reader
(fdn/sources/woodscape_release.py) and the N = 2 training pairs (fdn/data/release.py), end to end
on rendered data with exact ground truth.

References are independent of the reader: the raw JSON files parsed here, the rendered
poses and distance, cv2 reads of the image files, and the photometric error of a
ground-truth warp (which only comes out small when image pairing, per-image calibration
and pose all agree).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fdn.config import ConfigError, DataConfig, load_config
from fdn.data.release import ReleasePairDataset
from fdn.data.snippets import collate_snippets
from fdn.geometry.warp import inverse_warp
from fdn.sources.base import FormatError, MissingDataError
from fdn.sources.woodscape import SequenceFolder
from fdn.sources.woodscape_release import CAMERAS, WoodScapeRelease, read_split_file

SIZE = (128, 96)  # rendered = network size (multiples of 32): no resampling between GT and images


def _config(tmp: Path, frames: int = 3) -> Path:
    p = tmp / "release.toml"
    p.write_text(
        f'frames = {frames}\nsize = "{SIZE[0]}x{SIZE[1]}"\nfps = 10\nshading = "albedo"\n'
        "[splits.train]\ncity = [3]\n[splits.val]\nresidential = [2]\n"
    )
    return p


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    from synth.release import render_release_dataset

    tmp = tmp_path_factory.mktemp("release")
    out = tmp / "ws"
    render_release_dataset(_config(tmp), out, cameras=CAMERAS, progress=False, albedo_samples=4)
    return out


def _data_cfg(**kw) -> DataConfig:
    base = dict(format="woodscape-release", snippet_length=2, crop=[], width=SIZE[0], height=SIZE[1],
                color_augmentation=False)  # fmt: skip
    base.update(kw)
    return DataConfig(**base)


def _json(p: Path) -> dict:
    return json.loads(p.read_text())


# ----------------------------------------------------------------------------- the layout on disk


@pytest.mark.slow
def test_writer_lays_out_the_release_as_published(release: Path) -> None:
    rgb = sorted((release / "rgb_images").iterdir())
    # 2 scenes x 4 cameras x 2 pairs (3 frames)
    assert len(rgb) == 16
    numbers, cams = [], []
    for p in rgb:
        frame, cam = p.stem.split("_")
        numbers.append(int(frame))
        cams.append(cam)
        assert len(frame) == 5
        assert (release / "previous_images" / f"{p.stem}_prev.png").is_file()
        assert (release / "vehicle_data" / "rgb_images" / f"{p.stem}.json").is_file()
        assert (release / "vehicle_data" / "previous_images" / f"{p.stem}.json").is_file()
        assert (release / "calibration_data" / "calibration" / f"{p.stem}.json").is_file()
    assert sorted(set(cams)) == sorted(CAMERAS)
    assert len(set(numbers)) == len(numbers)  # unique across cameras
    assert max(numbers) - min(numbers) + 1 > len(numbers)  # with gaps
    # neighbouring numbers are not one camera's consecutive frames
    assert any(a != b for a, b in zip(cams, cams[1:]))
    # split files in OmniDet's format, disjoint, covering everything
    train = (release / "train.txt").read_text().split()
    val = (release / "val.txt").read_text().split()
    assert not set(train) & set(val) and len(train) + len(val) == 16
    assert all(line.endswith(".png") and line[:5].isdigit() for line in train)


@pytest.mark.slow
def test_reader_pairs_vehicle_data_and_calibration_per_sample(release: Path) -> None:
    ws = WoodScapeRelease(release, release / "train.txt")
    listed = (release / "train.txt").read_text().split()
    assert [f"{s.id}.png" for s in ws.samples] == sorted(listed)
    manifest = {e["id"]: e for e in _json(release / "synthetic" / "manifest.json")["samples"]}
    for s in ws.samples:
        # vehicle data: the two files of this sample, parsed independently
        prev = _json(release / "vehicle_data" / "previous_images" / f"{s.id}.json")
        cur = _json(release / "vehicle_data" / "rgb_images" / f"{s.id}.json")
        dx = 0.5 * (prev["ego_speed"] + cur["ego_speed"]) / 3.6 * (cur["timestamp"] - prev["timestamp"]) / 1e6
        assert ws.displacement(s) == pytest.approx(dx, rel=1e-12)
        assert 0.5 < dx < 1.0  # ~27 km/h over 0.1 s, not the hundreds of metres of unrelated frames
        # against the rendered truth: the rear axle moved that far (straight start of the scene)
        poses = _json(release / "synthetic" / "ground_truth" / "poses" / f"{s.id}.json")
        moved = np.linalg.norm(np.array(poses["T_world_vehicle"])[:3, 3] - np.array(poses["T_world_vehicle_previous"])[:3, 3])
        assert ws.displacement(s) == pytest.approx(moved, rel=2e-3)
        # calibration: this sample's own file, of its camera
        calib = _json(release / "calibration_data" / "calibration" / f"{s.id}.json")
        cam = ws.camera(s)
        assert calib["name"] == s.camera == manifest[s.id]["camera"]
        assert cam.k1 == pytest.approx(calib["intrinsic"]["k1"]) and cam.cx_offset == pytest.approx(calib["intrinsic"]["cx_offset"])
        assert (cam.width, cam.height) == SIZE
        # images: previous and current of the same rendered sequence, frames i-1 and i
        seq = release / "synthetic" / "sequences" / manifest[s.id]["sequence"]
        i0, i1 = manifest[s.id]["frames"]
        assert i1 == i0 + 1
        want_prev = cv2.imread(str(seq / "rgb" / f"{i0:06d}.png"))[:, :, ::-1]
        np.testing.assert_array_equal(ws.rgb(s, previous=True), want_prev)
        np.testing.assert_array_equal(ws.rgb(s), cv2.imread(str(seq / "rgb" / f"{i1:06d}.png"))[:, :, ::-1])
    # the four cameras have four different calibrations
    cams = {s.camera: ws.camera(s).to_woodscape() for s in WoodScapeRelease(release).samples}
    assert len(cams) == 4 and len({json.dumps(c, sort_keys=True) for c in cams.values()}) == 4


def _warp_error(sample: dict, camera=None) -> float:
    """Mean |I_t - warp(I_{t-1})| over valid pixels, with the rendered distance and pose."""
    images, dist, T = sample["images"], sample["distance"], sample["T_gt"]
    cam = camera if camera is not None else sample["camera"]
    # T_gt[0, 1] = T_{t-1}_{t}: current camera -> previous camera (the paper's T_{t->t-1})
    warped, valid = inverse_warp(images[0:1], dist[1:2], T[0, 1][None], cam)
    valid = valid & (dist[1:2] > 0)
    err = (warped - images[1:2]).abs().mean(1, keepdim=True)
    return float(err[valid].mean())


@pytest.mark.slow
def test_pairs_warp_with_their_own_calibration_and_ground_truth(release: Path) -> None:
    ds = ReleasePairDataset(release, _data_cfg(), split="all")
    assert len(ds) == 16 and ds.num_static_dropped == 0
    front = next(ds[i]["camera"] for i in range(len(ds)) if ds[i]["camera_name"] == "FV")
    for i in range(len(ds)):
        s = ds[i]
        assert s["images"].shape == (2, 3, SIZE[1], SIZE[0]) and s["has_distance"] and s["has_pose"]
        # index 0 is previous_images/, index 1 rgb_images/ (read independently here)
        raw = cv2.imread(str(release / "previous_images" / f"{s['sample']}_prev.png"))[:, :, ::-1] / 255.0
        np.testing.assert_allclose(s["images"][0].permute(1, 2, 0).numpy(), raw, atol=1e-6)
        assert s["camera_name"] == s["sample"].split("_")[1] and s["camera"].name == s["camera_name"]
        good = _warp_error(s)
        assert good < 0.05, (s["sample"], good)
        if s["camera_name"] != "FV":
            # the front calibration for another camera (the old reader's bug) warps measurably
            # worse (measured 1.2-2.4x with the stand-in rig)
            assert _warp_error(s, front) > 1.15 * good, s["sample"]
    # the wrong previous image (another sample's) does not warp onto the current one
    a, b = ds[0], ds[1]
    swapped = dict(a, images=torch.stack([b["images"][0], a["images"][1]]))
    assert _warp_error(swapped) > 3 * _warp_error(a)


def _expected_pair_sample(ws: WoodScapeRelease, s, cfg: DataConfig, seed: int, epoch: int, index: int) -> dict:
    """The sample of pair ``s`` computed from the reader and fdn.data.preprocessing directly: what
    ReleasePairDataset produced before it became a ClipDataset (its own __getitem__, step by step)."""
    from fdn.data.preprocessing import (color_jitter, displacement_matrix, network_camera, preprocess_image,
                                        resample_nearest, sample_jitter_params, scaled_crop)  # fmt: skip

    cam = ws.camera(s)
    crop = scaled_crop(cfg, cam.width, cam.height)
    images = torch.stack([preprocess_image(ws.rgb(s, previous), crop, cfg.width, cfg.height) for previous in (True, False)])
    rng = np.random.default_rng([seed, epoch, index])
    images_aug = color_jitter(images, sample_jitter_params(rng, cfg)) if rng.random() < cfg.augmentation_probability else images
    prev, cur = ws.vehicle(s)
    speeds = np.array([prev["ego_speed"], cur["ego_speed"]])
    dx = displacement_matrix(speeds, [prev["timestamp"], cur["timestamp"]])
    maps = []
    for previous in (True, False):
        d = resample_nearest(ws.distance(s, previous)[crop.y0 : crop.y0 + crop.height, crop.x0 : crop.x0 + crop.width],
                             cfg.width, cfg.height)  # fmt: skip
        maps.append(torch.from_numpy(np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32))[None])
    T = np.stack([ws.T_world_camera(s, True), ws.T_world_camera(s, False)])
    return {
        "images": images, "images_aug": images_aug, "dx": dx, "dx_consecutive": dx[0, 1].reshape(1),
        "speed_kmh": torch.as_tensor(speeds, dtype=torch.float32), "camera": network_camera(cam, crop, cfg.width, cfg.height),
        "camera_name": s.camera, "sample": s.id, "sequence": str(ws.image_path(s)),
        "frames": torch.as_tensor([s.number, s.number]), "index": index, "distance": torch.stack(maps),
        "has_distance": True, "T_gt": torch.as_tensor(np.einsum("aij,bjk->abik", np.linalg.inv(T), T), dtype=torch.float32),
        "T_world_camera": torch.as_tensor(T, dtype=torch.float64), "has_pose": True,
    }  # fmt: skip


@pytest.mark.slow
def test_pair_samples_are_the_readers_values_bit_for_bit(release: Path) -> None:
    """A pair through the one snippet __getitem__ (fdn.data.clips) is what the pair dataset produced
    before: same keys in the same order, equal tensors of the same dtype, the same jitter draws."""
    cfg = _data_cfg(crop=[8, 6, 96, 72], width=64, height=32, color_augmentation=True, augmentation_probability=0.7,
                    max_snippets=5)  # fmt: skip
    ds = ReleasePairDataset(release, cfg, split="all", augment=True, seed=11)
    ds.set_epoch(3)
    ws = WoodScapeRelease(release)
    assert len(ds) == 5 and [p[0] for p in ds.pairs] == [ws.samples[i] for i in (0, 4, 8, 11, 15)]  # thinned evenly
    jittered = 0
    for i in range(len(ds)):
        got, want = ds[i], _expected_pair_sample(ws, ds.pairs[i][0], cfg, seed=11, epoch=3, index=i)
        assert list(got) == list(want)
        for key, value in want.items():
            if isinstance(value, torch.Tensor):
                assert got[key].dtype == value.dtype and torch.equal(got[key], value), (i, key)
            else:
                assert got[key] == value, (i, key)
        jittered += not torch.equal(got["images_aug"], got["images"])
    assert 0 < jittered < len(ds)  # both branches of the jitter draw are covered


@pytest.mark.slow
def test_batches_mix_cameras_and_train_on_pairs(release: Path, tmp_path: Path) -> None:
    from fdn.training.train import Trainer

    cfg = load_config("woodscape", [f"data.root={release}", "data.split=train", "data.width=64", "data.height=32",
                                    "data.crop=[]", "model.deformable=false", "train.batch_size=2",
                                    "train.max_steps=1", "train.num_workers=0", "train.progress=false",
                                    "train.device=cpu", "train.image_log_every=0"])  # fmt: skip
    ds = ReleasePairDataset.from_config(cfg, augment=True, load_distance=False)
    assert len(ds) == 8 and {p[0].camera for p in ds.pairs} == set(CAMERAS)
    # the network cameras are each sample's own calibration, resized exactly like its images
    for i in range(len(ds)):
        s = ds[i]
        own = WoodScapeRelease(release).camera(ds.pairs[i][0]).resized(64, 32)
        assert s["camera"] == own and s["images"].shape == (2, 3, 32, 64)
    two = [next(i for i, p in enumerate(ds.pairs) if p[0].camera == c) for c in ("FV", "RV")]
    batch = collate_snippets([ds[i] for i in two])
    assert isinstance(batch["camera"], list) and [c.name for c in batch["camera"]] == ["FV", "RV"]
    assert batch["camera_name"] == ["FV", "RV"]
    # `fdn train --config woodscape data.root=ROOT` reads the release through the same hook
    trainer = Trainer(cfg, tmp_path / "run")
    assert isinstance(trainer.dataset, ReleasePairDataset) and len(trainer.dataset) == 8
    assert not trainer.dataset.load_distance and not trainer.dataset.load_pose  # self-supervised: no ground truth
    record = trainer.train_step(batch)
    # the paper's objective as far as a pair allows: forward, backward, CSDCL, smoothness
    for key in ("photometric_forward", "photometric_backward", "distance_consistency", "smoothness"):
        assert any(key in k for k in record), (key, sorted(record))
    assert np.isfinite(record["loss"])


# ----------------------------------------------------------------------------- errors


@pytest.mark.slow
def test_wrong_layouts_are_clear_errors(release: Path, tmp_path: Path) -> None:
    # the release read as a sequence folder: refused, naming the right format
    with pytest.raises(FormatError, match="woodscape-release"):
        SequenceFolder(release)
    # a sequence folder read as a release: refused, naming the expected layout
    seq = release / "synthetic" / "sequences" / "train" / "city_0003_FV"
    with pytest.raises(MissingDataError, match="previous_images"):
        WoodScapeRelease(seq)
    with pytest.raises(ConfigError, match="snippet_length = 2"):
        ReleasePairDataset(release, _data_cfg(snippet_length=3))


def _copy_release(release: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ws"
    shutil.copytree(release, dst, ignore=shutil.ignore_patterns("synthetic"))
    return dst


@pytest.mark.slow
def test_bad_files_name_the_file_and_the_field(release: Path, tmp_path: Path) -> None:
    ws = _copy_release(release, tmp_path)
    first = sorted((ws / "rgb_images").iterdir())[0].stem
    # missing previous image
    prev = ws / "previous_images" / f"{first}_prev.png"
    prev.rename(prev.with_suffix(".bak"))
    with pytest.raises(MissingDataError, match=f"{first}_prev.png"):
        WoodScapeRelease(ws)
    prev.with_suffix(".bak").rename(prev)
    # a split line in another format
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{first}.png\nrgb_images/0001-FV.png\n")
    with pytest.raises(FormatError, match=r"bad.txt: line 2"):
        read_split_file(bad)
    with pytest.raises(MissingDataError, match="no split file"):
        WoodScapeRelease(ws, "nonexistent")
    # an image of another size than its calibration: found when the dataset opens, before training
    img = ws / "rgb_images" / f"{first}.png"
    keep = img.read_bytes()
    cv2.imwrite(str(img), np.zeros((10, 12, 3), np.uint8))
    with pytest.raises(FormatError, match=f"{first}.png: image is 12x10"):
        ReleasePairDataset(ws, _data_cfg())
    img.write_bytes(keep)
    # time going backwards within a pair
    vd = ws / "vehicle_data" / "previous_images" / f"{first}.json"
    data = _json(vd)
    data["timestamp"] = 10**9
    vd.write_text(json.dumps(data))
    with pytest.raises(FormatError, match="'timestamp'"):
        ReleasePairDataset(ws, _data_cfg())
    data["timestamp"], data["ego_speed"] = 0, "fast"
    vd.write_text(json.dumps(data))
    with pytest.raises(FormatError, match=f"{first}.json: field 'ego_speed'"):
        ReleasePairDataset(ws, _data_cfg())
    # a static pair is dropped, not trained on
    data["ego_speed"] = 1.0
    vd.write_text(json.dumps(data))
    assert ReleasePairDataset(ws, _data_cfg()).num_static_dropped == 1
    # the calibration of another camera
    cal = ws / "calibration_data" / "calibration" / f"{first}.json"
    c = _json(cal)
    c["name"] = "RV" if not first.endswith("RV") else "FV"
    cal.write_text(json.dumps(c))
    with pytest.raises(FormatError, match="field 'name'"):
        ReleasePairDataset(ws, _data_cfg())


def test_cli_writes_the_release_layout(tmp_path: Path) -> None:
    from fdn_cli.synth import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text('frames = 2\nsize = "32x24"\nfps = 10\nshading = "albedo"\n[splits.train]\ncity = [1]\n')
    out = tmp_path / "ws"
    assert main(["dataset", "--config", str(cfg), "--out", str(out), "--layout", "woodscape-release",
                 "--no-progress"]) == 0  # fmt: skip
    ws = WoodScapeRelease(out, out / "train.txt")
    assert [s.camera for s in ws.samples] == ["FV"]
    # a re-run with another camera set replaces the samples (nothing stale stays in rgb_images/)
    assert main(["dataset", "--config", str(cfg), "--out", str(out), "--layout", "woodscape-release",
                 "--cameras", "RV", "--no-progress"]) == 0  # fmt: skip
    assert [s.camera for s in WoodScapeRelease(out).samples] == ["RV"]
    bad = tmp_path / "bad.toml"
    bad.write_text('frames = 2\nsize = "32x24"\nshading = "albedo"\n[splits.train]\nnowhere = [1]\n')
    assert main(["dataset", "--config", str(bad), "--out", str(tmp_path / "x"), "--layout", "woodscape-release",
                 "--no-progress"]) == 2  # fmt: skip
    # a folder holding a release that synth did not write is never written into
    foreign = tmp_path / "real"
    (foreign / "rgb_images").mkdir(parents=True)
    assert main(["dataset", "--config", str(cfg), "--out", str(foreign), "--layout", "woodscape-release",
                 "--no-progress"]) == 2  # fmt: skip
    assert main(["dataset", "--config", str(cfg), "--out", str(out), "--layout", "woodscape-release",
                 "--cameras", "FV,XX", "--no-progress"]) == 2  # fmt: skip


def test_stand_in_rig_looks_where_its_names_say(front_camera) -> None:
    from synth.release import synthetic_rig

    rig = synthetic_rig(front_camera)
    assert rig["FV"] is front_camera
    want = {"FV": (1, 0), "MVL": (0, 1), "MVR": (0, -1), "RV": (-1, 0)}  # ISO 8855: x forward, y left
    for name, cam in rig.items():
        axis = cam.T_vehicle_camera[:3, 2]  # optical axis in the vehicle frame
        horizontal = axis[:2] / np.linalg.norm(axis[:2])
        np.testing.assert_allclose(horizontal, want[name], atol=0.02)
        assert axis[2] < -0.3  # pitched down like the front camera (about 23 degrees)
        assert cam.name == name and (cam.width, cam.height) == (1280, 966)
    # four different intrinsics: mixing them up is visible
    assert len({(c.k1, c.cx_offset, c.cy_offset) for c in rig.values()}) == 4


@pytest.mark.slow
def test_eval_on_a_rendered_release(release: Path, tmp_path: Path, monkeypatch) -> None:
    import fdn.evaluation.release as er
    from fdn.checkpoint import build_networks, save_model_checkpoint
    from fdn_cli.eval import main as eval_main

    cfg = load_config("woodscape", ["data.crop=[]", "data.width=128", "data.height=96", "model.deformable=false"])
    save_model_checkpoint(tmp_path / "ckpt.pt", cfg, build_networks(cfg)[0])
    # a constant prediction: the metrics follow by hand from the rendered distance files
    monkeypatch.setattr(er, "network_predict",
                        lambda predictor, quantity: lambda frames: [torch.full(f.image.shape[1:], 7.0) for f in frames])
    assert eval_main(["--checkpoint", str(tmp_path / "ckpt.pt"), "--data", str(release), "--split", "val",
                      "--out", str(tmp_path / "eval")]) == 0  # fmt: skip
    result = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    ids = [line[:-4] for line in (release / "val.txt").read_text().split()]
    rel = []
    for i in ids:
        g = np.load(release / "synthetic" / "ground_truth" / "distance" / "rgb_images" / f"{i}.npy").astype(np.float64)
        g = g[(g > 1e-3) & (g <= 40.0)]
        rel.append(np.mean(np.abs(g - 7.0) / g))
    assert result["frames"] == len(ids) == 8 and result["split"] == "val"
    assert result["metrics"]["40"]["abs_rel"] == pytest.approx(np.mean(rel), rel=1e-6)
    assert sorted(result["per_camera"]) == sorted(CAMERAS)
    assert "Paper (WoodScape)" in (tmp_path / "eval" / "metrics.md").read_text()


def test_corrupt_rendered_distance_names_the_file(release: Path, tmp_path: Path) -> None:
    """The release's distance reader shares the sequence reader's check (fdn.sources.base.read_distance):
    a negative value is one line naming the file and the count; the renderer's zeros stay valid."""
    ws_dir = tmp_path / "ws"
    shutil.copytree(release, ws_dir)
    ws = WoodScapeRelease(ws_dir)
    s = ws.samples[0]
    p = ws_dir / "synthetic" / "ground_truth" / "distance" / "previous_images" / f"{s.id}.npy"
    d = np.load(p)
    assert (d == 0).any() and ws.distance(s, previous=True).shape == d.shape
    d[:2, :] = -1.0
    np.save(p, d)
    with pytest.raises(FormatError, match=rf"{s.id}\.npy: ground-truth distance has {2 * d.shape[1]} negative of"):
        ws.distance(s, previous=True)
    ws.distance(s)  # the current image's map is untouched
