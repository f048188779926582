"""fdn's ELU (fdn/nn/csrc/elu.cpp via fdn.nn.activation) against float64's F.elu: values over the
whole float32 range, special values, the gradient against the analytic derivative, layouts and
the fallbacks."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from fdn.nn import _ext
from fdn.nn.activation import ELU, elu_
from fdn.nn.decoder import ConvBlock

kernel = pytest.mark.skipif(not _ext.available(), reason=f"C++ kernels unavailable: {_ext.why_unavailable()}")


def _inputs() -> torch.Tensor:
    """Every region of the kernel: the series near 0 (down to denormals), both sides of its -0.5
    switch, the range reduction, exp's underflow below -88, the positive side."""
    return torch.cat([
        torch.linspace(-120.0, 6.0, 1_000_001),
        -torch.logspace(-44, 0, 200_001),
        torch.linspace(-0.5001, -0.4999, 20_001),
        torch.linspace(-88.5, -86.5, 20_001),
        torch.logspace(-44, 30, 10_001),
    ])


@kernel
def test_elu_kernel_is_float64_elu_to_float32_rounding():
    x = _inputs()
    want = F.elu(x.double())
    got = elu_(x.clone())
    rel = (got.double() - want).abs() / want.abs().clamp_min(1e-30)
    # Two roundings of float32 (2^-24 each) and the series' truncation (2^-28): within 2^-22.
    assert rel.max().item() <= 2.0**-22
    # torch's own float32 ELU is within the same bound (the bound is not loose for the reference).
    assert ((F.elu(x).double() - want).abs() / want.abs().clamp_min(1e-30)).max().item() <= 2.0**-22


@kernel
def test_elu_kernel_keeps_nan_infinities_and_signed_zero():
    x = torch.tensor([float("nan"), float("inf"), -float("inf"), 0.0, -0.0, -1e-45, -100.0])
    got = elu_(x.clone())
    assert torch.isnan(got[0])
    assert got[1].item() == float("inf")
    assert got[2].item() == -1.0 and got[6].item() == -1.0
    assert torch.equal(torch.signbit(got[3:5]), torch.tensor([False, True]))  # -0 stays -0, as in torch
    assert got[5].item() == pytest.approx(-1e-45, abs=2e-45)


@kernel
def test_elu_kernel_works_in_place_on_any_dense_layout_and_falls_back_elsewhere():
    g = torch.Generator().manual_seed(3)
    x = 3 * torch.randn(2, 5, 6, 7, generator=g)
    want = F.elu(x.double()).float()
    for t in (x.clone(), x.clone().contiguous(memory_format=torch.channels_last)):
        out = elu_(t)
        assert out is t  # in place
        torch.testing.assert_close(out, want, rtol=2**-22, atol=0)
    strided = x.clone()[:, :, ::2]  # not dense: torch's ELU, same values
    torch.testing.assert_close(elu_(strided), want[:, :, ::2], rtol=2**-22, atol=0)
    half = x.to(torch.float64)
    torch.testing.assert_close(elu_(half.clone()), F.elu(half))
    with _ext.disabled():
        torch.testing.assert_close(elu_(x.clone()), want, rtol=2**-22, atol=0)


@kernel
def test_elu_kernel_gradient_is_the_analytic_derivative():
    g = torch.Generator().manual_seed(4)
    x = (4 * torch.randn(3, 4, 8, 9, generator=g)).requires_grad_(True)
    upstream = torch.randn(3, 4, 8, 9, generator=g)
    out = elu_(x * 1.0)  # in place on a non-leaf, as after a normalisation layer
    (grad,) = torch.autograd.grad(out, x, upstream)
    xd = x.detach().double()
    want = upstream.double() * torch.where(xd > 0, torch.ones_like(xd), torch.exp(xd))
    torch.testing.assert_close(grad.double(), want, rtol=1e-6, atol=1e-7)
    # and torch's in-place ELU's gradient on the same graph
    (ref,) = torch.autograd.grad(F.elu(x * 1.0, inplace=True), x, upstream)
    torch.testing.assert_close(grad, ref, rtol=1e-6, atol=1e-7)


@kernel
def test_conv_block_uses_it_and_tracing_uses_torch():
    torch.manual_seed(5)
    block = ConvBlock(4, 6, deformable=False, norm="group").eval()
    assert isinstance(block.act, ELU)
    x = torch.randn(1, 4, 8, 10)
    with torch.no_grad():
        ours = block(x)
        pre = block.norm(block.conv(F.pad(x, (1, 1, 1, 1), mode="reflect")))
        torch.testing.assert_close(ours, F.elu(pre), rtol=2**-22, atol=1e-7)
        traced = torch.jit.trace(block, x)
        torch.testing.assert_close(traced(x), ours, rtol=2**-22, atol=1e-7)
    assert "aten::elu" in str(traced.inlined_graph)
