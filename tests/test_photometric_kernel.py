"""The fused C++ photometric error (fdn/nn/csrc/photometric.cpp) against the pure-torch reference.

fdn.objective.losses.photometric_error runs the kernel for CPU float32/float64 inputs whose
target needs no gradient; the torch chain (losses._photometric_error_torch) is the reference
for values and gradients here, and the independent references of tests/test_losses.py
(scipy SSIM, closed forms, finite differences) now run through the kernel too.
"""

from __future__ import annotations

import pytest
import torch

from fdn.nn import _ext
from fdn.objective import losses as L

pytestmark = pytest.mark.skipif(not _ext.available(), reason=f"C++ kernels unavailable: {_ext.why_unavailable()}")


def _rand(*shape: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _pair(shape: tuple[int, ...], seed: int, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """A target and a correlated reconstruction (SSIM spread over (-1, 1), not only near 0)."""
    target = _rand(*shape, seed=seed, dtype=dtype)
    noise = _rand(*shape, seed=seed + 1, dtype=dtype)
    return target, (0.7 * target + 0.3 * noise).to(dtype)


def _mask(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    b, _, h, w = shape
    return _rand(b, 1, h, w, seed=seed) > 0.25


def _value_and_grad(fn, target, prediction, mask, alpha, weights):
    p = prediction.detach().clone().requires_grad_(True)
    error = fn(target, p, alpha, mask)
    (error * weights).sum().backward()
    return error.detach(), p.grad


def _fused(target, prediction, alpha, mask):
    assert L._fused_applies(target, prediction)
    return L._FusedPhotometricError.apply(target, prediction, mask, alpha)


SHAPES = [(2, 3, 7, 9), (1, 3, 2, 2), (3, 1, 2, 5), (1, 2, 5, 2), (2, 3, 16, 24)]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
@pytest.mark.parametrize("masked", [False, True], ids=["plain", "masked"])
@pytest.mark.parametrize("alpha", [0.85, 0.0, 1.0])
def test_kernel_matches_torch_reference_float64(shape, masked, alpha):
    target, prediction = _pair(shape, seed=sum(shape))
    mask = _mask(shape, seed=7) if masked else None
    weights = _rand(shape[0], 1, *shape[2:], seed=11)
    ref_e, ref_g = _value_and_grad(L._photometric_error_torch, target, prediction, mask, alpha, weights)
    got_e, got_g = _value_and_grad(_fused, target, prediction, mask, alpha, weights)
    torch.testing.assert_close(got_e, ref_e, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(got_g, ref_g, rtol=1e-10, atol=1e-12)
    if masked:  # the sentinel, exactly, outside the mask; no gradient there
        assert torch.all(got_e[~mask] == L.INVALID_ERROR)
        assert torch.all(got_g[(~mask).expand_as(got_g)] == 0)


@pytest.mark.parametrize("masked", [False, True], ids=["plain", "masked"])
def test_kernel_float32_is_as_close_to_float64_truth_as_torch(masked):
    """In float32 neither implementation is exact (the variance is a difference of means); the
    kernel's error against the float64 value must be no worse than torch's own (within 2x)."""
    shape = (2, 3, 32, 48)
    target, prediction = _pair(shape, seed=3)
    mask = _mask(shape, seed=4) if masked else None
    weights = _rand(2, 1, 32, 48, seed=5)
    truth_e, truth_g = _value_and_grad(L._photometric_error_torch, target, prediction, mask, 0.85, weights)
    t32, p32, w32 = target.float(), prediction.float(), weights.float()
    torch_e, torch_g = _value_and_grad(L._photometric_error_torch, t32, p32, mask, 0.85, w32)
    got_e, got_g = _value_and_grad(_fused, t32, p32, mask, 0.85, w32)
    for got, ref, truth in ((got_e, torch_e, truth_e), (got_g, torch_g, truth_g)):
        keep = truth < 0.5 * L.INVALID_ERROR
        err_kernel = (got.double() - truth)[keep].abs().max()
        err_torch = (ref.double() - truth)[keep].abs().max()
        assert err_kernel <= 2 * err_torch + 1e-7, (float(err_kernel), float(err_torch))


@pytest.mark.parametrize("masked", [False, True], ids=["plain", "masked"])
def test_kernel_gradient_passes_gradcheck(masked):
    shape = (2, 2, 5, 6)
    target, prediction = _pair(shape, seed=21)
    mask = _mask(shape, seed=22) if masked else None
    p = prediction.clone().requires_grad_(True)

    def loss(x):
        e = _fused(target, x, 0.85, mask)
        return torch.where(L.is_valid_error(e), e, torch.zeros_like(e))

    assert torch.autograd.gradcheck(loss, (p,), eps=1e-6, atol=1e-7)


def test_photometric_error_takes_the_kernel_for_cpu_images_and_torch_otherwise():
    target, prediction = _pair((1, 3, 6, 7), seed=31)
    p = prediction.clone().requires_grad_(True)
    assert L._fused_applies(target, p)
    assert L.photometric_error(target, p).grad_fn.__class__.__name__ == "_FusedPhotometricErrorBackward"
    # a target that needs a gradient: the kernel has none for it, so torch computes both
    t = target.clone().requires_grad_(True)
    assert not L._fused_applies(t, p)
    e = L.photometric_error(t, p)
    e.sum().backward()
    assert t.grad is not None and t.grad.abs().sum() > 0
    # other dtypes and the disabled extension: torch, same values
    assert not L._fused_applies(target.half(), prediction.half())
    with _ext.disabled():
        assert not L._fused_applies(target, prediction)
        off = L.photometric_error(target, prediction)
    torch.testing.assert_close(L.photometric_error(target, prediction), off, rtol=1e-12, atol=1e-13)


def test_kernel_ignores_inf_and_nan_outside_the_mask():
    shape = (1, 3, 8, 9)
    target, prediction = _pair(shape, seed=41)
    mask = _mask(shape, seed=42)
    weights = _rand(1, 1, 8, 9, seed=43)
    clean_e, clean_g = _value_and_grad(_fused, target, prediction, mask, 0.85, weights)
    outside = (~mask).expand(shape)
    t, p = target.clone(), prediction.clone()
    t[outside] = float("inf")
    p[outside] = float("nan")
    dirty_e, dirty_g = _value_and_grad(_fused, t, p, mask, 0.85, weights)
    assert torch.equal(dirty_e, clean_e) and torch.equal(dirty_g, clean_g)


def test_kernel_reads_non_contiguous_inputs_and_threads_agree():
    """The objective passes images[:, s] (strided views) and expanded masks; the batch is split
    across threads."""
    frames = _rand(3, 3, 3, 10, 12, seed=51)  # [B, N, C, H, W]
    target, source = frames[:, 1], frames[:, 2]
    assert not target.is_contiguous()
    mask = (_rand(1, 1, 10, 12, seed=52) > 0.2).expand(3, 1, 10, 12)
    ref = L._photometric_error_torch(target.contiguous(), source.contiguous(), 0.85, mask.contiguous())
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            torch.testing.assert_close(_fused(target, source, 0.85, mask), ref, rtol=1e-12, atol=1e-13)
    finally:
        torch.set_num_threads(threads)


def test_reprojection_loss_is_unchanged_by_the_kernel():
    """The composed term (minimum, automask, percentile clip, masked mean) and its gradient."""
    target, w1 = _pair((2, 3, 12, 16), seed=61)
    w2 = _rand(2, 3, 12, 16, seed=63)
    sources = [_rand(2, 3, 12, 16, seed=64), _rand(2, 3, 12, 16, seed=65)]
    valids = [_mask((2, 1, 12, 16), seed=66), _mask((2, 1, 12, 16), seed=67)]

    def run():
        a, b = w1.clone().requires_grad_(True), w2.clone().requires_grad_(True)
        loss, _ = L.reprojection_loss(target, [a, b], valids, sources=sources)
        loss.backward()
        return loss.detach(), a.grad, b.grad

    fused = run()
    with _ext.disabled():
        reference = run()
    for got, ref in zip(fused, reference):
        torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-12)


def test_kernel_refuses_bad_shapes_with_a_message():
    x = torch.rand(1, 3, 4, 4)
    with pytest.raises(RuntimeError, match="one shape"):
        torch.ops.fdn.photometric_error(x, torch.rand(1, 3, 4, 5), None, 0.85, L.SSIM_C1, L.SSIM_C2, L.INVALID_ERROR)
    with pytest.raises(RuntimeError, match="bool"):
        torch.ops.fdn.photometric_error(x, x, torch.ones(1, 1, 4, 4), 0.85, L.SSIM_C1, L.SSIM_C2, L.INVALID_ERROR)
