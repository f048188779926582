"""The decoder's ELU (alpha 1, in place) through fdn's C++ kernel.

``nn.ELU(inplace=True)`` in value (within float32 rounding: fdn/nn/csrc/elu.cpp, checked
against float64's ELU by tests/test_elu_kernel.py) and gradient (torch's own ``elu_backward``
on the output, as torch's in-place ELU computes it), 3x faster on this project's AVX2 CPU:
torch's CPU ELU evaluates an out-of-line expm1 per element (5.7 ms against 1.9 ms for the
16x256x512 map of a 512x256 inference, one EPYC core). Other devices and dtypes (bfloat16
under autocast), a missing build, ``fdn.nn._ext.disabled()`` and ONNX export / tracing use
``F.elu``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import _ext

__all__ = ["ELU", "elu_"]


class _ELUInPlace(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        torch.ops.fdn.elu_(x)
        ctx.mark_dirty(x)
        ctx.save_for_backward(x)
        return x

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (out,) = ctx.saved_tensors
        # d ELU / dx = 1 above 0, out + 1 below: torch's formula on the result (is_result=True).
        return torch.ops.aten.elu_backward(grad, 1.0, 1.0, 1.0, True, out)


def _kernel_applies(x: Tensor) -> bool:
    if x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    if not (x.is_contiguous() or (x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last))):
        return False
    if _ext.tracing():
        return False
    return _ext.available()


def elu_(x: Tensor) -> Tensor:
    """``F.elu(x, alpha=1.0, inplace=True)``: x overwritten with its ELU and returned."""
    if _kernel_applies(x):
        if torch.is_grad_enabled() and x.requires_grad:
            return _ELUInPlace.apply(x)
        return torch.ops.fdn.elu_(x)
    return F.elu(x, inplace=True)


class ELU(nn.Module):
    """``nn.ELU(inplace=True)`` as :func:`elu_` (no state)."""

    def forward(self, x: Tensor) -> Tensor:
        return elu_(x)
