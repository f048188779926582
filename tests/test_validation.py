"""fdn.evaluation.validation: pose errors against scipy, and the held-out frames give fdn eval's numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fdn.config import load_config
from fdn.errors import UserError
from fdn.evaluation.baselines import BaselineNet
from fdn.evaluation.evaluate import evaluate
from fdn.evaluation.report import metrics_markdown
from fdn.evaluation.metrics import distance_metrics
from fdn.data.subsets import evenly_spaced
from fdn.evaluation.validation import (HeldOutFrames, HeldOutSnippets, pose_errors, rotation_error_deg,
                                       translation_angle_deg)  # fmt: skip
from fdn.training.train import build_networks, save_model_checkpoint



def test_rotation_and_translation_errors_against_scipy():
    rng = np.random.default_rng(0)
    a = Rotation.random(20, random_state=1)
    b = Rotation.random(20, random_state=2)
    expect = np.degrees((a.inv() * b).magnitude())
    got = rotation_error_deg(torch.from_numpy(a.as_matrix()), torch.from_numpy(b.as_matrix()))
    np.testing.assert_allclose(got.numpy(), expect, atol=1e-6)
    t1, t2 = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    cos = (t1 * t2).sum(1) / np.linalg.norm(t1, axis=1) / np.linalg.norm(t2, axis=1)
    np.testing.assert_allclose(translation_angle_deg(torch.from_numpy(t1), torch.from_numpy(t2)).numpy(),
                               np.degrees(np.arccos(cos)), atol=1e-6)  # fmt: skip
    assert float(translation_angle_deg(torch.tensor([0.0, 0, 1]), torch.tensor([0.0, 0, -3]))) == pytest.approx(180)


def test_pose_errors_of_a_known_perturbation():
    T_gt = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    T_gt[:, :3, 3] = torch.tensor([0.0, 0.0, -1.0])
    T_pred = T_gt.clone()
    T_pred[:, :3, :3] = torch.from_numpy(Rotation.from_euler("y", 2.0, degrees=True).as_matrix())
    T_pred[:, :3, 3] = torch.tensor([math.sin(math.radians(10)), 0.0, -math.cos(math.radians(10))]) * 2.0
    e = pose_errors(T_pred, T_gt)
    assert e["rotation_deg"] == pytest.approx(2.0) and e["translation_deg"] == pytest.approx(10.0)
    assert e["translation_ratio"] == pytest.approx(2.0) and e["pairs"] == 3


def test_evenly_spaced():
    assert evenly_spaced(5, 0) == [0, 1, 2, 3, 4] and evenly_spaced(5, 9) == [0, 1, 2, 3, 4]
    assert evenly_spaced(11, 3) == [0, 5, 10]


def test_held_out_frames_reproduce_fdn_eval(dataset, tmp_path):
    cfg = load_config("smoke", ["model.deformable=false", f"data.dataset={dataset}"])
    torch.manual_seed(1)
    net, _ = build_networks(cfg)
    ckpt = tmp_path / "ckpt.pt"
    save_model_checkpoint(ckpt, cfg, net)
    ref = evaluate(ckpt, dataset, "test", None, pictures=0, device="cpu")
    val = HeldOutFrames(cfg, split="test")
    assert len(val) == ref["frames"] == 8
    got = val.evaluate(net.eval())
    for cap in ("80", "40", "30"):
        for key, value in ref["metrics"][cap].items():
            assert got["metrics"][cap][key] == pytest.approx(value, rel=1e-6), (cap, key)
        assert got["scale"][cap] == pytest.approx(ref["caps"][cap]["scale_median"], rel=1e-6)
    assert net.training is False
    # a subset: evenly spaced frames; a constant map scored by hand on one frame
    sub = HeldOutFrames(cfg, split="test", max_frames=1, caps=(40.0,))
    assert sub.names == ["test_a/000000"]
    const = BaselineNet(np.full((cfg.data.height, cfg.data.width), 7.0, np.float32))
    m = sub.evaluate(const)["metrics"]["40"]
    expect = distance_metrics(np.full(sub.gt[0].shape, 7.0), sub.gt[0], cap=40.0, valid=sub.valid[0])
    assert m["abs_rel"] == pytest.approx(expect["abs_rel"], rel=1e-9)
    with pytest.raises(UserError, match="training split"):
        HeldOutFrames(cfg, split="train")


def test_held_out_snippets_compare_with_ground_truth_poses(dataset):
    cfg = load_config("smoke", ["model.deformable=false", f"data.dataset={dataset}"])
    val = HeldOutSnippets(cfg, split="test", max_snippets=3, batch_size=2)
    assert sum(b["T_gt"].shape[0] for b in val.batches) == 3
    exact = val.evaluate(lambda b: {(0, 1): b["T_gt"][:, 0, 1], (2, 1): b["T_gt"][:, 2, 1]})
    assert exact["rotation_deg"] == pytest.approx(0.0, abs=1e-4) and exact["pairs"] == 6
    assert exact["translation_deg"] == pytest.approx(0.0, abs=1e-3)
    flipped = val.evaluate(lambda b: {(0, 1): b["T_gt"][:, 1, 0]})  # the inverse: opposite direction
    assert flipped["translation_deg"] == pytest.approx(180.0, abs=1e-3)


def test_small_rotations_survive_float32():
    R = torch.from_numpy(Rotation.from_euler("x", 0.01, degrees=True).as_matrix()).float()
    assert float(rotation_error_deg(R, torch.eye(3))) == pytest.approx(0.01, rel=1e-3)


def test_fdn_eval_reports_the_baselines_and_the_curve(dataset, tmp_path):
    from fdn.evaluation.baselines import evaluate_baselines
    from fdn.evaluation.curve import LearningCurve

    cfg = load_config("smoke", ["model.deformable=false", f"data.dataset={dataset}"])
    torch.manual_seed(2)
    net, _ = build_networks(cfg)
    run = tmp_path / "run"
    ckpt = run / "checkpoints" / "last.pt"
    ckpt.parent.mkdir(parents=True)
    save_model_checkpoint(ckpt, cfg, net)
    curve = LearningCurve(run / "curve.json", meta={"split": "test", "frames": 2, "supervision": "self"})
    curve.add(0, 0.0, metrics={"40": {"abs_rel": 0.9}})
    curve.add(5, 3.0, metrics={"40": {"abs_rel": 0.6}})
    res = evaluate(ckpt, dataset, "test", tmp_path / "eval", pictures=1, device="cpu")
    ref = evaluate_baselines(cfg, dataset, "test")
    assert res["baselines"]["prior"]["metrics"]["40"]["abs_rel"] == pytest.approx(ref["prior"]["metrics"]["40"]["abs_rel"])
    text = (tmp_path / "eval" / "metrics.md").read_text()
    assert "Per-pixel prior (image-blind) | 40 m" in text and "Constant (training median) | 40 m" in text
    verdict = "beats" if res["metrics"]["40"]["abs_rel"] < ref["prior"]["metrics"]["40"]["abs_rel"] else "does not beat"
    assert f"this checkpoint {verdict} the image-blind per-pixel prior" in text
    assert res["curve_png"] == "curve.png" and (tmp_path / "eval" / "curve.png").is_file()
    # metrics.md (in the eval folder) links the curve; a report elsewhere (the demo) asks for the table without it
    assert "![learning curve](curve.png)" in text
    assert "curve.png" not in metrics_markdown(res, curve=False)
    # the error bands, for the model and the baselines, with a verdict per band
    bands = res["bands"]
    assert bands["cap"] == 40.0 and sum(b["pixels"] for b in bands["by_theta"]) == sum(b["pixels"] for b in bands["by_distance"]) > 0
    assert res["baselines"]["prior"]["bands"]["by_theta"][0]["pixels"] == bands["by_theta"][0]["pixels"]
    assert "Error by band at 40 m" in text and "| θ 0-30° |" in text and "Beats the prior" in text
    pictures = sorted((tmp_path / "eval" / "pictures").glob("*.png"))
    assert len(pictures) == 1


def test_baselines_of_a_test_only_set_are_fitted_on_another_sets_training_scenes(dataset, tmp_path):
    """benchmarks.absrel --fresh: fresh scenes have no training split; their baselines are the training set's."""
    import json
    import os

    from fdn.errors import UserError
    from fdn.evaluation.baselines import evaluate_baselines

    fresh = tmp_path / "fresh"
    fresh.mkdir()
    for name in ("test_a", "test_b"):
        os.symlink(dataset / name, fresh / name)
    (fresh / "manifest.json").write_text(json.dumps({"splits": {"test": ["test_a", "test_b"]}}))
    cfg = load_config("smoke", ["model.deformable=false", f"data.dataset={dataset}"])
    with pytest.raises(UserError, match="train"):
        evaluate_baselines(cfg, fresh, "test")
    got = evaluate_baselines(cfg, fresh, "test", fit_data=dataset)
    ref = evaluate_baselines(cfg, dataset, "test")
    assert got["fit"] == ref["fit"] and got["fit"]["split"] == "train"
    for name in ("constant", "prior"):
        assert got[name]["metrics"]["40"] == pytest.approx(ref[name]["metrics"]["40"])
