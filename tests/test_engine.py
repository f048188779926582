"""The one inference path (fdn.inference.DistancePredictor) and the one evaluation loop (fdn.evaluation.engine).

References are closed forms: a pinhole ray's length, bilinear interpolation of a
linear ramp on pixel centres (CONVENTIONS.md: centres on integers), the inverse of a
linear disparity ramp, and metrics of predictions that are the ground truth scaled.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fdn.evaluation.engine import EvalFrame, Protocol, run
from fdn.evaluation.kitti_eigen import KittiAccumulator
from fdn.geometry.camera import PinholeCamera
from fdn.inference import DistancePredictor, upsample


class _Constant(torch.nn.Module):
    """{scale: value [B, 1, H / 2^scale, W / 2^scale]}, scale 1 first: the predictor must pick scale 0 by key."""

    def __init__(self, value: float) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.tensor(float(value)))

    def forward(self, image: torch.Tensor) -> dict[int, torch.Tensor]:
        b, _, h, w = image.shape
        return {1: torch.zeros(b, 1, h // 2, w // 2), 0: self.weight.expand(b, 1, h, w) * 1.0}


def _pinhole() -> PinholeCamera:
    return PinholeCamera(20.0, 25.0, 7.5, 3.0, 16, 8)


def test_depth_network_output_becomes_the_ray_length():
    cam, z = _pinhole(), 5.0
    pred = DistancePredictor(_Constant(z), "depth").predict(torch.zeros(1, 3, 8, 16), cam, "distance")
    v, u = np.mgrid[0:8, 0:16].astype(np.float64)
    want = z * np.sqrt(1 + ((u - cam.cx) / cam.fx) ** 2 + ((v - cam.cy) / cam.fy) ** 2)
    assert pred.shape == (1, 1, 8, 16) and pred.dtype == torch.float32
    np.testing.assert_allclose(pred[0, 0].numpy(), want, rtol=1e-5)
    # and back: a distance network asked for depth gives z everywhere
    back = DistancePredictor(_Constant(1.0), "distance").predict(torch.zeros(2, 3, 8, 16), [cam, cam], "depth")
    np.testing.assert_allclose(back[1, 0].numpy(), 1.0 / np.sqrt(1 + ((u - cam.cx) / cam.fx) ** 2
                                                                 + ((v - cam.cy) / cam.fy) ** 2), rtol=1e-5)  # fmt: skip


def test_predictor_leaves_the_network_in_its_mode_and_checks_its_arguments():
    net = _Constant(3.0).train()
    predictor = DistancePredictor(net, "distance")
    out = predictor.predict_frame(torch.zeros(3, 8, 16), None)
    assert net.training and out.shape == (8, 16) and torch.all(out == 3.0)
    with pytest.raises(ValueError, match="quantity"):
        predictor.predict(torch.zeros(1, 3, 8, 16), None, "disparity")
    with pytest.raises(ValueError, match="2 images but 1 cameras"):
        DistancePredictor(_Constant(3.0), "depth").predict(torch.zeros(2, 3, 8, 16), [_pinhole()], "distance")
    with pytest.raises(ValueError, match="output"):
        DistancePredictor(net, "inverse depth")


def test_bfloat16_precision_is_honoured_and_returns_float32():
    conv = torch.nn.Conv2d(3, 1, 3, padding=1)

    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv = conv

        def forward(self, image: torch.Tensor) -> dict[int, torch.Tensor]:
            return {0: 1.0 + torch.sigmoid(self.conv(image))}

    image = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    full = DistancePredictor(Net(), precision="float32").predict(image, None)
    try:
        half = DistancePredictor(Net(), precision="bfloat16").predict(image, None)
    except ValueError as err:  # a CPU without bfloat16 autocast: the one line names the value
        pytest.skip(str(err))
    assert half.dtype == torch.float32
    assert not torch.equal(half, full)  # it ran in bfloat16 ...
    torch.testing.assert_close(half, full, rtol=2e-2, atol=0.0)  # ... to bfloat16's precision


def test_bilinear_comparison_of_a_linear_ramp_is_exact_inside():
    x = np.arange(8, dtype=np.float32)
    pred = np.tile(2.0 + 0.5 * x, (4, 1))  # [4, 8], value 2 + 0.5 x at pixel centre x
    up = Protocol("t").compared(torch.from_numpy(pred), (8, 16))
    u = np.arange(16)
    want = 2.0 + 0.5 * ((u + 0.5) / 2.0 - 0.5)  # the output centre u lies at (u + 0.5) / 2 - 0.5 of the input
    np.testing.assert_allclose(up[3, 1:-1], want[1:-1], rtol=1e-6)
    np.testing.assert_allclose(up, upsample(pred, (8, 16)))


def test_inverse_comparison_resizes_the_disparity():
    x = np.arange(8, dtype=np.float64)
    depth = np.tile(1.0 / (0.1 + 0.02 * x), (4, 1)).astype(np.float32)
    got = Protocol("t", "depth", "inverse").compared(depth, (8, 16))
    u = np.arange(16)
    want = 1.0 / (0.1 + 0.02 * ((u + 0.5) / 2.0 - 0.5))
    np.testing.assert_allclose(got[2, 1:-1], want[1:-1], rtol=1e-5)
    with pytest.raises(ValueError, match="non-positive"):
        Protocol("t", "depth", "inverse").compared(np.zeros((4, 8), np.float32), (8, 16))
    with pytest.raises(ValueError, match="resample"):
        Protocol("t", resample="nearest")


def _frames(n: int, group_of=lambda i: None) -> list[EvalFrame]:
    rng = np.random.default_rng(3)
    return [EvalFrame(f"f{i}", torch.full((3, 4, 8), float(i)), None, rng.uniform(1.0, 30.0, (4, 8)), None,
                      group=group_of(i)) for i in range(n)]  # fmt: skip


def test_run_scores_every_frame_the_same_in_any_batch_and_per_group():
    frames = _frames(5, group_of=lambda i: "odd" if i % 2 else "even")
    calls: list[int] = []

    def half_of_truth(batch):  # pred = gt / 2: Abs Rel 0.5 and scale 2 in every image
        calls.append(len(batch))
        return [torch.from_numpy(f.gt / 2.0).float() for f in batch]

    one = run(half_of_truth, frames, Protocol("t", resample="none", caps=(80.0,)))
    three = run(half_of_truth, frames, Protocol("t", resample="none", caps=(80.0,)), batch_size=3)
    assert calls == [1] * 5 + [3, 2]
    assert one.frames == three.frames == 5 and one.scale_ratio == pytest.approx(2.0)
    a, b = one.accumulator.results()[80.0]["mean"], three.accumulator.results()[80.0]["mean"]
    assert a == b and a["abs_rel"] == pytest.approx(0.5, rel=1e-6)
    assert sorted(one.groups) == ["even", "odd"]
    assert [len(one.groups[g]) for g in ("even", "odd")] == [3, 2]


def test_run_names_the_frame_whose_prediction_cannot_be_compared():
    with pytest.raises(ValueError, match="f0: .*not at the ground truth's size"):
        run(lambda batch: [torch.ones(2, 2) for _ in batch], _frames(1), Protocol("t", resample="none"))


def test_kitti_accumulator_is_monodepth2s_per_image_protocol():
    gt = np.zeros((40, 60), np.float32)
    gt[20:38, 5:55] = np.linspace(2.0, 70.0, 50, dtype=np.float32)[None, :]
    acc = KittiAccumulator("eigen")
    record = acc.add(3.0 * gt + (gt == 0), gt, name="one")  # a scaled truth: median scaling undoes it exactly
    m = record[80.0]
    assert m["scale"] == pytest.approx(1.0 / 3.0) and m["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert acc.add(np.ones_like(gt), np.zeros_like(gt), name="empty") == {80.0: None} and acc.skipped == 1
    assert [r["image"] for r in acc.per_image] == ["one"]
