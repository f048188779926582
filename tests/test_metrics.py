"""Tests of fdn.evaluation.metrics against independent numpy formulas and hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fdn.evaluation import metrics as M
from fdn.evaluation import report


def _reference(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Eigen metrics written out independently (monodepth2's compute_errors)."""
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": np.mean(np.abs(gt - pred) / gt),
        "sq_rel": np.mean((gt - pred) ** 2 / gt),
        "rmse": np.sqrt(np.mean((gt - pred) ** 2)),
        "rmse_log": np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2)),
        "a1": np.mean(thresh < 1.25),
        "a2": np.mean(thresh < 1.25**2),
        "a3": np.mean(thresh < 1.25**3),
    }


def test_hand_computed_tiny_array():
    gt = np.array([[2.0, 4.0], [10.0, 20.0]])
    pred = np.array([[2.0, 5.0], [8.0, 40.0]])
    m = M.distance_metrics(pred, gt, cap=80.0)
    # |d|/g = 0, 1/4, 2/10, 20/20 ; d^2/g = 0, 1/4, 4/10, 400/20 ; d^2 = 0, 1, 4, 400
    assert m["count"] == 4
    assert m["abs_rel"] == pytest.approx((0 + 0.25 + 0.2 + 1.0) / 4)
    assert m["sq_rel"] == pytest.approx((0 + 0.25 + 0.4 + 20.0) / 4)
    assert m["rmse"] == pytest.approx(math.sqrt(405 / 4))
    assert m["rmse_log"] == pytest.approx(math.sqrt((math.log(1.25) ** 2 + math.log(1.25) ** 2 + math.log(2) ** 2) / 4))
    # ratios 1, 1.25, 1.25, 2: '<' is strict
    assert m["a1"] == pytest.approx(0.25)
    assert m["a2"] == pytest.approx(0.75)
    assert m["a3"] == pytest.approx(0.75)


def test_random_against_reference_numpy_and_torch():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 70.0, size=(30, 40))
    pred = gt * rng.lognormal(0.0, 0.3, size=gt.shape)
    ref = _reference(np.clip(pred, 1e-3, 80.0), gt)
    for p, g in ((pred, gt), (torch.from_numpy(pred).float(), torch.from_numpy(gt).float())):
        m = M.distance_metrics(p, g, cap=80.0)
        for k, v in ref.items():
            assert m[k] == pytest.approx(v, rel=1e-5), k
    # a [1, 1, H, W] prediction against an [H, W] ground truth
    m = M.distance_metrics(pred[None, None], gt, cap=80.0)
    assert m["abs_rel"] == pytest.approx(ref["abs_rel"], rel=1e-12)


def test_caps_min_and_clamping():
    gt = np.array([0.0, 0.0005, 5.0, 30.0, 30.0001, 45.0, np.inf, np.nan])
    pred = np.array([3.0, 3.0, 1e-6, 100.0, 3.0, 3.0, 3.0, 3.0])
    m = M.distance_metrics(pred, gt, cap=30.0)
    assert m["count"] == 2  # gt 5 and 30 (the cap is included); 0, below min, beyond cap, inf, nan excluded
    ref = _reference(np.array([1e-3, 30.0]), np.array([5.0, 30.0]))  # pred clamped to [min, cap]
    for k, v in ref.items():
        assert m[k] == pytest.approx(v, rel=1e-12), k
    m40 = M.distance_metrics(pred, gt, cap=40.0)
    assert m40["count"] == 3
    ref40 = _reference(np.array([1e-3, 40.0, 3.0]), np.array([5.0, 30.0, 30.0001]))
    assert m40["rmse"] == pytest.approx(ref40["rmse"], rel=1e-12)
    m_min = M.distance_metrics(pred, gt, cap=30.0, min_distance=0.5)
    assert m_min["abs_rel"] == pytest.approx(_reference(np.array([0.5, 30.0]), np.array([5.0, 30.0]))["abs_rel"])


def test_valid_mask_and_errors():
    gt = np.array([[2.0, 4.0], [10.0, 20.0]])
    pred = np.array([[2.0, 5.0], [8.0, 40.0]])
    valid = np.array([[True, False], [True, False]])
    m = M.distance_metrics(pred, gt, cap=80.0, valid=valid)
    assert m["count"] == 2
    assert m["abs_rel"] == pytest.approx(0.1)
    m_t = M.distance_metrics(pred, gt, cap=80.0, valid=torch.tensor(valid.astype(np.uint8)))
    assert m_t == m
    with pytest.raises(ValueError, match="no ground-truth pixel"):
        M.distance_metrics(pred, np.zeros_like(gt), cap=80.0)
    with pytest.raises(M.EmptySelectionError):
        M.distance_metrics(pred, gt, cap=80.0, valid=np.zeros_like(valid))
    with pytest.raises(ValueError, match="shape"):
        M.distance_metrics(pred[:1], gt, cap=80.0)
    with pytest.raises(ValueError, match="NaN"):
        M.distance_metrics(np.full_like(gt, np.nan), gt, cap=80.0)


def test_perfect_prediction():
    gt = np.linspace(0.5, 79.0, 100).reshape(10, 10)
    m = M.distance_metrics(gt.copy(), gt, cap=80.0)
    assert m["abs_rel"] == 0 and m["sq_rel"] == 0 and m["rmse"] == 0 and m["rmse_log"] == 0
    assert m["a1"] == 1 and m["a2"] == 1 and m["a3"] == 1


def test_median_scale_and_scaled():
    rng = np.random.default_rng(1)
    gt = rng.uniform(1.0, 60.0, size=(12, 15))
    k = 3.7
    assert M.median_scale(gt / k, gt) == pytest.approx(k, rel=1e-12)
    scaled = M.median_scaled(gt / k, gt)
    np.testing.assert_allclose(scaled, gt, rtol=1e-12)
    t = M.median_scaled(torch.from_numpy(gt / k), torch.from_numpy(gt))
    assert isinstance(t, torch.Tensor)
    np.testing.assert_allclose(t.numpy(), gt, rtol=1e-12)
    # median over the selected pixels only: pixels beyond the cap do not count
    gt2 = gt.copy()
    gt2[:6] = 200.0
    pred2 = gt2 / k
    pred2[:6] = 1.0
    assert M.median_scale(pred2, gt2, cap=80.0) == pytest.approx(k, rel=1e-12)
    with pytest.raises(ValueError, match="> 0"):
        M.median_scale(np.zeros_like(gt), gt)


def test_eigen_crop_mask():
    mask = M.eigen_crop_mask(375, 1242)
    rows = np.flatnonzero(mask.any(1))
    cols = np.flatnonzero(mask.any(0))
    assert (rows[0], rows[-1] + 1) == (int(0.40810811 * 375), int(0.99189189 * 375))
    assert (cols[0], cols[-1] + 1) == (int(0.03594771 * 1242), int(0.96405229 * 1242))
    assert mask.sum() == (rows[-1] + 1 - rows[0]) * (cols[-1] + 1 - cols[0])


def test_accumulator_mean_pooled_caps_and_markdown():
    rng = np.random.default_rng(2)
    images = []
    for i in range(3):
        gt = rng.uniform(1.0, 90.0, size=(8 + i, 10))
        gt[0, :3] = 0.0
        pred = gt * rng.lognormal(0.05, 0.2, size=gt.shape)
        images.append((pred, gt))
    # an image with nothing under 30 m
    far = np.full((4, 4), 50.0)
    images.append((far * 1.1, far))
    acc = M.MetricAccumulator(caps=(80, 40, 30))
    for j, (p, g) in enumerate(images):
        acc.add(p, g, name=f"img{j}")
    res = acc.results()
    assert len(acc) == 4
    for cap in (80.0, 40.0, 30.0):
        per = []
        ps, gs = [], []
        for p, g in images:
            sel = (g > 1e-3) & (g <= cap)
            if not sel.any():
                continue
            pc = np.clip(p[sel], 1e-3, cap)
            per.append(_reference(pc, g[sel]))
            ps.append(pc)
            gs.append(g[sel])
        assert res[cap]["images"] == len(per)
        assert res[cap]["skipped"] == len(images) - len(per)
        pooled = _reference(np.concatenate(ps), np.concatenate(gs))
        for k in M.METRIC_NAMES:
            assert res[cap]["mean"][k] == pytest.approx(np.mean([r[k] for r in per]), rel=1e-10), (cap, k)
            assert res[cap]["pooled"][k] == pytest.approx(pooled[k], rel=1e-10), (cap, k)
        assert res[cap]["pooled"]["count"] == sum(g.size for g in gs)
    assert res[30.0]["skipped"] == 1 and res[80.0]["skipped"] == 0
    assert res[80.0]["mean"]["rmse"] != pytest.approx(res[80.0]["pooled"]["rmse"], rel=1e-6)
    assert 0.9 < res[80.0]["scale_median"] < 1.0  # pred biased by exp(0.05): gt/pred ~ 0.95

    table = report.accumulator_markdown(acc)
    lines = table.strip().splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header[3:] == ["Abs Rel", "Sq Rel", "RMSE", "RMSE log", "δ<1.25", "δ<1.25²", "δ<1.25³"]
    assert len(lines) == 2 + 3 * 2
    row = [c.strip() for c in lines[2].strip("|").split("|")]
    assert row[:2] == ["80 m", "mean"]
    assert float(row[3]) == pytest.approx(res[80.0]["mean"]["abs_rel"], abs=5e-4)
    assert float(row[5]) == pytest.approx(res[80.0]["mean"]["rmse"], abs=5e-4)


def test_accumulator_median_scaling():
    rng = np.random.default_rng(3)
    acc = M.MetricAccumulator(caps=(80,), median_scaling=True)
    for k in (0.5, 2.0, 7.0):
        gt = rng.uniform(1.0, 70.0, size=(6, 7))
        acc.add(gt / k, gt)
    res = acc.results()[80.0]
    assert res["mean"]["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert res["mean"]["a1"] == 1.0
    assert res["scale_median"] == pytest.approx(2.0)


def test_comparison_table_marks_rows_against_the_prior():
    prior = {"abs_rel": 0.317, "sq_rel": 1.0, "rmse": 3.0, "rmse_log": 0.4, "a1": 0.794, "a2": 0.9, "a3": 0.95}
    model = dict(prior, abs_rel=0.25, a1=0.81)
    worse = dict(prior, abs_rel=0.6)
    text = report.comparison_markdown({"model": model, "prior": prior, "worse": worse, "missing": None},
                                 reference="prior", extra={"model": {"steps": "400"}})  # fmt: skip
    lines = text.strip().split("\n")
    assert lines[0].startswith("| Method | Abs Rel |") and lines[0].endswith("| steps | Beats the prior |")
    assert lines[2] == "| model | 0.250 | 1.000 | 3.000 | 0.400 | 0.810 | 0.900 | 0.950 | 400 | yes |"
    assert lines[3].endswith("| (reference) |") and lines[4].endswith("|  | no |")
    assert lines[5] == "| missing | – | – | – | – | – | – | – |  | – |"


def test_error_breakdown_pools_pixels_per_distance_band_and_image_band():
    from fdn.evaluation.bands import error_breakdown

    gt = np.array([[2.0, 8.0], [15.0, 30.0], [0.0, 50.0]])  # 0: no surface; 50 > cap 40
    pred = np.array([[3.0, 8.0], [13.0, 60.0], [5.0, 5.0]])  # 60 is clamped to the cap
    valid = np.array([[True, True], [True, True], [True, True]])
    out = error_breakdown([pred, pred], [gt, gt], [valid, valid], cap=40.0, edges=(0, 5, 10, 20, 40), row_bands=3)
    d = out["by_distance"]
    assert [b["pixels"] for b in d] == [2, 2, 2, 2]  # one pixel per band, two images
    assert d[0]["abs_rel"] == pytest.approx(0.5) and d[0]["a1"] == 0.0  # 3 vs 2
    assert d[1]["abs_rel"] == pytest.approx(0.0) and d[1]["a1"] == 1.0
    assert d[2]["abs_rel"] == pytest.approx(2 / 15) and d[2]["a1"] == 1.0  # 15 / 13 < 1.25
    assert d[3]["abs_rel"] == pytest.approx(10 / 30) and d[3]["a1"] == 0.0  # clamped 40 vs 30
    assert sum(b["fraction"] for b in d) == pytest.approx(1.0)
    r = out["by_rows"]
    assert [b["pixels"] for b in r] == [4, 4, 0] and r[2]["abs_rel"] is None  # the bottom row has no valid gt
    assert r[0]["abs_rel"] == pytest.approx((0.5 + 0.0) / 2)
