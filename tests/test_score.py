"""fdn score (fdn.evaluation.score) and the frozen suites (synth.suite).

The scorer is checked against fdn eval itself: predictions written by ``fdn eval
--save-predictions`` and by ``fdn predict`` (full frames), and z-depth converted from
them with the closed form depth = distance cos(theta), score the numbers fdn eval
reports to 1e-6. Every bad-prediction case has its own one-line report.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fdn.checkpoint import build_networks, save_model_checkpoint
from fdn.config import load_config
from fdn.data.preprocessing import scaled_crop
from fdn.errors import UserError
from fdn.evaluation.evaluate import evaluate
from fdn.evaluation.score import score
from fdn.geometry.camera import FisheyeCamera
from fdn.inference import Predictor
from fdn_cli.score import main as score_main


@pytest.fixture(scope="module")
def evaluated(dataset, tmp_path_factory):
    """A random tiny network's checkpoint, its fdn eval result and predictions, and its crop."""
    cfg = load_config("smoke", ["model.deformable=false", f"data.dataset={dataset}"])
    torch.manual_seed(3)
    net, _ = build_networks(cfg)
    tmp = tmp_path_factory.mktemp("score")
    save_model_checkpoint(tmp / "ckpt.pt", cfg, net)
    res = evaluate(tmp / "ckpt.pt", dataset, "test", tmp / "eval", pictures=0, device="cpu", save_predictions=True)
    cam = FisheyeCamera.from_woodscape(dataset / "test_a" / "calibration.json")
    c = scaled_crop(cfg.data, cam.width, cam.height)
    return tmp, res, f"{c.x0},{c.y0},{c.width},{c.height}"


def _close(a: dict, b: dict) -> None:
    for cap in ("80", "40", "30"):
        for k, v in b["metrics"][cap].items():
            assert a["metrics"][cap][k] == pytest.approx(v, rel=1e-6, abs=1e-9), (cap, k)


def test_score_of_eval_predictions_is_fdn_eval(dataset, evaluated):
    tmp, res, crop = evaluated
    got = score(dataset, tmp / "eval" / "predictions", crop=crop, baselines=False)
    assert got["complete"] and got["frames"] == res["frames"] == 8 and got["problems"] == []
    assert got["region"]["matched"] == {"region": 8}
    _close(got, res)
    assert got["scale_ratio"] == pytest.approx(res["scale_ratio"], rel=1e-6)
    for kind in ("by_distance", "by_theta"):
        assert [b["pixels"] for b in got["bands"][kind]] == [b["pixels"] for b in res["bands"][kind]]
        assert [b["abs_rel"] for b in got["bands"][kind]] == pytest.approx([b["abs_rel"] for b in res["bands"][kind]])


def test_full_frame_predictions_and_z_depth_score_the_same(dataset, evaluated, tmp_path):
    tmp, res, crop = evaluated
    for seq in ("test_a", "test_b"):
        cam = FisheyeCamera.from_woodscape(dataset / seq / "calibration.json")
        predictor = Predictor(tmp / "ckpt.pt", cam, device="cpu")
        rays = cam.pixel_rays("cpu", dtype=torch.float64)[0][..., 2].numpy()  # cos(theta) of every pixel
        for f in range(4):
            rgb = cv2.imread(str(dataset / seq / "rgb" / f"{f:06d}.png"))[:, :, ::-1]
            distance = predictor.predict(np.ascontiguousarray(rgb))
            (tmp_path / "dist" / seq).mkdir(parents=True, exist_ok=True)
            (tmp_path / "depth" / seq).mkdir(parents=True, exist_ok=True)
            np.save(tmp_path / "dist" / seq / f"{f:06d}.npy", distance)
            np.save(tmp_path / "depth" / seq / f"{f:06d}.npy", (distance * rays).astype(np.float32))
    full = score(dataset, tmp_path / "dist", crop=crop, baselines=False)
    assert full["region"]["matched"] == {"frame, cropped": 8}
    _close(full, res)
    assert (rays < 0).any()  # the fisheye sees beyond 90 degrees: z is negative there
    depth = score(dataset, tmp_path / "depth", kind="depth", crop=crop, baselines=False)
    _close(depth, res)


def test_every_bad_prediction_is_one_line_and_a_partial_score_fails(dataset, evaluated, tmp_path):
    tmp, res, crop = evaluated
    src = tmp / "eval" / "predictions"
    preds = tmp_path / "preds"
    preds.mkdir()
    files = sorted(src.glob("*.npy"))
    for p in files[2:]:
        (preds / p.name).write_bytes(p.read_bytes())
    a = np.load(files[2])
    a[3, 4] = np.nan
    np.save(preds / files[2].name, a)  # NaN
    b = np.load(files[3])
    np.save(preds / files[3].name, -b)  # negative
    np.save(preds / files[4].name, np.ones((7, 5), np.float32))  # wrongly sized
    np.save(preds / "test_c_000000.npy", np.ones((3, 3), np.float32))  # no such frame
    with pytest.raises(UserError, match="scored 3 of 8 frames"):
        score(dataset, preds, crop=crop, baselines=False)
    got = score(dataset, preds, crop=crop, baselines=False, allow_missing=True, out_dir=tmp_path / "out")
    lines = got["problems"]
    assert got["frames"] == 3 and not got["complete"] and len(lines) == 6
    assert sum(line.startswith("missing: ") for line in lines) == 2
    assert any("1 NaN or infinite" in line for line in lines) and any("0 NaN or infinite, " in line and "zero or negative" in line for line in lines)
    assert any("wrong size 5x7" in line for line in lines) and any(line.startswith("extra: ") for line in lines)
    text = (tmp_path / "out" / "score.md").read_text()
    assert "Scored 3 of 8 frames: INCOMPLETE" in text and "6 problem(s)" in text
    # the command: exit 1 on the partial score with the problems printed, 0 with --allow-missing
    assert score_main(["--data", str(dataset), "--predictions", str(preds), "--crop", crop, "--out",
                       str(tmp_path / "cli")]) == 1  # fmt: skip
    assert score_main(["--data", str(dataset), "--predictions", str(preds), "--crop", crop, "--allow-missing"]) == 0


def test_png_millimetres_and_resampled_predictions(dataset, evaluated, tmp_path):
    tmp, res, crop = evaluated
    x0, y0, w, h = (int(v) for v in crop.split(","))
    for seq in ("test_a", "test_b"):
        (tmp_path / "png" / seq).mkdir(parents=True)
        (tmp_path / "half" / seq).mkdir(parents=True)
        for f in range(4):
            gt = np.load(dataset / seq / "distance" / f"{f:06d}.npy")[y0 : y0 + h, x0 : x0 + w]
            mm = np.round(np.clip(np.where(gt > 0, gt, 5.0), 0.001, 65.0) * 1000).astype(np.uint16)
            cv2.imwrite(str(tmp_path / "png" / seq / f"{f:06d}.png"), mm)
            np.save(tmp_path / "half" / seq / f"{f:06d}.npy", np.full((h // 2, w // 2), 7.0, np.float32))
    exact = score(dataset, tmp_path / "png", crop=crop, baselines=False)
    assert exact["metrics"]["30"]["abs_rel"] < 1e-3 and exact["metrics"]["30"]["a1"] == 1.0  # millimetre rounding only
    half = score(dataset, tmp_path / "half", crop=crop, baselines=False)
    assert half["region"]["matched"] == {f"{w // 2}x{h // 2} resampled to the region": 8}
    gts = [np.load(dataset / s / "distance" / f"{f:06d}.npy")[y0 : y0 + h, x0 : x0 + w] for s in ("test_a", "test_b") for f in range(4)]
    assert half["metrics"]["80"]["abs_rel"] == pytest.approx(np.mean([np.mean(np.abs(g[(g > 1e-3) & (g <= 80)] - 7) / g[(g > 1e-3) & (g <= 80)]) for g in gts]), rel=0.05)


def test_baselines_beside_the_model_are_the_maps_scored_as_predictions(dataset, tmp_path):
    from fdn.evaluation.baselines import median_maps

    fit = np.stack([np.load(dataset / "train_a" / "distance" / f"{f:06d}.npy") for f in range(4)])
    constant, prior = median_maps(fit)
    for seq in ("test_a", "test_b"):
        (tmp_path / seq).mkdir()
        for f in range(4):
            np.save(tmp_path / seq / f"{f:06d}.npy", prior.astype(np.float32))
    got = score(dataset, tmp_path, crop="none")
    assert got["baselines"]["prior"]["metrics"]["40"]["abs_rel"] == pytest.approx(got["metrics"]["40"]["abs_rel"], rel=1e-9)
    assert got["baselines"]["fit"]["constant_m"] == pytest.approx(constant)


def test_suite_definitions_are_frozen(tmp_path, monkeypatch):
    import synth.suite as S
    from fdn.atomic import file_sha256

    v1 = S.suite(1)  # the committed definition matches its pin
    assert file_sha256(v1.definition) == v1.definition_sha256 and v1.crop == (128, 64, 1024, 512)
    edited = tmp_path / "v1.toml"
    edited.write_text(v1.definition.read_text().replace("frames = 6", "frames = 7"))
    monkeypatch.setitem(S.SUITES, 1, S.Suite(1, edited, v1.definition_sha256, v1.crop, v1.description))
    with pytest.raises(UserError, match="was edited"):
        S.suite(1)
    with pytest.raises(UserError, match="no such suite"):
        S.suite(99)


@pytest.mark.slow
def test_a_suite_renders_reproducibly_and_score_checks_its_hashes(tmp_path):
    from fdn.atomic import file_sha256
    from synth.suite import Suite, render_suite

    definition = tmp_path / "tiny.toml"
    definition.write_text('name = "tiny"\nframes = 2\nsize = "64x48"\nfps = 15\nshading = "albedo"\n'
                          "[splits.train]\ncity = [9101]\n[splits.test]\nresidential = [9002]\n")  # fmt: skip
    tiny = Suite(99, definition, file_sha256(definition), (8, 4, 48, 40), "test")
    a, b = render_suite(tiny, tmp_path / "a", progress=False), render_suite(tiny, tmp_path / "b", progress=False)
    assert a["ground_truth"] == b["ground_truth"] and len(a["ground_truth"]) == 4  # 2 scenes x 2 frames, equal bytes
    assert a["crop"] == [8, 4, 48, 40] and a["size"] == [64, 48]
    root = tmp_path / "a"
    preds = tmp_path / "preds"
    for rel in a["ground_truth"]:
        split, seq, _, name = rel.split("/")
        if split == "test":
            (preds / seq).mkdir(parents=True, exist_ok=True)
            (preds / seq / name).write_bytes((root / rel).read_bytes())  # the truth itself
    exact = score(root, preds)  # crop auto: the suite's
    assert exact["suite"] == {"version": 99, "verified": True, "mismatch": []}
    assert exact["region"]["crops"] == [(8, 4, 48, 40)] and exact["metrics"]["40"]["abs_rel"] == pytest.approx(0.0, abs=1e-7)
    assert exact["baselines"]["fit"]["frames"] == 2  # fitted on the suite's train scene
    # the adapter script writes the folder fdn score reads, from any predict(rgb) function
    import importlib.util

    spec = importlib.util.spec_from_file_location("adapter", Path(__file__).parents[1] / "scripts" / "adapters"
                                                  / "predictions_from_model.py")  # fmt: skip
    adapter = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(adapter)
    assert adapter.main(["--suite", str(root), "--out", str(tmp_path / "seven"), "--model", "constant:7.0"]) == 0
    seven = score(root, tmp_path / "seven")
    assert seven["complete"] and seven["frames"] == 2 and seven["region"]["matched"] == {"frame, cropped": 2}
    rel = next(r for r in a["ground_truth"] if r.startswith("test/"))
    d = np.load(root / rel)
    d[10, 10] += 1.0
    np.save(root / rel, d)
    with pytest.raises(UserError, match="SHA-256 differs from suite.json"):
        score(root, preds)
    flagged = score(root, preds, allow_suite_mismatch=True)
    assert flagged["suite"]["verified"] is False and flagged["suite"]["mismatch"] == [f"{rel}: SHA-256 differs from suite.json"]


def test_the_suite_records_spread_over_scenes_is_a_t_interval():
    from benchmarks.suite import spread

    per_image = [{"name": f"s{k}/{f:06d}", "metrics": {"40": {"abs_rel": v}}}
                 for k, v in enumerate([0.1, 0.2, 0.3]) for f in range(2)]  # fmt: skip
    per_image.append({"name": "s3/000000", "metrics": {"40": None}})  # a frame without pixels at 40 m: not counted
    out = spread(per_image)
    assert out["scenes"] == 3 and out["per_scene"] == {"s0": 0.1, "s1": 0.2, "s2": 0.3}
    assert out["mean"] == pytest.approx(0.2) and out["std"] == pytest.approx(0.1)
    assert out["ci95"] == pytest.approx([0.2 - 4.3027 * 0.1 / 3**0.5, 0.2 + 4.3027 * 0.1 / 3**0.5], rel=1e-4)  # t(0.975, 2)


@pytest.mark.slow
def test_fdn_score_of_the_published_models_predictions_is_fdn_eval(gate_work, tmp_path):
    """issue 19's check on the shipped model: fdn predict's full frames (distance, and z-depth converted
    from them) scored by fdn score give fdn eval's numbers on the gate set to 1e-6."""
    from benchmarks import gate
    from fdn.checkpoint import PUBLISHED, load_distance_net
    from fdn.sources.calibration import load_camera

    data = gate.render_gate(gate_work)  # rendered once per session (tests/conftest.py)
    res = evaluate(PUBLISHED, data, "test", None, pictures=0, device="cpu", baselines=False)
    _, cfg, _ = load_distance_net(PUBLISHED)
    crop = None
    for seq in sorted((data / "test").iterdir()):
        cam = load_camera(seq / "calibration.json")
        c = scaled_crop(cfg.data, cam.width, cam.height)
        crop = f"{c.x0},{c.y0},{c.width},{c.height}"
        predictor = Predictor(PUBLISHED, cam, device="cpu")
        cos = cam.pixel_rays("cpu", dtype=torch.float64)[0][..., 2].numpy()
        for image in sorted((seq / "rgb").glob("*.png")):
            distance = predictor.predict(np.ascontiguousarray(cv2.imread(str(image))[:, :, ::-1]))
            for kind, value in (("distance", distance), ("depth", (distance * cos).astype(np.float32))):
                (tmp_path / kind / seq.name).mkdir(parents=True, exist_ok=True)
                np.save(tmp_path / kind / seq.name / f"{image.stem}.npy", value)
    for kind in ("distance", "depth"):
        got = score(data, tmp_path / kind, kind=kind, crop=crop, baselines=False)
        assert got["complete"] and got["frames"] == res["frames"]
        _close(got, res)
