"""U-Net distance decoder with sub-pixel (PixelShuffle) upsampling and ICNR.

Paper, "Deformable Super-Resolution Distance and PoseNet": a monodepth2-like
decoder with skip connections (num_ch_dec = [16, 32, 64, 128, 256]) whose
nearest-neighbour feature upsampling is replaced by sub-pixel convolution
(Shi et al. 2016: a conv to C*r^2 channels, then PixelShuffle(r), r = 2). The
sub-pixel conv is initialised with ICNR (Aitken et al. 2017) so that at
initialisation the pixel-shuffled output equals nearest-neighbour upsampling
of a C-channel convolution, which removes the checkerboard artefacts at the
start of training. With deformable=True the decoder's 3x3 conv blocks are
DCNv2 layers ("we replaced the subsequent layers of the decoder with
deformable convolutions"); the sub-pixel conv and the 3x3 output heads stay
plain convolutions.

Per stage i = 4..0 (monodepth2): x = block(i,0)(x); x = upsample(x);
x = cat(x, skip feature i-1); x = block(i,1)(x); for i in scales the head
gives sigmoid(conv3x3(x)) at scale i, i.e. resolution H/2^i x W/2^i.
"""

from __future__ import annotations

from typing import Literal, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import _ext
from .activation import ELU
from .deform import DeformConv2d
from .resnet import make_norm

__all__ = ["DistanceDecoder", "ConvBlock", "OutputHead", "SubPixelUpsample", "icnr_"]

_WHERE = "fdn/nn/decoder.py"

NUM_CH_DEC = (16, 32, 64, 128, 256)


class _ReflectPad1(torch.autograd.Function):
    """``F.pad(x, (1, 1, 1, 1), mode="reflect")`` of x [..., H, W] (H, W >= 2) by slices.

    The same values and gradient; torch's CPU reflection-pad backward walks the padded map
    pixel by pixel and cost 2% of a 256x128 training step, more than twice these slice
    copies (forward and backward, 6x96x64x128, one EPYC core). The gradient is one copy of
    the interior with the border rows added onto the rows they copy (1 and H-2) and the
    border columns, their corners folded in first, onto columns 1 and W-2 (copying the
    gradient's rows and then its columns took 4x as long at 6x16x128x256).
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:  # type: ignore[override]
        h, w = x.shape[-2:]
        out = x.new_empty((*x.shape[:-2], h + 2, w + 2))
        out[..., 1 : h + 1, 1 : w + 1] = x
        out[..., 0, 1 : w + 1] = x[..., 1, :]
        out[..., h + 1, 1 : w + 1] = x[..., h - 2, :]
        out[..., :, 0] = out[..., :, 2]
        out[..., :, w + 1] = out[..., :, w - 1]
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        h, w = grad.shape[-2] - 2, grad.shape[-1] - 2
        out = grad[..., 1 : h + 1, 1 : w + 1].clone()  # one full-size copy; the rest are borders
        out[..., 1, :] += grad[..., 0, 1 : w + 1]
        out[..., h - 2, :] += grad[..., h + 1, 1 : w + 1]
        # The border columns with their corners folded in first, as the rows were copied.
        left, right = grad[..., 1 : h + 1, 0].clone(), grad[..., 1 : h + 1, w + 1].clone()
        left[..., 1] += grad[..., 0, 0]
        left[..., h - 2] += grad[..., h + 1, 0]
        right[..., 1] += grad[..., 0, w + 1]
        right[..., h - 2] += grad[..., h + 1, w + 1]
        out[..., :, 1] += left
        out[..., :, w - 2] += right
        return out


def _pad1(x: Tensor) -> Tensor:
    """Reflection padding by one pixel (replicate on size-1 axes, where reflect is undefined)."""
    if min(x.shape[-2:]) < 2:
        return F.pad(x, (1, 1, 1, 1), mode="replicate")
    if _ext.tracing():
        return F.pad(x, (1, 1, 1, 1), mode="reflect")
    return _ReflectPad1.apply(x)


def _pixel_shuffle(x: Tensor, scale: int) -> Tensor:
    """``F.pixel_shuffle(x, scale)`` of x [B, C*r^2, H, W] as one view, permute and copy.

    The same values and gradient; torch's CPU pixel_shuffle (and pixel_unshuffle, its
    backward) ran at about half the speed of this permuted copy (fwd+bwd 10 ms against 5.5
    at 1x128x64x128, one EPYC core): 1.3% of a 256x128 training step.
    """
    b, c, h, w = x.shape
    out_c = c // (scale * scale)
    return x.reshape(b, out_c, scale, scale, h, w).permute(0, 1, 4, 2, 5, 3).reshape(b, out_c, h * scale, w * scale)


class _TapSum(torch.autograd.Function):
    """[B, 9, H+2, W+2] per-tap products -> [B, 1, H, W]: out(p) = sum_t taps_t(p + offset_t).

    Summed in float32 when the taps are bfloat16 or float16 (under autocast nine such adds
    would cost the logits their precision); the gradient is each tap's shifted copy of the
    output gradient, written into one buffer (autograd's slice backward would allocate a
    full-size zero tensor per tap).
    """

    @staticmethod
    def forward(ctx, taps: Tensor) -> Tensor:  # type: ignore[override]
        b, k, hp, wp = taps.shape
        h, w = hp - 2, wp - 2
        wide = torch.float32 if taps.dtype in (torch.bfloat16, torch.float16) else taps.dtype
        out = taps[:, 0:1, 0:h, 0:w].to(wide, copy=True)
        for t in range(1, k):
            dy, dx = divmod(t, 3)
            out.add_(taps[:, t : t + 1, dy : dy + h, dx : dx + w])
        ctx.taps_shape, ctx.taps_dtype = taps.shape, taps.dtype
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        b, k, hp, wp = ctx.taps_shape
        h, w = hp - 2, wp - 2
        grad_taps = grad.new_zeros((b, k, hp, wp), dtype=ctx.taps_dtype)
        for t in range(k):
            dy, dx = divmod(t, 3)
            grad_taps[:, t : t + 1, dy : dy + h, dx : dx + w] = grad
        return grad_taps


class OutputHead(nn.Conv2d):
    """The 3x3 distance head, C -> 1 channel on a padded map: ``nn.Conv2d(C, 1, 3)`` computed as
    a 1x1 convolution to its 9 taps and their shifted sum (_TapSum).

    Same parameters (``weight`` [1, C, 3, 3], ``bias`` [1]: checkpoints load unchanged) and the
    same values up to float rounding; oneDNN runs a 1-output-channel 3x3 convolution at a few
    GFLOP/s, so at full resolution the head cost more than the 16-channel block before it
    (fwd+bwd 37 ms against 13 ms at 6x16x128x256, one EPYC core; benchmarks/results/train_speed.json).
    ONNX export traces the plain convolution.
    """

    def __init__(self, in_ch: int) -> None:
        super().__init__(in_ch, 1, kernel_size=3, padding=0)

    def forward(self, x: Tensor) -> Tensor:
        if _ext.tracing():
            return F.conv2d(x, self.weight, self.bias)
        c = self.in_channels
        taps = F.conv2d(x, self.weight.reshape(c, 9).t().reshape(9, c, 1, 1))
        out = _TapSum.apply(taps)
        return out + self.bias.to(out.dtype).view(1, 1, 1, 1)


class ConvBlock(nn.Module):
    """Reflection pad + 3x3 conv (DCNv2 when deformable) + norm + ELU, as monodepth2's ConvBlock."""

    def __init__(self, in_ch: int, out_ch: int, deformable: bool, norm: str) -> None:
        super().__init__()
        if deformable:
            self.conv: nn.Module = DeformConv2d(in_ch, out_ch, kernel_size=3, padding=0, bias=norm == "none")
        else:
            self.conv = nn.Conv2d(in_ch, out_ch, kernel_size=3, padding=0, bias=norm == "none")
        self.norm = make_norm(norm, out_ch)
        self.act = ELU()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.norm(self.conv(_pad1(x))))


def icnr_(weight: Tensor, scale: int = 2, init=nn.init.kaiming_normal_) -> Tensor:
    """ICNR init (Aitken et al. 2017) of a sub-pixel conv weight, in place.

    weight: [C*scale^2, C_in, kh, kw]. A kernel [C, C_in, kh, kw] is drawn
    with `init` and repeated so that output channel c*scale^2 + s (the
    channels PixelShuffle puts into the scale x scale block of channel c)
    equals kernel c for every sub-pixel s. Returns `weight`.
    """
    out_ch = weight.shape[0]
    sub = scale * scale
    if out_ch % sub != 0:
        raise ValueError(f"{_WHERE}: icnr_: weight has {out_ch} output channels, not divisible by {sub}")
    kernel = torch.empty((out_ch // sub,) + tuple(weight.shape[1:]), dtype=weight.dtype, device=weight.device)
    init(kernel)
    with torch.no_grad():
        weight.copy_(kernel.repeat_interleave(sub, dim=0))
    return weight


class SubPixelUpsample(nn.Module):
    """x [B, C, H, W] -> [B, C, 2H, 2W]: reflection pad, 3x3 conv to 4C (ICNR), PixelShuffle(2)."""

    def __init__(self, channels: int, scale: int = 2) -> None:
        super().__init__()
        self.scale = scale
        self.conv = nn.Conv2d(channels, channels * scale * scale, kernel_size=3, padding=0, bias=True)
        self.shuffle = nn.PixelShuffle(scale)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        icnr_(self.conv.weight, self.scale, init=lambda w: nn.init.kaiming_normal_(w, nonlinearity="linear"))
        # Bias repeated per sub-pixel as well (zero), so ICNR holds exactly.
        nn.init.zeros_(self.conv.bias)

    def forward(self, x: Tensor) -> Tensor:
        y = self.conv(_pad1(x))
        if _ext.tracing():
            return self.shuffle(y)  # ONNX's DepthToSpace
        return _pixel_shuffle(y, self.scale)


class NearestUpsample(nn.Module):
    """Nearest-neighbour x2 upsampling (the ablation without super-resolution)."""

    def forward(self, x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=2, mode="nearest")


class DistanceDecoder(nn.Module):
    """Multi-scale sigmoid decoder.

    Args:
        num_ch_enc: encoder channels of the 5 features (strides 2..32).
        scales: output scales, subset of 0..3 (scale s: H/2^s x W/2^s).
        upsample: "pixelshuffle" (sub-pixel conv, ICNR) or "nearest".
        deformable: DCNv2 in the decoder's 3x3 conv blocks.
        norm: "group", "batch" or "none" after each conv block.

    forward(features: list of 5 tensors, feature i [B, num_ch_enc[i], H/2^(i+1), W/2^(i+1)])
        -> {scale: sigmoid [B, 1, H/2^scale, W/2^scale]}, float32 (also under autocast).
    """

    def __init__(
        self,
        num_ch_enc: Sequence[int],
        scales: Sequence[int] = (0, 1, 2, 3),
        upsample: Literal["pixelshuffle", "nearest"] = "pixelshuffle",
        deformable: bool = True,
        norm: str = "group",
    ) -> None:
        super().__init__()
        num_ch_enc = [int(c) for c in num_ch_enc]
        if len(num_ch_enc) != 5:
            raise ValueError(f"{_WHERE}: DistanceDecoder: 'num_ch_enc' must list 5 channel counts, got {num_ch_enc}")
        scales = tuple(int(s) for s in scales)
        if not scales or any(s not in (0, 1, 2, 3, 4) for s in scales) or len(set(scales)) != len(scales):
            raise ValueError(f"{_WHERE}: DistanceDecoder: 'scales' must be distinct values in 0..4, got {scales}")
        if upsample not in ("pixelshuffle", "nearest"):
            raise ValueError(f"{_WHERE}: DistanceDecoder: 'upsample' must be 'pixelshuffle' or 'nearest', "
                             f"got {upsample!r}")
        make_norm(norm, 16)  # validates the norm name early
        self.num_ch_enc = num_ch_enc
        self.num_ch_dec = list(NUM_CH_DEC)
        self.scales = scales
        self.upsample_mode = upsample
        self.deformable = deformable

        self.blocks0 = nn.ModuleList()
        self.upsamplers = nn.ModuleList()
        self.blocks1 = nn.ModuleList()
        for i in range(4, -1, -1):
            in_ch = num_ch_enc[-1] if i == 4 else self.num_ch_dec[i + 1]
            out_ch = self.num_ch_dec[i]
            self.blocks0.append(ConvBlock(in_ch, out_ch, deformable, norm))
            self.upsamplers.append(SubPixelUpsample(out_ch) if upsample == "pixelshuffle" else NearestUpsample())
            in_ch = out_ch + (num_ch_enc[i - 1] if i > 0 else 0)
            self.blocks1.append(ConvBlock(in_ch, out_ch, deformable, norm))
        self.heads = nn.ModuleDict({str(s): OutputHead(self.num_ch_dec[s]) for s in scales})

    def forward(self, features: Sequence[Tensor]) -> dict[int, Tensor]:
        if len(features) != 5:
            raise ValueError(f"{_WHERE}: DistanceDecoder: expected 5 encoder features, got {len(features)}")
        outputs: dict[int, Tensor] = {}
        x = features[-1]
        for stage, i in enumerate(range(4, -1, -1)):
            x = self.upsamplers[stage](self.blocks0[stage](x))
            if i > 0:
                skip = features[i - 1]
                if skip.shape[-2:] != x.shape[-2:]:
                    raise ValueError(f"{_WHERE}: DistanceDecoder: feature {i - 1} has size {tuple(skip.shape[-2:])}"
                                     f" but the upsampled decoder map has {tuple(x.shape[-2:])}; the input "
                                     f"height and width must be multiples of 32")
                x = torch.cat((x, skip), dim=1)
            x = self.blocks1[stage](x)
            if i in self.scales:
                # float32 before the sigmoid: under bfloat16 autocast the head's
                # logits would otherwise map to distance with ~0.2 m resolution.
                logits = self.heads[str(i)](_pad1(x))
                if logits.dtype in (torch.bfloat16, torch.float16):
                    logits = logits.float()
                outputs[i] = torch.sigmoid(logits)
        return dict(sorted(outputs.items()))
