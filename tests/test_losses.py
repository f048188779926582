"""Tests of fdn.objective.losses against independent references (scipy, numpy, closed forms)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from fdn.objective import losses as L


def _rand(*shape: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(*shape, generator=g, dtype=dtype)


def _ssim_scipy(x: np.ndarray, y: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """SSIM of 2-D images with a 3x3 mean window; torch ReflectionPad2d == scipy 'mirror'."""
    c1, c2 = 0.01**2, 0.03**2
    if weights is None:
        weights = np.ones_like(x)

    def mean(a):
        return ndimage.uniform_filter(a * weights, size=3, mode="mirror") / ndimage.uniform_filter(
            weights, size=3, mode="mirror")

    mx, my = mean(x), mean(y)
    vx, vy, cxy = mean(x * x) - mx**2, mean(y * y) - my**2, mean(x * y) - mx * my
    return ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))


# ----------------------------------------------------------------------------- SSIM


def test_ssim_matches_scipy_reference():
    x = _rand(2, 3, 9, 11, seed=1)
    y = (0.6 * x + 0.4 * _rand(2, 3, 9, 11, seed=2)).clamp(0, 1)
    got = L.ssim(x, y).numpy()
    ref = np.stack([np.stack([_ssim_scipy(x[b, c].numpy(), y[b, c].numpy()) for c in range(3)])
                    for b in range(2)])
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    # the border really uses reflection (not replication): the scipy 'nearest' reference differs there
    near = ndimage.uniform_filter(x[0, 0].numpy(), size=3, mode="nearest")
    mirror = ndimage.uniform_filter(x[0, 0].numpy(), size=3, mode="mirror")
    assert np.abs(near - mirror)[0].max() > 1e-3


def test_ssim_identical_images_is_one():
    x = _rand(1, 3, 8, 8, seed=3)
    np.testing.assert_allclose(L.ssim(x, x).numpy(), 1.0, atol=1e-12)


def test_masked_ssim_matches_weighted_reference_and_full_mask_is_plain():
    x, y = _rand(1, 1, 8, 10, seed=4), _rand(1, 1, 8, 10, seed=5)
    mask = _rand(1, 1, 8, 10, seed=6) > 0.3
    got = L.ssim(x, y, mask=mask)[0, 0].numpy()
    ref = _ssim_scipy(x[0, 0].numpy(), y[0, 0].numpy(), mask[0, 0].numpy().astype(float))
    m = mask[0, 0].numpy()
    np.testing.assert_allclose(got[m], ref[m], rtol=1e-9, atol=1e-12)
    ones = torch.ones_like(mask)
    np.testing.assert_allclose(L.ssim(x, y, mask=ones).numpy(), L.ssim(x, y).numpy(), rtol=1e-12)


# ----------------------------------------------------------------------------- photometric error


def test_photometric_error_identical_is_zero():
    x = _rand(2, 3, 7, 9, seed=7)
    np.testing.assert_allclose(L.photometric_error(x, x).numpy(), 0.0, atol=1e-12)


def test_photometric_error_constant_offset_closed_form():
    # y = x + c: variances/covariance equal, only the luminance term of SSIM changes:
    # SSIM = (2 mx (mx + c) + C1) / (mx^2 + (mx + c)^2 + C1); the L1 term is c.
    x = 0.2 + 0.5 * _rand(1, 3, 6, 8, seed=8)
    c, alpha = 0.1, 0.85
    y = x + c
    mx = np.stack([ndimage.uniform_filter(x[0, k].numpy(), size=3, mode="mirror") for k in range(3)])
    c1 = 0.01**2
    s = (2 * mx * (mx + c) + c1) / (mx**2 + (mx + c) ** 2 + c1)
    ref = alpha * ((1 - s) / 2).mean(0) + (1 - alpha) * c
    got = L.photometric_error(x, y, alpha=alpha)[0, 0].numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-9)


def test_ego_mask_excludes_invalid_pixels_value_and_gradient():
    target = _rand(1, 3, 10, 12, seed=9)
    pred = _rand(1, 3, 10, 12, seed=10).requires_grad_(True)
    valid = torch.ones(1, 1, 10, 12, dtype=torch.bool)
    valid[..., 3:6, 4:9] = False
    valid[..., :, 0] = False

    def loss_and_grad(t, p):
        p = p.detach().requires_grad_(True)
        err = L.photometric_error(t, p, valid=valid)
        loss = L.masked_mean(err, L.is_valid_error(err))
        (g,) = torch.autograd.grad(loss, p)
        return loss.detach(), g, err.detach()

    loss0, grad0, err0 = loss_and_grad(target, pred)
    assert torch.all(err0[~valid] == L.INVALID_ERROR)
    assert torch.all(err0[valid] < 1.0)
    # scramble (even with inf/NaN) the invalid pixels of both images
    pred2, target2 = pred.detach().clone(), target.clone()
    inv = (~valid).expand_as(pred2)
    pred2[inv] = torch.randn(int(inv.sum()), dtype=pred2.dtype) * 10
    pred2[0, 0, 4, 5] = float("nan")
    target2[inv] = float("inf")
    loss1, grad1, err1 = loss_and_grad(target2, pred2)
    assert torch.equal(loss0, loss1)
    assert torch.equal(grad0[inv.logical_not()], grad1[inv.logical_not()])
    assert torch.all(grad1[inv] == 0) and torch.isfinite(grad1).all()
    torch.testing.assert_close(err0, err1, rtol=0, atol=0)
    # the mask matters: the valid neighbours of the hole do see a different value without it
    e_plain0 = L.photometric_error(target, pred.detach())
    e_plain1 = L.photometric_error(target, torch.where(inv, torch.zeros_like(pred2), pred2))
    assert not torch.allclose(e_plain0[valid], e_plain1[valid])


# ----------------------------------------------------------------------------- min / automask


def test_min_reprojection_is_per_pixel_minimum_with_gradient_to_argmin():
    a = _rand(2, 1, 4, 5, seed=11).requires_grad_(True)
    b = _rand(2, 1, 4, 5, seed=12).requires_grad_(True)
    m = L.min_reprojection([a, b])
    np.testing.assert_array_equal(m.detach().numpy(), np.minimum(a.detach().numpy(), b.detach().numpy()))
    m.sum().backward()
    np.testing.assert_array_equal(a.grad.numpy(), (a < b).double().numpy())
    np.testing.assert_array_equal(b.grad.numpy(), (b < a).double().numpy())


def test_min_reprojection_prefers_valid_source_over_sentinel():
    target = _rand(1, 3, 6, 6, seed=13)
    w1, w2 = _rand(1, 3, 6, 6, seed=14), _rand(1, 3, 6, 6, seed=15)
    v1 = torch.zeros(1, 1, 6, 6, dtype=torch.bool)
    v1[..., :, :3] = True
    v2 = torch.zeros_like(v1)
    v2[..., :2, :] = True
    e = L.min_reprojection([L.photometric_error(target, w1, valid=v1), L.photometric_error(target, w2, valid=v2)])
    np.testing.assert_array_equal(L.is_valid_error(e).numpy(), (v1 | v2).numpy())


def test_automask_constructed_case():
    warped = [torch.tensor([[[[0.1, 0.5, 0.3, 0.2]]]]), torch.tensor([[[[0.4, 0.6, 0.1, L.INVALID_ERROR]]]])]
    identity = [torch.tensor([[[[0.2, 0.2, 0.05, 0.9]]]]), torch.tensor([[[[0.3, 0.4, 0.2, 0.9]]]])]
    # min warped = [0.1, 0.5, 0.1, 0.2]; min identity = [0.2, 0.2, 0.05, 0.9]
    omega = L.automask(warped, identity)
    assert omega.dtype == torch.float32
    np.testing.assert_array_equal(omega.numpy().ravel(), [1.0, 0.0, 0.0, 1.0])
    # a tie (static frame) is masked out; all-invalid pixels are masked out
    tie = L.automask([torch.full((1, 1, 1, 2), 0.3)], [torch.full((1, 1, 1, 2), 0.3)])
    assert torch.all(tie == 0)
    sentinel = L.automask([torch.full((1, 1, 1, 1), L.INVALID_ERROR)], [torch.full((1, 1, 1, 1), 1.0)])
    assert torch.all(sentinel == 0)
    # identity_limit 0.1: pixel 1 (warped 0.5 worse than identity 0.2, which is above the limit) now counts;
    # pixel 2 (identity 0.05: barely changes) is still removed; an invalid warp still never counts
    limited = L.automask(warped, identity, identity_limit=0.1)
    np.testing.assert_array_equal(limited.numpy().ravel(), [1.0, 1.0, 0.0, 1.0])
    where = torch.tensor([[[[True, False, True, True]]]])  # the limit only where this holds: pixel 1 is Eq. 10's again
    np.testing.assert_array_equal(L.automask(warped, identity, identity_limit=0.1, limit_where=where).numpy().ravel(),
                                  [1.0, 0.0, 0.0, 1.0])  # fmt: skip
    assert torch.all(L.automask([torch.full((1, 1, 1, 1), L.INVALID_ERROR)], [torch.full((1, 1, 1, 1), 1.0)],
                                identity_limit=0.1) == 0)  # fmt: skip
    # optional tie noise is reproducible
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    n1 = L.automask([torch.full((1, 1, 8, 8), 0.3)], [torch.full((1, 1, 8, 8), 0.3)], 1e-5, g1)
    n2 = L.automask([torch.full((1, 1, 8, 8), 0.3)], [torch.full((1, 1, 8, 8), 0.3)], 1e-5, g2)
    assert torch.equal(n1, n2) and 0 < n1.sum() < 64


# ----------------------------------------------------------------------------- percentile clipping


def test_percentile_threshold_matches_numpy():
    err = _rand(3, 1, 9, 13, seed=16, dtype=torch.float32)
    valid = _rand(3, 1, 9, 13, seed=17) > 0.4
    valid[2] = False
    valid[2, 0, 0, 0] = True  # single valid pixel
    for q in (95.0, 50.0, 0.0, 100.0, 37.3):
        tau = L.percentile_threshold(err, valid, q)
        for b in range(3):
            ref = np.percentile(err[b][valid[b]].double().numpy(), q)
            np.testing.assert_allclose(float(tau[b]), ref, rtol=1e-6)
    empty = L.percentile_threshold(err, torch.zeros_like(valid))
    assert torch.all(torch.isinf(empty))


def test_percentile_clip_gradient_zero_above_nonzero_below():
    err0 = _rand(2, 1, 10, 10, seed=18) + 0.01
    valid = _rand(2, 1, 10, 10, seed=19) > 0.2
    err = err0.clone().requires_grad_(True)
    clipped = L.percentile_clip(err, valid, 95.0)
    loss = L.masked_mean(clipped, valid)
    (grad,) = torch.autograd.grad(loss, err)
    tau = np.array([np.percentile(err0[b][valid[b]].numpy(), 95.0) for b in range(2)]).reshape(2, 1, 1, 1)
    above = (err0.numpy() > tau) & valid.numpy()
    below = (err0.numpy() <= tau) & valid.numpy()
    assert above.sum() >= 2 and below.sum() > 100
    assert np.all(grad.numpy()[above] == 0)
    assert np.all(grad.numpy()[below] > 0)
    assert np.all(grad.numpy()[~valid.numpy()] == 0)
    # clamped, not removed: the value above the percentile is tau
    np.testing.assert_allclose(clipped.detach().numpy()[above], np.broadcast_to(tau, err0.shape)[above], rtol=1e-12)
    np.testing.assert_array_equal(clipped.detach().numpy()[below], err0.numpy()[below])


def test_percentile_clip_leaves_sentinel_and_ignores_it():
    target = _rand(1, 3, 8, 8, seed=20)
    pred = _rand(1, 3, 8, 8, seed=21)
    valid = torch.ones(1, 1, 8, 8, dtype=torch.bool)
    valid[..., :3, :] = False
    err = L.photometric_error(target, pred, valid=valid)
    tau = L.percentile_threshold(err, None, 95.0)
    ref = np.percentile(err[valid].numpy(), 95.0)
    np.testing.assert_allclose(float(tau[0]), ref, rtol=1e-9)
    clipped = L.percentile_clip(err)
    assert torch.all(clipped[~valid] == L.INVALID_ERROR)


def test_reprojection_loss_composes_masks():
    target = _rand(1, 3, 8, 8, seed=22)
    src_a, src_b = _rand(1, 3, 8, 8, seed=23), _rand(1, 3, 8, 8, seed=24)
    va = torch.ones(1, 1, 8, 8, dtype=torch.bool)
    va[..., :, :2] = False
    vb = torch.ones_like(va)
    vb[..., :, :1] = False  # column 0 invalid for both sources
    warped_a = (0.9 * target + 0.1 * src_a)
    loss, info = L.reprojection_loss(target, [warped_a, src_b], [va, vb], sources=[src_a, src_b],
                                     clip_percentile=None)
    errs = [L.photometric_error(target, warped_a, valid=va), L.photometric_error(target, src_b, valid=vb)]
    e = L.min_reprojection(errs)
    ident = L.min_reprojection([L.photometric_error(target, src_a), L.photometric_error(target, src_b)])
    mask = (va | vb) & (e < ident)
    assert torch.all(info["mask"][..., :, 0] == 0)
    np.testing.assert_allclose(float(loss), float(e[mask].mean()), rtol=1e-12)


# ----------------------------------------------------------------------------- smoothness


def test_smoothness_constant_distance_is_zero():
    image = _rand(2, 3, 8, 9, seed=25)
    assert float(L.smoothness_loss(torch.full((2, 1, 8, 9), 7.5, dtype=torch.float64), image)) == pytest.approx(0.0, abs=1e-12)


def test_smoothness_closed_form_and_scale_invariance():
    distance = 1.0 + 5.0 * _rand(2, 1, 6, 7, seed=26)
    image = _rand(2, 3, 6, 7, seed=27)
    got = float(L.smoothness_loss(distance, image))
    inv = 1.0 / distance.numpy()
    d = inv / inv.mean(axis=(2, 3), keepdims=True)
    im = image.numpy()
    ref = ((np.abs(np.diff(d, axis=3)) * np.exp(-np.abs(np.diff(im, axis=3)).mean(1, keepdims=True))).mean()
           + (np.abs(np.diff(d, axis=2)) * np.exp(-np.abs(np.diff(im, axis=2)).mean(1, keepdims=True))).mean())
    assert got == pytest.approx(ref, rel=1e-6)
    assert float(L.smoothness_loss(distance * 13.0, image)) == pytest.approx(got, rel=1e-6)


def test_smoothness_edge_aware():
    distance = torch.full((1, 1, 8, 8), 10.0)
    distance[..., 4:] = 2.0  # distance step between columns 3 and 4
    flat = torch.full((1, 3, 8, 8), 0.5)
    edge = flat.clone()
    edge[..., 4:] = 0.9  # image edge at the same place
    moved = flat.clone()
    moved[..., 6:] = 0.9  # image edge elsewhere
    s_flat, s_edge, s_moved = (float(L.smoothness_loss(distance, im)) for im in (flat, edge, moved))
    assert s_flat > 0
    assert s_edge < s_flat
    assert s_edge == pytest.approx(s_flat * np.exp(-0.4), rel=1e-5)
    assert s_moved == pytest.approx(s_flat, rel=1e-6)


def test_smoothness_valid_mask_ignores_outside_pixels():
    distance = 1.0 + 5.0 * _rand(1, 1, 6, 8, seed=32)
    image = _rand(1, 3, 6, 8, seed=33)
    full = torch.ones(1, 1, 6, 8, dtype=torch.bool)
    assert float(L.smoothness_loss(distance, image, full)) == pytest.approx(float(L.smoothness_loss(distance, image)), rel=1e-12)
    valid = full.clone()
    valid[..., :, 5:] = False
    changed = distance.clone()
    changed[..., :, 5:] = 100.0
    a, b = L.smoothness_loss(distance, image, valid), L.smoothness_loss(changed, image, valid)
    assert float(a) == pytest.approx(float(b), rel=1e-12)
    assert float(L.smoothness_loss(distance, image)) != pytest.approx(float(L.smoothness_loss(changed, image)))


def test_photometric_error_gradient_matches_finite_differences():
    target = _rand(1, 2, 5, 6, seed=34)
    valid = _rand(1, 1, 5, 6, seed=35) > 0.3
    pred = (0.5 * target + 0.5 * _rand(1, 2, 5, 6, seed=36)).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda p: L.masked_mean(L.photometric_error(target, p, valid=valid), valid), (pred,), eps=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------- consistency


def test_distance_consistency():
    d = 1.0 + _rand(2, 1, 5, 6, seed=28)
    valid = _rand(2, 1, 5, 6, seed=29) > 0.5
    assert float(L.distance_consistency(d, d.clone(), valid)) == 0.0
    other = d + _rand(2, 1, 5, 6, seed=30)
    ref = np.abs(other.numpy() - d.numpy())[valid.numpy()].mean()
    assert float(L.distance_consistency(d, other, valid)) == pytest.approx(ref, rel=1e-12)
    # empty mask: 0 with a finite gradient, even with inf at the masked pixels
    a = d.clone().requires_grad_(True)
    b = other.clone()
    b[0, 0, 0, 0] = float("inf")
    loss = L.distance_consistency(a, b, torch.zeros_like(valid))
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.isfinite(a.grad).all() and torch.all(a.grad == 0)


def test_masked_mean_empty_and_broadcast():
    x = _rand(2, 3, 4, 4, seed=31).requires_grad_(True)
    m = torch.zeros(2, 1, 4, 4, dtype=torch.bool)
    out = L.masked_mean(x, m)
    out.backward()
    assert float(out.detach()) == 0.0 and torch.all(x.grad == 0)
    m[0, 0, 1, 2] = True
    np.testing.assert_allclose(float(L.masked_mean(x.detach(), m)), float(x.detach()[0, :, 1, 2].mean()), rtol=1e-12)


# ----------------------------------------------------------------------------- objective


def test_multiscale_total_weights():
    per_scale = {}
    for s in range(4):
        per_scale[s] = {"photometric_forward": torch.tensor(1.0), "photometric_backward": torch.tensor(2.0),
                        "distance_consistency": torch.tensor(1000.0), "smoothness": torch.tensor(3000.0)}
    total, logs = L.multiscale_total(per_scale, beta=0.001, gamma=0.001)
    level = 1.0 + 2.0 + 0.001 * 1000.0 + 0.001 * 3000.0
    assert float(total) == pytest.approx(level * (1 + 1 / 2 + 1 / 4 + 1 / 8), rel=1e-6)
    # one scale at a time isolates each weight
    for s, w in enumerate((1.0, 0.5, 0.25, 0.125)):
        t, _ = L.multiscale_total({s: {"photometric_forward": torch.tensor(1.0)}})
        assert float(t) == pytest.approx(w)
    assert float(logs["smoothness"]) == pytest.approx(3000.0)
    mean_total, _ = L.multiscale_total(per_scale, mean_over_scales=True)
    assert float(mean_total) == pytest.approx(float(total) / 4)
    with pytest.raises(ValueError, match="unknown term"):
        L.multiscale_total({0: {"photometric": torch.tensor(1.0)}})


@pytest.mark.parametrize("window", [1, 3, 5])
def test_box_mean_equals_avg_pool_values_and_gradients(window):
    """The SSIM window mean (depthwise conv) against torch's avg_pool2d, float64, with gradients."""
    gen = torch.Generator().manual_seed(21)
    x = torch.rand(2, 5, 9, 11, generator=gen, dtype=torch.float64, requires_grad=True)
    weights = torch.rand(2, 5, 9 - window + 1, 11 - window + 1, generator=gen, dtype=torch.float64)
    ref = torch.nn.functional.avg_pool2d(x, window, stride=1)
    out = L._box_mean(x, window)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    (g_ref,) = torch.autograd.grad((ref * weights).sum(), x)
    (g_out,) = torch.autograd.grad((out * weights).sum(), x)
    torch.testing.assert_close(g_out, g_ref, rtol=1e-12, atol=1e-12)
