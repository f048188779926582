"""fdn's stem max pooling (fdn/nn/csrc/max_pool.cpp via fdn.nn.pool) against torch's F.max_pool2d,
and the distance head (fdn.nn.decoder.OutputHead) against nn.Conv2d: the same values, indices
and gradients, ties and NaN included."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from fdn.nn import _ext
from fdn.nn.decoder import OutputHead
from fdn.nn.pool import StemMaxPool, _MaxPool3x3s2, max_pool3x3s2
from fdn.nn.precision import autocast

kernel = pytest.mark.skipif(not _ext.available(), reason=f"C++ kernels unavailable: {_ext.why_unavailable()}")

SIZES = [(1, 1), (1, 2), (2, 5), (3, 3), (7, 9), (8, 8), (16, 33)]


def _activations(n: int, c: int, h: int, w: int, seed: int, dtype=torch.float32) -> torch.Tensor:
    """ReLU'd noise quantised to 1/8: many exact ties (zeros and equal values) in every window."""
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, c, h, w, generator=g, dtype=dtype) * 4).round().div(8).relu()


@kernel
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_kernel_values_and_indices_equal_torch(size, dtype):
    x = _activations(2, 3, *size, seed=size[0] * 31 + size[1], dtype=dtype)
    ref, ref_idx = F.max_pool2d(x, 3, 2, 1, return_indices=True)
    got, got_idx = torch.ops.fdn.max_pool3x3s2(x)
    assert torch.equal(got, ref) and torch.equal(got_idx, ref_idx)


@kernel
def test_kernel_takes_nan_and_minus_inf_as_torch_does():
    x = _activations(1, 2, 9, 10, seed=3)
    x[0, 0, 2, 3] = float("nan")
    x[0, 0, 2, 5] = float("nan")  # two NaNs in one window: torch keeps the last
    x[0, 1] = float("-inf")  # an all -inf plane: torch's index is the window's first pixel
    x[0, 1, 4, 4] = 0.0
    ref, ref_idx = F.max_pool2d(x, 3, 2, 1, return_indices=True)
    got, got_idx = torch.ops.fdn.max_pool3x3s2(x)
    assert torch.equal(got.isnan(), ref.isnan()) and torch.equal(got[~got.isnan()], ref[~ref.isnan()])
    assert torch.equal(got_idx, ref_idx)


@kernel
@pytest.mark.parametrize("size", [(2, 5), (7, 9), (16, 33)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_kernel_gradient_equals_torch_and_passes_gradcheck(size):
    x = _activations(2, 3, *size, seed=7, dtype=torch.float64)
    grad = torch.randn(2, 3, (size[0] + 1) // 2, (size[1] + 1) // 2, dtype=torch.float64,
                       generator=torch.Generator().manual_seed(8))  # fmt: skip
    a, b = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    (_MaxPool3x3s2.apply(a) * grad).sum().backward()
    (F.max_pool2d(b, 3, 2, 1) * grad).sum().backward()
    assert torch.equal(a.grad, b.grad)
    distinct = torch.randn(1, 2, *size, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    assert torch.autograd.gradcheck(_MaxPool3x3s2.apply, (distinct.requires_grad_(True),))


def test_stem_pool_falls_back_to_torch_where_the_kernel_does_not_apply():
    x = _activations(1, 4, 6, 7, seed=11)
    with _ext.disabled():
        assert torch.equal(max_pool3x3s2(x), F.max_pool2d(x, 3, 2, 1))
    half = x.to(torch.bfloat16)
    assert torch.equal(max_pool3x3s2(half), F.max_pool2d(half, 3, 2, 1))
    assert torch.equal(StemMaxPool()(x), nn.MaxPool2d(3, 2, 1)(x))


# ----------------------------------------------------------------------------- the distance head


def _head_and_conv(channels: int, dtype=torch.float64) -> tuple[OutputHead, nn.Conv2d]:
    torch.manual_seed(channels)
    head = OutputHead(channels).to(dtype)
    conv = nn.Conv2d(channels, 1, 3).to(dtype)
    conv.load_state_dict(head.state_dict())  # the same parameters: checkpoints load unchanged
    return head, conv


@pytest.mark.parametrize("channels,size", [(1, (3, 3)), (16, (9, 11)), (32, (4, 18))])
def test_output_head_equals_conv2d_in_value_and_gradients(channels, size):
    head, conv = _head_and_conv(channels)
    assert set(head.state_dict()) == {"weight", "bias"}
    x = torch.randn(2, channels, *size, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    grad = torch.randn(2, 1, size[0] - 2, size[1] - 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    a, b = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    ya, yb = head(a), conv(b)
    torch.testing.assert_close(ya, yb, rtol=1e-12, atol=1e-12)
    (ya * grad).sum().backward()
    (yb * grad).sum().backward()
    torch.testing.assert_close(a.grad, b.grad, rtol=1e-12, atol=1e-12)
    for p, q in zip(head.parameters(), conv.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(head, (x[:1, :, :4, :5].clone().requires_grad_(True),))


def test_output_head_sums_bfloat16_taps_in_float32():
    head, conv = _head_and_conv(16, torch.float32)
    x = torch.rand(1, 16, 10, 12, generator=torch.Generator().manual_seed(3))
    with autocast("cpu", "bfloat16"):
        got = head(x)
    assert got.dtype == torch.float32
    # bfloat16 products, float32 sum: within the products' rounding of the float32 conv
    torch.testing.assert_close(got, conv(x), rtol=0.0, atol=0.05)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit.trace: what torch.onnx has used
def test_output_head_traces_as_a_plain_convolution():
    head, conv = _head_and_conv(8, torch.float32)
    x = torch.rand(1, 8, 6, 7)
    traced = torch.jit.trace(head, x)
    assert "aten::_convolution" in str(traced.graph) and "TapSum" not in str(traced.graph)
    torch.testing.assert_close(traced(x), conv(x), rtol=1e-6, atol=1e-6)
