"""Modulated deformable convolution (DCNv2, Zhu et al. 2019) in plain torch.

`deform_conv2d` has the signature and the semantics of
`torchvision.ops.deform_conv2d` (torchvision does not import beside this
torch, so it is re-implemented here):

* output pixel (i, j), kernel tap (a, b) of offset group g samples the input at
  y = i*stride_h - pad_h + a*dil_h + dy,   x = j*stride_w - pad_w + b*dil_w + dx
  with (dy, dx) = offset[:, g*2*K + 2*k : g*2*K + 2*k + 2, i, j], k = a*kw + b
  (row-major tap order, K = kh*kw), and scales the sample by
  mask[:, g*K + k, i, j];
* samples are bilinear with zeros outside the image: a neighbour outside the
  image contributes zero, the in-image neighbours still contribute (so a
  sample is zero only once it is a full pixel outside);
* input channels are split evenly among the offset groups; `groups` (grouped
  convolution) is inferred from weight.shape[1] = in_channels / groups.

Two implementations, tested against the same independent references
(tests/test_nn.py) and against each other:

* CPU with the C++ kernel built (fdn/nn/csrc/deform_im2col.cpp, `python -m
  fdn.nn.build`): a bilinear im2col on the channels-last input, modulated by
  the mask, into columns [B, Ho, Wo, K, C] (sampling positions always in
  float32/float64), multiplied with the weight a cache-sized tile of output
  pixels at a time (bfloat16 under CPU autocast; without gradients the full
  columns never exist), and an explicit backward (`_DeformConv2dGemm`: the
  GEMM's, then the scatter into per-thread buffers and the offset/mask
  gradients in one pass) instead of grid_sample's slow backward;
* `deform_conv2d_reference`, pure torch, any device, traceable (used while
  tracing or exporting to ONNX): one `grid_sample` call (bilinear, zeros
  padding, align_corners=True, x_norm = 2x/(W-1) - 1, the project's pixel
  convention) gathers every tap of every output pixel into a column tensor
  [B, C*K, Ho*Wo], which one batched matmul contracts with the weight;
  differentiable through autograd.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from . import _ext

__all__ = ["deform_conv2d", "deform_conv2d_reference", "DeformConv2d"]

_WHERE = "fdn/nn/deform.py"


def _pair(value: int | tuple[int, int], name: str) -> tuple[int, int]:
    if isinstance(value, int):
        pair = (value, value)
    else:
        pair = tuple(int(v) for v in value)
        if len(pair) != 2:
            raise ValueError(f"{_WHERE}: deform_conv2d: '{name}' must be an int or a pair, got {value!r}")
    return pair  # type: ignore[return-value]


def _sampling_grid(
    offset: Tensor,
    height: int,
    width: int,
    kernel: tuple[int, int],
    stride: tuple[int, int],
    padding: tuple[int, int],
    dilation: tuple[int, int],
    offset_groups: int,
) -> Tensor:
    """Normalised grid_sample coordinates of every tap.

    offset: [B, 2*G*K, Ho, Wo] (dy, dx) pairs. Returns [B*G, K*Ho, Wo, 2]
    holding (x_norm, y_norm) for align_corners=True.
    """
    batch, _, out_h, out_w = offset.shape
    kh, kw = kernel
    taps = kh * kw
    dtype, device = offset.dtype, offset.device
    # Base (undeformed) sampling positions per tap and output pixel.
    tap_y = torch.arange(kh, device=device, dtype=dtype) * dilation[0]
    tap_x = torch.arange(kw, device=device, dtype=dtype) * dilation[1]
    out_y = torch.arange(out_h, device=device, dtype=dtype) * stride[0] - padding[0]
    out_x = torch.arange(out_w, device=device, dtype=dtype) * stride[1] - padding[1]
    # [K, Ho, 1] and [K, 1, Wo] with K in row-major (a, b) order.
    base_y = (tap_y[:, None].expand(kh, kw).reshape(taps, 1, 1) + out_y.view(1, out_h, 1))
    base_x = (tap_x[None, :].expand(kh, kw).reshape(taps, 1, 1) + out_x.view(1, 1, out_w))

    offset = offset.reshape(batch, offset_groups, taps, 2, out_h, out_w)
    pos_y = base_y + offset[:, :, :, 0]  # [B, G, K, Ho, Wo]
    pos_x = base_x + offset[:, :, :, 1]
    # align_corners=True: pixel centre 0 -> -1, W-1 -> +1. Size-1 axes are
    # padded to 2 by the caller, so the divisors are never zero.
    x_norm = pos_x * (2.0 / (width - 1)) - 1.0
    y_norm = pos_y * (2.0 / (height - 1)) - 1.0
    grid = torch.stack((x_norm, y_norm), dim=-1)  # [B, G, K, Ho, Wo, 2]
    return grid.view(batch * offset_groups, taps * out_h, out_w, 2)


def _check(
    input: Tensor,
    offset: Tensor,
    weight: Tensor,
    bias: Tensor | None,
    stride: int | tuple[int, int],
    padding: int | tuple[int, int],
    dilation: int | tuple[int, int],
    mask: Tensor | None,
) -> _Geometry:
    """Validate the arguments of deform_conv2d; return the resolved geometry."""
    if input.dim() != 4:
        raise ValueError(f"{_WHERE}: deform_conv2d: 'input' must be [B, C, H, W], got shape {tuple(input.shape)}")
    if weight.dim() != 4:
        raise ValueError(f"{_WHERE}: deform_conv2d: 'weight' must be [C_out, C_in/groups, kh, kw], "
                         f"got shape {tuple(weight.shape)}")
    stride_hw = _pair(stride, "stride")
    padding_hw = _pair(padding, "padding")
    dilation_hw = _pair(dilation, "dilation")
    if min(stride_hw) < 1 or min(dilation_hw) < 1 or min(padding_hw) < 0:
        raise ValueError(f"{_WHERE}: deform_conv2d: need stride >= 1, dilation >= 1, padding >= 0; got "
                         f"stride={stride_hw}, dilation={dilation_hw}, padding={padding_hw}")

    batch, in_ch, height, width = input.shape
    out_ch, in_per_group, kh, kw = weight.shape
    taps = kh * kw
    if in_per_group == 0 or in_ch % in_per_group != 0:
        raise ValueError(f"{_WHERE}: deform_conv2d: 'weight' shape {tuple(weight.shape)} does not divide "
                         f"the {in_ch} input channels into groups")
    groups = in_ch // in_per_group
    if out_ch % groups != 0:
        raise ValueError(f"{_WHERE}: deform_conv2d: 'weight' has {out_ch} output channels, "
                         f"not divisible by groups={groups}")
    out_h = (height + 2 * padding_hw[0] - dilation_hw[0] * (kh - 1) - 1) // stride_hw[0] + 1
    out_w = (width + 2 * padding_hw[1] - dilation_hw[1] * (kw - 1) - 1) // stride_hw[1] + 1
    if out_h < 1 or out_w < 1:
        raise ValueError(f"{_WHERE}: deform_conv2d: empty output ({out_h}x{out_w}) for input "
                         f"{height}x{width}, kernel {kh}x{kw}")
    if offset.dim() != 4 or offset.shape[0] != batch or offset.shape[1] % (2 * taps) != 0:
        raise ValueError(f"{_WHERE}: deform_conv2d: 'offset' must be [B={batch}, 2*G*{taps}, {out_h}, {out_w}], "
                         f"got shape {tuple(offset.shape)}")
    offset_groups = offset.shape[1] // (2 * taps)
    if offset_groups == 0 or in_ch % offset_groups != 0:
        raise ValueError(f"{_WHERE}: deform_conv2d: 'offset' implies {offset_groups} offset groups, "
                         f"which must divide the {in_ch} input channels")
    if tuple(offset.shape[2:]) != (out_h, out_w):
        raise ValueError(f"{_WHERE}: deform_conv2d: 'offset' spatial shape {tuple(offset.shape[2:])} "
                         f"differs from the output shape {(out_h, out_w)}")
    if mask is not None and tuple(mask.shape) != (batch, offset_groups * taps, out_h, out_w):
        raise ValueError(f"{_WHERE}: deform_conv2d: 'mask' must be [{batch}, {offset_groups * taps}, "
                         f"{out_h}, {out_w}], got shape {tuple(mask.shape)}")
    if bias is not None and tuple(bias.shape) != (out_ch,):
        raise ValueError(f"{_WHERE}: deform_conv2d: 'bias' must be [{out_ch}], got shape {tuple(bias.shape)}")
    return _Geometry(stride_hw, padding_hw, dilation_hw, groups, offset_groups, out_h, out_w)


class _Geometry(NamedTuple):
    stride: tuple[int, int]
    padding: tuple[int, int]
    dilation: tuple[int, int]
    groups: int
    offset_groups: int
    out_h: int
    out_w: int


def deform_conv2d(
    input: Tensor,
    offset: Tensor,
    weight: Tensor,
    bias: Tensor | None = None,
    stride: int | tuple[int, int] = 1,
    padding: int | tuple[int, int] = 0,
    dilation: int | tuple[int, int] = 1,
    mask: Tensor | None = None,
) -> Tensor:
    """Modulated deformable 2-D convolution (DCNv2), torchvision semantics.

    Args:
        input: [B, C_in, H, W].
        offset: [B, 2*G*kh*kw, Ho, Wo], (dy, dx) per tap in row-major tap
            order, G = offset groups (C_in must be divisible by G).
        weight: [C_out, C_in/groups, kh, kw].
        bias: [C_out] or None.
        stride, padding, dilation: int or (h, w) pairs.
        mask: [B, G*kh*kw, Ho, Wo] modulation scalars, or None (all ones,
            i.e. DCNv1).

    Returns:
        [B, C_out, Ho, Wo] with Ho = (H + 2*pad_h - dil_h*(kh-1) - 1)//stride_h + 1.

    On CPU with the C++ kernel built (`python -m fdn.nn.build`, run by `make
    setup`) the sampling is the kernel's bilinear im2col, contracted with the
    weight a cache-sized tile at a time (bfloat16 under autocast), with an
    explicit backward. Otherwise, and always while tracing or exporting to
    ONNX, it is `deform_conv2d_reference` (pure torch).
    """
    geo = _check(input, offset, weight, bias, stride, padding, dilation, mask)
    if _use_kernel(input):
        return _deform_conv2d_kernel(input, offset, weight, bias, mask, geo)
    return _deform_conv2d_grid_sample(input, offset, weight, bias, mask, geo)


def deform_conv2d_reference(
    input: Tensor,
    offset: Tensor,
    weight: Tensor,
    bias: Tensor | None = None,
    stride: int | tuple[int, int] = 1,
    padding: int | tuple[int, int] = 0,
    dilation: int | tuple[int, int] = 1,
    mask: Tensor | None = None,
) -> Tensor:
    """The pure-torch deform_conv2d (one grid_sample + one matmul, autograd backward); same arguments.

    Runs on any device, traces and exports to ONNX; the reference the C++
    kernel is tested against.
    """
    geo = _check(input, offset, weight, bias, stride, padding, dilation, mask)
    return _deform_conv2d_grid_sample(input, offset, weight, bias, mask, geo)


_warned: list[bool] = [False]


def _use_kernel(input: Tensor) -> bool:
    """The C++ path: CPU, float32/float64/bfloat16, not tracing or exporting, kernel built."""
    if input.device.type != "cpu" or input.dtype not in (torch.float32, torch.float64, torch.bfloat16):
        return False
    if _ext.tracing():
        return False
    if _ext.available():
        return True
    if not _warned[0]:
        _warned[0] = True
        warnings.warn(f"fdn.nn.deform_conv2d: C++ CPU kernel unavailable ({_ext.why_unavailable()}); "
                      f"using the pure-torch grid_sample path (several times slower)", RuntimeWarning, stacklevel=3)
    return False


#: Bytes of one thread's column tile: it stays in a core's L2 (512 KiB on Zen 2-4,
#: 1-2 MiB on recent Xeons) between the gather and the GEMM.
_TILE_BYTES = 384 * 1024
#: Fewest output pixels per tile: thinner GEMMs lose more to packing the weight than the
#: cache saves (2-core AMD EPYC, one thread: 64-row tiles of a 32-channel layer took 1.5x
#: as long as 128-512-row ones, which all timed alike).
_MIN_TILE_ROWS = 128


def _tile_rows(pixels: int, row_values: int, element_size: int) -> int:
    """Output pixels per tile of the fused im2col + GEMM (fdn::deform_conv2d_forward / _backward).

    As many as fit in _TILE_BYTES, at least _MIN_TILE_ROWS, at most one tile per thread.
    """
    per_thread = -(-pixels // max(1, torch.get_num_threads()))
    fit = _TILE_BYTES // max(1, row_values * element_size)
    return max(1, min(per_thread, max(_MIN_TILE_ROWS, fit)))


class _DeformConv2dGemm(torch.autograd.Function):
    """out [B, Ho, Wo, C_out] = im2col(image [B, H, W, C]) @ matrix^T + bias (C++ kernel), explicit backward.

    The forward keeps the columns [B, Ho, Wo, K, C] for the weight's gradient
    (grad_matrix = grad_out^T @ cols, one GEMM); the input side computes grad_cols =
    grad_out @ matrix a tile at a time and scatters each tile into the image, offset and
    mask gradients while it is in the cache (fdn::deform_conv2d_backward).
    """

    @staticmethod
    def forward(ctx, image: Tensor, offset: Tensor, mask: Tensor, matrix: Tensor,  # type: ignore[override]
                bias: Tensor | None, params: tuple[int, ...], tile_rows: int) -> Tensor:
        output, columns = torch.ops.fdn.deform_conv2d_forward(image, offset, mask, matrix, bias, *params,
                                                              tile_rows, True)
        ctx.save_for_backward(image, offset, mask, matrix, columns)
        ctx.params = params
        ctx.tile_rows = tile_rows
        ctx.has_bias = bias is not None
        return output

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_output: Tensor):  # type: ignore[override]
        image, offset, mask, matrix, columns = ctx.saved_tensors
        grad_rows = grad_output.reshape(-1, matrix.shape[0])  # [B*Ho*Wo, C_out]
        grad_matrix = grad_rows.t().mm(columns.view(-1, matrix.shape[1])) if ctx.needs_input_grad[3] else None
        grad_bias = grad_rows.sum(0) if ctx.has_bias and ctx.needs_input_grad[4] else None
        grad_image = grad_offset = grad_mask = None
        if any(ctx.needs_input_grad[:3]):  # grad_rows @ matrix a tile at a time, scattered while in cache
            grad_image, grad_offset, grad_mask = torch.ops.fdn.deform_conv2d_backward(
                grad_rows, image, offset, mask, matrix, *ctx.params, ctx.tile_rows)
        return grad_image, grad_offset, grad_mask, grad_matrix, grad_bias, None, None


class _ToChannelsLast(torch.autograd.Function):
    """x [B, C, H, W] -> [B, H, W, C] contiguous (free when x is channels-last); the gradient
    comes back in x's own layout: an NCHW input's consumers (ReLU, the residual sums) would
    otherwise run their backward on mixed layouts, several times slower than this one copy."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        ctx.nchw = x.is_contiguous()
        return x.permute(0, 2, 3, 1).contiguous()

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        grad = grad.permute(0, 3, 1, 2)
        return grad.contiguous() if ctx.nchw else grad


def _deform_conv2d_kernel(input: Tensor, offset: Tensor, weight: Tensor, bias: Tensor | None,
                          mask: Tensor | None, geo: _Geometry) -> Tensor:
    batch, in_ch = input.shape[:2]
    out_ch, in_per_group, kh, kw = weight.shape
    taps = kh * kw
    dtype = input.dtype
    # Under CPU autocast the gather and the GEMM run in bfloat16 (half the memory
    # traffic); positions and the modulation stay in the accumulation type.
    if dtype == torch.float32 and torch.is_autocast_enabled("cpu") \
            and torch.get_autocast_dtype("cpu") == torch.bfloat16:
        dtype = torch.bfloat16
    acc = torch.float64 if dtype == torch.float64 else torch.float32
    image = _ToChannelsLast.apply(input.to(dtype))
    # Any strides: the kernel reads the offset branch's channels-last output in place.
    offset = offset.to(acc)
    if mask is None:
        mask = torch.ones(batch, geo.offset_groups * taps, geo.out_h, geo.out_w, dtype=acc, device=input.device)
    mask = mask.to(acc)
    # Weight as [C_out, K*C_in] in the columns' (tap, channel) order; conv
    # groups become a block-diagonal matrix (exact; groups are 1 in fdn's nets).
    if geo.groups == 1:
        matrix = weight.permute(0, 2, 3, 1).reshape(out_ch, taps * in_ch)
    else:
        blocks = weight.reshape(geo.groups, out_ch // geo.groups, in_per_group * taps)
        matrix = torch.block_diag(*blocks.unbind(0)).reshape(out_ch, in_ch, taps).transpose(1, 2)
        matrix = matrix.reshape(out_ch, taps * in_ch)
    matrix = matrix.to(dtype).contiguous()
    bias = bias.to(dtype) if bias is not None else None
    params = (kh, kw, *geo.stride, *geo.padding, *geo.dilation)
    tile = _tile_rows(batch * geo.out_h * geo.out_w, taps * in_ch, image.element_size())
    needs_grad = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (image, offset, mask, matrix, bias))
    if needs_grad:
        output = _DeformConv2dGemm.apply(image, offset, mask, matrix, bias, params, tile)
    else:  # inference: the columns live one tile at a time
        output, _ = torch.ops.fdn.deform_conv2d_forward(image, offset, mask, matrix, bias, *params, tile, False)
    # [B, C_out, Ho, Wo], made contiguous: in fdn's nets a normalisation layer or a ReLU reads it, and
    # group norm's CPU kernels run 4-6x slower on channels-last strides than the copy there and back costs
    return output.permute(0, 3, 1, 2).contiguous()


def _deform_conv2d_grid_sample(input: Tensor, offset: Tensor, weight: Tensor, bias: Tensor | None,
                               mask: Tensor | None, geo: _Geometry) -> Tensor:
    batch, in_ch, height, width = input.shape
    out_ch, in_per_group, kh, kw = weight.shape
    taps = kh * kw
    groups, offset_groups, out_h, out_w = geo.groups, geo.offset_groups, geo.out_h, geo.out_w
    # grid_sample with align_corners=True maps every coordinate of a size-1
    # axis onto its single pixel; append a zero row/column so the divisor is 1
    # and samples between the pixel and "outside" fall off bilinearly, as in
    # torchvision (the zero pixel behaves exactly like the zero padding).
    sample_input = input
    sample_h, sample_w = height, width
    if height == 1 or width == 1:
        sample_input = F.pad(input, (0, 1 if width == 1 else 0, 0, 1 if height == 1 else 0))
        sample_h, sample_w = sample_input.shape[-2:]

    grid = _sampling_grid(offset.to(input.dtype), sample_h, sample_w, (kh, kw), geo.stride,
                          geo.padding, geo.dilation, offset_groups)
    ch_per_offset_group = in_ch // offset_groups
    sampled = F.grid_sample(
        sample_input.reshape(batch * offset_groups, ch_per_offset_group, sample_h, sample_w),
        grid, mode="bilinear", padding_mode="zeros", align_corners=True,
    )  # [B*G, C/G, K*Ho, Wo]
    columns = sampled.view(batch, offset_groups, ch_per_offset_group, taps, out_h * out_w)
    if mask is not None:
        columns = columns * mask.to(input.dtype).reshape(batch, offset_groups, 1, taps, out_h * out_w)
    # Channel index = g*C/G + c, so this view orders columns as (conv group,
    # channel within group, tap), matching weight.view(groups, out/groups, -1).
    columns = columns.reshape(batch, groups, in_per_group * taps, out_h * out_w)
    kernel = weight.reshape(groups, out_ch // groups, in_per_group * taps)
    output = torch.matmul(kernel.unsqueeze(0), columns)  # [B, groups, out/groups, L]
    output = output.reshape(batch, out_ch, out_h, out_w)
    if bias is not None:
        output = output + bias.view(1, out_ch, 1, 1)
    return output


class DeformConv2d(nn.Module):
    """DCNv2 layer that predicts its own offsets and modulation mask.

    A plain convolution with the same geometry as the main kernel predicts
    3*K channels per pixel: 2*K offsets (dy, dx per tap, torchvision layout)
    and K mask logits; mask = 2*sigmoid(logits). The offset branch starts at
    zero weight and bias, so offsets are 0 and the mask is 2*sigmoid(0) = 1:
    at initialisation the layer is exactly `F.conv2d(x, weight, bias, ...)`.

    Attributes `weight` [out_ch, in_ch, k, k] and `bias` [out_ch] mirror
    nn.Conv2d so initialisers can treat both alike.
    """

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        kernel_size: int = 3,
        stride: int = 1,
        padding: int = 1,
        dilation: int = 1,
        bias: bool = True,
    ) -> None:
        super().__init__()
        if in_ch < 1 or out_ch < 1 or kernel_size < 1:
            raise ValueError(f"{_WHERE}: DeformConv2d: need in_ch, out_ch, kernel_size >= 1, got "
                             f"{in_ch}, {out_ch}, {kernel_size}")
        self.in_ch = in_ch
        self.out_ch = out_ch
        self.kernel_size = (kernel_size, kernel_size)
        self.stride = (stride, stride)
        self.padding = (padding, padding)
        self.dilation = (dilation, dilation)
        # Stored channels-last ([C_out, kh, kw, C_in] in memory): that is the C++ kernel's GEMM
        # matrix, so neither the forward's matrix nor the backward's weight gradient is a copy
        # (a 512x512x3x3 weight is 9 MB copied twice a step otherwise). Values, state dicts
        # and checkpoints are those of an nn.Conv2d weight; only the strides differ.
        self.weight = nn.Parameter(torch.empty(out_ch, in_ch, kernel_size, kernel_size,
                                               memory_format=torch.channels_last))
        self.bias = nn.Parameter(torch.empty(out_ch)) if bias else None
        taps = kernel_size * kernel_size
        self.offset_conv = nn.Conv2d(in_ch, 3 * taps, kernel_size, stride=stride, padding=padding,
                                     dilation=dilation, bias=True)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """nn.Conv2d's default init for the main kernel; zero offset branch."""
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.weight.shape[1] * self.weight.shape[2] * self.weight.shape[3]
            bound = 1.0 / math.sqrt(fan_in)
            nn.init.uniform_(self.bias, -bound, bound)
        self.reset_offset_branch()

    def reset_offset_branch(self) -> None:
        """Zero the offset/mask predictor: offsets 0, mask 1 (plain convolution)."""
        nn.init.zeros_(self.offset_conv.weight)
        nn.init.zeros_(self.offset_conv.bias)

    def offsets_and_mask(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x [B, in_ch, H, W] -> (offset [B, 2K, Ho, Wo], mask [B, K, Ho, Wo])."""
        taps = self.kernel_size[0] * self.kernel_size[1]
        prediction = self.offset_conv(x)
        offset, mask_logits = prediction.split((2 * taps, taps), dim=1)
        return offset, 2.0 * torch.sigmoid(mask_logits)

    def forward(self, x: Tensor) -> Tensor:
        """x [B, in_ch, H, W] -> [B, out_ch, Ho, Wo]."""
        offset, mask = self.offsets_and_mask(x)
        return deform_conv2d(x, offset, self.weight, self.bias, stride=self.stride, padding=self.padding,
                             dilation=self.dilation, mask=mask)

    def extra_repr(self) -> str:
        return (f"{self.in_ch}, {self.out_ch}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, dilation={self.dilation}, bias={self.bias is not None}")
