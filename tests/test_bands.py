"""Error bands (fdn.evaluation.bands): incidence angles against closed forms, pooled band errors, verdicts, tables.

A pinhole pixel at radius r from the principal point sees theta = atan(r / f); an
equidistant fisheye (rho = k1 theta) sees theta = r / k1 (CONVENTIONS.md: cx = W/2 +
cx_offset - 0.5). Band errors are checked on predictions whose relative error is set
per band from those closed forms.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fdn.evaluation.bands import BandAccumulator, band_verdicts, error_breakdown, theta_degrees
from fdn.evaluation.engine import EvalFrame, Protocol, run
from fdn.evaluation.report import bands_markdown
from fdn.geometry.camera import FisheyeCamera, PinholeCamera
from fdn import viz


def test_theta_of_a_pinhole_and_an_equidistant_fisheye_is_the_closed_form():
    pin = PinholeCamera(30.0, 30.0, 31.5, 23.5, 64, 48)
    v, u = np.mgrid[0:48, 0:64].astype(np.float64)
    want = np.degrees(np.arctan(np.hypot(u - 31.5, v - 23.5) / 30.0))
    np.testing.assert_allclose(theta_degrees(pin), want, atol=1e-6)
    k1 = 40.0  # pixels per radian: the corner (r ~ 51 px) lies at ~73 degrees
    fish = FisheyeCamera(64, 48, (k1, 0.0, 0.0, 0.0))
    r = np.hypot(u - (32 - 0.5), v - (24 - 0.5))
    theta = theta_degrees(fish)
    inside = np.isfinite(theta)
    assert inside.mean() > 0.99
    np.testing.assert_allclose(theta[inside], np.degrees(r / k1)[inside], atol=1e-4)


def _band_errors(theta: np.ndarray) -> np.ndarray:
    return np.select([theta < 30, theta < 60, theta < 90], [0.1, 0.2, 0.4], 0.8)


def test_bands_pool_the_relative_error_of_each_theta_band():
    cam = PinholeCamera(12.0, 12.0, 31.5, 23.5, 64, 48)  # wide: theta reaches ~73 degrees at the corners
    v, u = np.mgrid[0:48, 0:64].astype(np.float64)
    theta = np.degrees(np.arctan(np.hypot(u - 31.5, v - 23.5) / 12.0))
    gt = np.full((48, 64), 10.0)
    pred = gt * (1.0 + _band_errors(theta))
    acc = BandAccumulator(cap=40.0)
    acc.add(pred, gt, theta=theta_degrees(cam))
    acc.add(pred, gt, theta=None)  # a frame without theta counts in the distance and row bands only
    res = acc.results()
    by_theta = res["by_theta"]
    assert [b["theta_deg"] for b in by_theta] == [[0, 30], [30, 60], [60, 90], [90, 180]]
    for band, lo, hi, err in zip(by_theta, (0, 30, 60, 90), (30, 60, 90, 180), (0.1, 0.2, 0.4, 0.8)):
        n = int(((theta >= lo) & (theta < hi)).sum())
        assert abs(band["pixels"] - n) <= 1
        if n:
            assert band["abs_rel"] == pytest.approx(err, abs=1e-3)
            assert band["a1"] == (1.0 if err < 0.25 else 0.0)
    assert by_theta[3]["pixels"] == 0 and by_theta[3]["abs_rel"] is None  # a pinhole never looks behind itself
    assert sum(b["pixels"] for b in by_theta) == gt.size
    assert sum(b["pixels"] for b in res["by_distance"]) == 2 * gt.size  # both frames
    assert res["by_distance"][2]["pixels"] == 2 * gt.size  # 10 m: the 10-20 m band


def test_error_breakdown_passes_theta_maps_through():
    gt = np.full((4, 6), 8.0)
    theta = np.tile(np.array([10.0, 10.0, 45.0, 45.0, 100.0, np.nan]), (4, 1))  # NaN: outside the model
    pred = gt * np.where(theta < 30, 1.5, 1.0)
    out = error_breakdown([pred], [gt], [None], thetas=[theta])
    assert [b["pixels"] for b in out["by_theta"]] == [8, 8, 0, 4]
    assert out["by_theta"][0]["abs_rel"] == pytest.approx(0.5) and out["by_theta"][1]["abs_rel"] == 0.0


def test_verdicts_and_the_band_table():
    model, prior = BandAccumulator(), BandAccumulator()
    gt = np.array([[3.0, 15.0], [30.0, 30.0]])
    theta = np.array([[10.0, 10.0], [70.0, 70.0]])
    model.add(gt * np.array([[1.1, 1.1], [1.5, 1.5]]), gt, theta=theta)
    prior.add(gt * np.array([[1.3, 1.3], [1.2, 1.2]]), gt, theta=theta)
    m, p = model.results(), prior.results()
    v = band_verdicts(m, p)
    assert v["by_distance"] == [True, None, True, False] and v["by_theta"] == [True, None, False, None]
    text = bands_markdown(m, {"prior": {"bands": p}, "constant": {"bands": p}})
    assert "| 0-5 m | 25% | 0.100 | 1.000 | 1.10 | 0.300 | 0.300 | yes |" in text
    assert "| θ 60-90° | 50% | 0.333 | 0.000 | 1.33 | 0.200 | 0.200 | no |" in text  # 45 m clamped to the 40 m cap
    assert m["by_distance"][0]["bias"] == pytest.approx(1.1) and m["by_theta"][2]["bias"] == pytest.approx(40 / 30)
    assert "θ 30-60°" not in text  # an empty band has no row


def test_the_engine_scores_bands_and_a_median_scaled_protocol_has_none():
    gt = np.full((4, 8), 12.0)
    theta = np.tile(np.linspace(0.0, 80.0, 8), (4, 1))
    frame = EvalFrame("f", torch.zeros(3, 4, 8), None, gt, None, theta=theta)
    predict = lambda batch: [torch.from_numpy(gt * (1.0 + _band_errors(theta))).float() for _ in batch]  # noqa: E731
    tally = run(predict, [frame], Protocol("t", resample="none"))
    assert [b["abs_rel"] for b in tally.bands.results()["by_theta"][:3]] == pytest.approx([0.1, 0.2, 0.4], rel=1e-6)
    assert run(predict, [frame], Protocol("t", resample="none", median_scaling=True)).bands is None


def test_error_panel_is_large_and_black_where_nothing_is_scored():
    gt = np.full((30, 40), 10.0)
    gt[:, :5] = 0.0  # no ground truth
    pred = gt * 1.2
    valid = np.ones_like(gt, bool)
    valid[:, -5:] = False
    panel = viz.error_panel(np.zeros((30, 40, 3), np.uint8), pred, gt, valid, min_width=160)
    assert panel.shape[1] >= 2 * 160 + 70 and panel.shape[0] >= 2 * 120  # 4x enlarged panels plus a colour bar
    err = viz.error_panel(np.zeros((30, 40, 3), np.uint8), pred, gt, valid, min_width=40)
    tile = err[32:62, 42:82]  # second row, second tile: the Abs Rel map at 1x (below a 30-row first row and a gap)
    assert np.all(tile[18:, :5] == 0) and np.all(tile[18:, -5:] == 0)  # below the label: no ground truth / not scored: black
    assert tile[20, 20].any()  # Abs Rel 0.2 is coloured


def test_motion_bands_split_the_static_scene_from_moving_objects():
    gt = np.array([[2.0, 4.0, 8.0], [16.0, 30.0, 0.0]])  # 0: no ground truth, never counted
    moving = np.array([[True, False, False], [True, False, True]])
    pred = gt * np.array([[3.0, 1.1, 1.2], [2.0, 0.9, 1.0]])  # moving pixels off by 2x-3x, static within 20%
    acc = BandAccumulator(cap=40.0)
    acc.add(pred, gt, moving=moving)
    acc.add(pred, gt)  # a frame without a motion mask: distance and row bands only
    res = acc.results()
    static, moved = res["by_motion"]
    assert (static["motion"], moved["motion"]) == ("static", "moving")
    assert static["pixels"] == 3 and moved["pixels"] == 2  # the gt-less moving pixel is not scored
    assert static["abs_rel"] == pytest.approx((0.1 + 0.2 + 0.1) / 3) and static["a1"] == 1.0
    assert moved["abs_rel"] == pytest.approx((2.0 + 1.0) / 2) and moved["a1"] == 0.0
    assert static["fraction"] == pytest.approx(3 / 10) and sum(b["pixels"] for b in res["by_distance"]) == 10
    prior = BandAccumulator()
    prior.add(gt * 1.5, gt, moving=moving)
    assert band_verdicts(res, prior.results())["by_motion"] == [True, False]
    assert band_verdicts(res, {"by_distance": []})["by_motion"] == []  # a record from before the kind
    text = bands_markdown(res, {"prior": {"bands": prior.results()}})
    assert "| static scene | 30% | 0.133 | 1.000 | 1.06 | 0.444 | yes |" in text  # (1.1 x 1.2 x 0.9) ** (1 / 3)
    assert "| moving objects | 20% | 1.500 | 0.000 | 2.45 | 0.500 | no |" in text  # sqrt(3 x 2)
    old_prior = {k: v for k, v in prior.results().items() if k != "by_motion"}
    assert "| moving objects | 20% | 1.500 | 0.000 | 2.45 | – | – |" in bands_markdown(res, {"prior": {"bands": old_prior}})
    with pytest.raises(ValueError, match="moving mask"):
        acc.add(pred, gt, moving=moving[:, :2])


def test_static_bands_are_the_distance_and_angle_bands_of_the_static_pixels_alone():
    gt = np.array([[2.0, 4.0, 8.0], [16.0, 30.0, 3.0]])
    theta = np.array([[10.0, 40.0, 70.0], [100.0, 10.0, 40.0]])
    moving = np.array([[True, False, False], [False, False, True]])
    pred = gt * np.array([[3.0, 1.1, 1.2], [0.5, 0.9, 2.0]])  # static relative errors 0.1, 0.2, 0.5, 0.1
    acc = BandAccumulator(cap=40.0)
    acc.add(pred, gt, theta=theta, moving=moving)
    acc.add(pred, gt, theta=theta)  # no motion mask: in every family but the motion and static ones
    res = acc.results()
    by_distance, by_theta = res["static_by_distance"], res["static_by_theta"]
    assert [b["range"] for b in by_distance] == [[0.0, 5.0], [5.0, 10.0], [10.0, 20.0], [20.0, 40.0]]
    assert [b["pixels"] for b in by_distance] == [1, 1, 1, 1] and [b["pixels"] for b in by_theta] == [1, 1, 1, 1]
    assert [b["abs_rel"] for b in by_distance] == pytest.approx([0.1, 0.2, 0.5, 0.1])  # 4 m, 8 m, 16 m, 30 m
    assert [b["a1"] for b in by_distance] == [1.0, 1.0, 0.0, 1.0]  # 16 m predicted at 8 m: ratio 2
    assert [b["abs_rel"] for b in by_theta] == pytest.approx([0.1, 0.1, 0.2, 0.5])  # 10, 40, 70, 100 degrees
    assert by_distance[0]["fraction"] == pytest.approx(1 / 12) and res["by_distance"][0]["pixels"] == 6
    prior = BandAccumulator()
    prior.add(gt * 1.15, gt, theta=theta, moving=moving)
    v = band_verdicts(res, prior.results())
    assert v["static_by_distance"] == [True, False, False, True] and v["static_by_theta"] == [True, True, False, False]
    text = bands_markdown(res, {"prior": {"bands": prior.results()}})
    assert "| static 0-5 m | 8% | 0.100 | 1.000 | 1.10 | 0.150 | yes |" in text
    assert "| static θ 90-180° | 8% | 0.500 | 0.000 | 0.50 | 0.150 | no |" in text  # 16 m predicted at 8 m
    assert [b["bias"] for b in by_distance] == pytest.approx([1.1, 1.2, 0.5, 0.9])
    before = acc.results()
    with pytest.raises(ValueError, match="moving mask"):
        acc.add(pred, gt, theta=theta, moving=moving[:, :2])
    assert acc.results() == before  # a refused frame leaves every band as it was


def test_the_engine_passes_motion_masks_and_names_the_frame_of_a_bad_one():
    gt = np.full((4, 8), 12.0)
    moving = np.zeros((4, 8), bool)
    moving[:, :2] = True
    pred = torch.from_numpy(np.where(moving, 36.0, 12.0)).float()
    tally = run(lambda batch: [pred for _ in batch], [EvalFrame("f", torch.zeros(3, 4, 8), None, gt, None, moving=moving)],
                Protocol("t", resample="none"))  # fmt: skip
    static, moved = tally.bands.results()["by_motion"]
    assert (static["pixels"], static["abs_rel"], moved["pixels"]) == (24, 0.0, 8)
    assert moved["abs_rel"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="^seq/000003: .*moving mask"):
        run(lambda batch: [pred for _ in batch],
            [EvalFrame("seq/000003", torch.zeros(3, 4, 8), None, gt, None, moving=moving[:3])], Protocol("t", resample="none"))
