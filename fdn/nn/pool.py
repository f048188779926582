"""The ResNet stem's 3x3 max pooling (stride 2, padding 1) through fdn's C++ kernel.

``nn.MaxPool2d(3, 2, 1)`` in value, indices and gradient (fdn/nn/csrc/max_pool.cpp, checked
against it by tests/test_max_pool_kernel.py), 7x faster on this project's AVX2 CPU: torch's
NCHW kernel branches on every comparison (29 ms against 4 ms for the 6x64x64x128 map of a
256x128 training step, one EPYC core). Other devices and dtypes (bfloat16 under autocast), a
missing build, ``fdn.nn._ext.disabled()`` and ONNX export / tracing use ``F.max_pool2d``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import _ext

__all__ = ["StemMaxPool", "max_pool3x3s2"]


class _MaxPool3x3s2(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        out, indices = torch.ops.fdn.max_pool3x3s2(x)
        ctx.save_for_backward(indices)
        ctx.size = tuple(x.shape[-2:])
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (indices,) = ctx.saved_tensors
        return torch.ops.fdn.max_pool3x3s2_backward(grad, indices, *ctx.size)


def _kernel_applies(x: Tensor) -> bool:
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or x.dim() != 4:
        return False
    if _ext.tracing():
        return False
    return x.shape[-2] * x.shape[-1] < 2**31 and _ext.available()


def max_pool3x3s2(x: Tensor) -> Tensor:
    """``F.max_pool2d(x, 3, stride=2, padding=1)`` of x [B, C, H, W] -> [B, C, (H+1)//2, (W+1)//2]."""
    if _kernel_applies(x):
        return _MaxPool3x3s2.apply(x)
    return F.max_pool2d(x, kernel_size=3, stride=2, padding=1)


class StemMaxPool(nn.Module):
    """``nn.MaxPool2d(kernel_size=3, stride=2, padding=1)`` as :func:`max_pool3x3s2` (no state)."""

    def forward(self, x: Tensor) -> Tensor:
        return max_pool3x3s2(x)
