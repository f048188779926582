"""fdn.evaluation.baselines: the image-blind predictors against hand-computed medians and an
independent crop / nearest-resample of the ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fdn.config import load_config
from fdn.evaluation.baselines import BaselineNet, fit_baselines, median_maps
from fdn.geometry.camera import FisheyeCamera
from test_data import write_sequence


def test_median_maps_hand_computed():
    d = np.array([
        [[1.0, 0.0], [4.0, 10.0]],
        [[3.0, 0.0], [2.0, 20.0]],
        [[2.0, np.nan], [0.0, 30.0]],
    ])  # fmt: skip
    constant, prior = median_maps(d)
    # valid values 1 2 2 3 4 10 20 30 -> (3 + 4) / 2
    assert constant == pytest.approx(3.5)
    # per pixel: median(1, 3, 2) = 2; never valid -> the constant; median(4, 2) = 3; median(10, 20, 30) = 20
    np.testing.assert_allclose(prior, [[2.0, 3.5], [3.0, 20.0]])
    assert prior.dtype == np.float32
    # values beyond max_distance are not ground truth the network could output
    constant, prior = median_maps(d, max_distance=25.0)
    assert constant == pytest.approx(3.0)  # 1 2 2 3 4 10 20
    np.testing.assert_allclose(prior, [[2.0, 3.0], [3.0, 15.0]])


def test_median_maps_rejects_bad_input():
    with pytest.raises(ValueError, match="no valid"):
        median_maps(np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match=r"\[F, h, w\]"):
        median_maps(np.ones((3, 3)))


def test_fit_baselines_matches_an_independent_resample(tmp_path, front_json_path):
    w, h = 128, 64
    calib = FisheyeCamera.from_woodscape(front_json_path).resized(w, h).to_woodscape()
    rng = np.random.default_rng(3)
    truth = []
    for name in ("a", "b"):
        seq = write_sequence(tmp_path / "ds" / name, calib, [20.0, 20.0, 20.0], seed=len(name))
        for f in range(3):
            d = rng.uniform(1.0, 60.0, (h, w)).astype(np.float32)
            d[rng.random((h, w)) < 0.3] = 0.0
            d[5, 7] = d[9, 11] = 150.0  # beyond max_distance: ignored
            np.save(seq / "distance" / f"{f:06d}.npy", d)
            truth.append(d)
    (tmp_path / "ds" / "manifest.json").write_text(json.dumps({"splits": {"train": ["a", "b"], "test": []}}))
    cfg = load_config("smoke", [f"data.dataset={tmp_path / 'ds'}", "data.crop=[]", "data.crop_reference=[]",
                                f"data.width={w // 2}", f"data.height={h // 2}", "model.max_distance=100.0"])  # fmt: skip
    b = fit_baselines(cfg)
    assert b.frames == 6 and b.prior.shape == (h // 2, w // 2)
    # nearest resample by 2 with the pixel-centre convention picks source pixel 2u + 1
    stack = np.stack(truth)[:, 1::2, 1::2].astype(np.float64)
    valid = (stack > 0) & (stack <= 100.0)
    assert b.constant == pytest.approx(float(np.median(stack[valid])))
    expect = np.full(stack.shape[1:], b.constant)
    for i in range(stack.shape[1]):
        for j in range(stack.shape[2]):
            v = stack[:, i, j][valid[:, i, j]]
            if v.size:
                expect[i, j] = np.median(v)
    np.testing.assert_allclose(b.prior, expect, rtol=1e-6)
    np.testing.assert_allclose(b.map("constant"), b.constant)


def test_baseline_net_output_format():
    m = np.arange(12, dtype=np.float32).reshape(3, 4) + 1
    net = BaselineNet(m)
    out = net(torch.zeros(2, 3, 3, 4))
    assert set(out) == {0} and out[0].shape == (2, 1, 3, 4)
    np.testing.assert_array_equal(out[0][1, 0].numpy(), m)
    with pytest.raises(ValueError, match="image is"):
        net(torch.zeros(1, 3, 4, 4))
