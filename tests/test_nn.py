"""Tests of fdn.nn: DCNv2, ResNet encoders, ICNR decoder, DistanceNet, PoseNet.

The deformable convolution is checked against independent references:
F.conv2d (zero offsets, integer shifts), hand-computed bilinear values, a
gather-based re-implementation of torchvision's bilinear_interpolate (four
corners, floor, validity per corner; no grid_sample), and finite differences.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fdn.nn import _ext
from fdn.nn import (
    DeformConv2d,
    DistanceDecoder,
    DistanceNet,
    PoseNet,
    ResNetEncoder,
    SubPixelUpsample,
    count_deformable,
    deform_conv2d,
    deform_conv2d_reference,
    sigmoid_to_depth,
    sigmoid_to_distance,
)


def _reference_deform_conv2d(x, offset, weight, bias, stride, padding, dilation, mask):
    """torchvision's DCNv2 written out: floor/ceil corners gathered by index, zero outside."""
    batch, in_ch, height, width = x.shape
    out_ch, in_per_group, kh, kw = weight.shape
    groups = in_ch // in_per_group
    taps = kh * kw
    out_h, out_w = offset.shape[-2:]
    offset_groups = offset.shape[1] // (2 * taps)
    cpg = in_ch // offset_groups
    tap_y, tap_x = torch.meshgrid(torch.arange(kh), torch.arange(kw), indexing="ij")
    tap_y = tap_y.reshape(taps, 1, 1).to(x.dtype) * dilation
    tap_x = tap_x.reshape(taps, 1, 1).to(x.dtype) * dilation
    base_y = tap_y + (torch.arange(out_h, dtype=x.dtype) * stride - padding).view(1, out_h, 1)
    base_x = tap_x + (torch.arange(out_w, dtype=x.dtype) * stride - padding).view(1, 1, out_w)
    off = offset.view(batch, offset_groups, taps, 2, out_h, out_w)
    pos_y = base_y + off[:, :, :, 0]
    pos_x = base_x + off[:, :, :, 1]  # [B, G, K, Ho, Wo]
    y0, x0 = torch.floor(pos_y), torch.floor(pos_x)
    ly, lx = pos_y - y0, pos_x - x0
    flat = x.view(batch, offset_groups, cpg, height * width)
    value = torch.zeros(batch, offset_groups, cpg, taps * out_h * out_w, dtype=x.dtype)
    for dy in (0, 1):
        for dx in (0, 1):
            yi, xi = y0 + dy, x0 + dx
            corner_weight = (ly if dy else 1 - ly) * (lx if dx else 1 - lx)
            inside = (yi >= 0) & (yi <= height - 1) & (xi >= 0) & (xi <= width - 1)
            index = (yi.clamp(0, height - 1) * width + xi.clamp(0, width - 1)).long()
            index = index.view(batch, offset_groups, 1, -1).expand(-1, -1, cpg, -1)
            scale = (corner_weight * inside).view(batch, offset_groups, 1, -1)
            value = value + flat.gather(3, index) * scale
    value = value.view(batch, offset_groups, cpg, taps, out_h, out_w)
    if mask is not None:
        value = value * mask.view(batch, offset_groups, 1, taps, out_h, out_w)
    value = value.reshape(batch, groups, in_per_group, taps, out_h, out_w)
    kernel = weight.view(groups, out_ch // groups, in_per_group, taps)
    out = torch.einsum("bgckhw,gock->bgohw", value, kernel).reshape(batch, out_ch, out_h, out_w)
    if bias is not None:
        out = out + bias.view(1, -1, 1, 1)
    return out


def _kernel_deform_conv2d(*args, **kwargs):
    """deform_conv2d through the C++ kernel (skips the test where it is not built)."""
    if not _ext.available():
        pytest.skip(f"C++ deformable kernel unavailable: {_ext.why_unavailable()}")
    return deform_conv2d(*args, **kwargs)


# Both implementations face the same independent references.
_IMPLS = pytest.mark.parametrize("impl", [_kernel_deform_conv2d, deform_conv2d_reference], ids=["kernel", "torch"])


# (stride, padding, dilation, groups, offset_groups, kernel, H, W)
_COMBOS = [
    (1, 1, 1, 1, 1, 3, 7, 9),
    (2, 1, 1, 2, 1, 3, 8, 7),
    (1, 2, 2, 1, 2, 3, 9, 9),
    (2, 0, 1, 4, 2, 3, 10, 11),
    (1, 0, 1, 1, 1, 1, 6, 5),
    (1, 1, 1, 2, 4, 3, 1, 6),   # H == 1
    (1, 1, 1, 1, 1, 3, 1, 1),   # H == W == 1
]


@_IMPLS
@pytest.mark.parametrize("stride,padding,dilation,groups,offset_groups,k,height,width", _COMBOS)
def test_zero_offsets_unit_mask_equal_conv2d(stride, padding, dilation, groups, offset_groups, k, height, width,
                                             impl):
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(2, 8, height, width, generator=gen, dtype=torch.float64)
    w = torch.randn(4, 8 // groups, k, k, generator=gen, dtype=torch.float64)
    b = torch.randn(4, generator=gen, dtype=torch.float64)
    ref = F.conv2d(x, w, b, stride, padding, dilation, groups)
    out_h, out_w = ref.shape[-2:]
    offset = torch.zeros(2, 2 * offset_groups * k * k, out_h, out_w, dtype=torch.float64)
    mask = torch.ones(2, offset_groups * k * k, out_h, out_w, dtype=torch.float64)
    torch.testing.assert_close(impl(x, offset, w, b, stride, padding, dilation, mask), ref)
    # mask=None means an all-ones mask (DCNv1).
    torch.testing.assert_close(impl(x, offset, w, b, stride, padding, dilation), ref)


@pytest.mark.parametrize("shift_y,shift_x", [(1, -2), (-3, 0), (2, 3)])
def test_integer_offsets_shift_exactly(shift_y, shift_x):
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(1, 4, 9, 10, generator=gen)
    w = torch.randn(3, 4, 3, 3, generator=gen)
    # Sampling at (y + sy, x + sx) == a plain 3x3 conv over the zero-padded input
    # read from a window moved by (sy, sx); the window includes the 1-pixel
    # padding ring, so samples beyond the crop still come from the true input.
    pad = 5
    padded = F.pad(x, (pad, pad, pad, pad))
    top, left = pad + shift_y - 1, pad + shift_x - 1
    shifted = padded[:, :, top: top + 9 + 2, left: left + 10 + 2]
    ref = F.conv2d(shifted, w, padding=0)
    offset = torch.zeros(1, 18, 9, 10)
    offset[:, 0::2] = float(shift_y)
    offset[:, 1::2] = float(shift_x)
    out = deform_conv2d(x, offset, w, padding=1)
    torch.testing.assert_close(out, ref, atol=1e-4, rtol=1e-4)


@_IMPLS
def test_fractional_offset_hand_computed_bilinear(impl):
    x = torch.tensor([[1.0, 2.0, 4.0], [8.0, 16.0, 32.0]], dtype=torch.float64).view(1, 1, 2, 3)
    w = torch.ones(1, 1, 1, 1, dtype=torch.float64)
    offset = torch.zeros(1, 2, 2, 3, dtype=torch.float64)
    # Output pixel (0, 0) samples (y, x) = (0.25, 0.5):
    # 0.75*(0.5*1 + 0.5*2) + 0.25*(0.5*8 + 0.5*16) = 1.125 + 3 = 4.125.
    offset[0, 0, 0, 0], offset[0, 1, 0, 0] = 0.25, 0.5
    # Output pixel (1, 2) samples (1.5, 2.0): half in the image: 0.5*32 + 0.5*0 = 16.
    offset[0, 0, 1, 2] = 0.5
    # Output pixel (0, 1) samples (-0.25, 0.75): top row outside (zero);
    # 0.75*(0.25*1 + 0.75*2) = 1.3125.
    offset[0, 0, 0, 1], offset[0, 1, 0, 1] = -0.25, -0.25
    # Output pixel (1, 0) samples (1, -1): a full pixel outside -> 0.
    offset[0, 1, 1, 0] = -1.0
    out = impl(x, offset, w)
    assert out[0, 0, 0, 0].item() == pytest.approx(4.125)
    assert out[0, 0, 1, 2].item() == pytest.approx(16.0)
    assert out[0, 0, 0, 1].item() == pytest.approx(1.3125)
    assert out[0, 0, 1, 0].item() == pytest.approx(0.0, abs=1e-12)
    assert out[0, 0, 0, 2].item() == pytest.approx(4.0)  # untouched pixel
    # Mask scales the sample: 0.5 * 4.125.
    mask = torch.ones(1, 1, 2, 3, dtype=torch.float64)
    mask[0, 0, 0, 0] = 0.5
    assert impl(x, offset, w, mask=mask)[0, 0, 0, 0].item() == pytest.approx(2.0625)


@_IMPLS
@pytest.mark.parametrize("stride,padding,dilation,groups,offset_groups,k,height,width", _COMBOS)
def test_random_offsets_match_gather_reference(stride, padding, dilation, groups, offset_groups, k,
                                               height, width, impl):
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(2, 8, height, width, generator=gen, dtype=torch.float64)
    w = torch.randn(4, 8 // groups, k, k, generator=gen, dtype=torch.float64)
    b = torch.randn(4, generator=gen, dtype=torch.float64)
    out_h = (height + 2 * padding - dilation * (k - 1) - 1) // stride + 1
    out_w = (width + 2 * padding - dilation * (k - 1) - 1) // stride + 1
    # Offsets up to +-3 px: many samples straddle or leave the border.
    offset = 6 * torch.rand(2, 2 * offset_groups * k * k, out_h, out_w, generator=gen, dtype=torch.float64) - 3
    mask = torch.rand(2, offset_groups * k * k, out_h, out_w, generator=gen, dtype=torch.float64)
    ref = _reference_deform_conv2d(x, offset, w, b, stride, padding, dilation, mask)
    out = impl(x, offset, w, b, stride, padding, dilation, mask)
    torch.testing.assert_close(out, ref)


def test_zero_mask_gives_bias_only():
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(2, 4, 6, 6, generator=gen)
    w = torch.randn(5, 4, 3, 3, generator=gen)
    b = torch.randn(5, generator=gen)
    offset = torch.randn(2, 18, 6, 6, generator=gen)
    out = deform_conv2d(x, offset, w, b, padding=1, mask=torch.zeros(2, 9, 6, 6))
    torch.testing.assert_close(out, b.view(1, 5, 1, 1).expand(2, 5, 6, 6))


@_IMPLS
def test_gradcheck_input_offset_mask_weight(impl):
    gen = torch.Generator().manual_seed(5)
    x = torch.randn(1, 2, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    w = torch.randn(2, 2, 3, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.randn(2, generator=gen, dtype=torch.float64, requires_grad=True)
    # Integer part in {-1, 0, 1}, fractional part in [0.2, 0.8]: away from the
    # kinks of bilinear interpolation at integer positions.
    whole = torch.randint(-1, 2, (1, 18, 4, 5), generator=gen).to(torch.float64)
    frac = 0.2 + 0.6 * torch.rand(1, 18, 4, 5, generator=gen, dtype=torch.float64)
    offset = (whole + frac).requires_grad_(True)
    mask = torch.rand(1, 9, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)

    def fn(x_, offset_, mask_, w_, b_):
        return impl(x_, offset_, w_, b_, padding=1, mask=mask_)

    assert torch.autograd.gradcheck(fn, (x, offset, mask, w, b), eps=1e-6, atol=1e-5)


def test_bad_shapes_raise_clear_errors():
    x = torch.randn(1, 4, 5, 5)
    w = torch.randn(2, 4, 3, 3)
    with pytest.raises(ValueError, match="offset"):
        deform_conv2d(x, torch.zeros(1, 17, 5, 5), w, padding=1)
    with pytest.raises(ValueError, match="offset"):
        deform_conv2d(x, torch.zeros(1, 18, 4, 5), w, padding=1)
    with pytest.raises(ValueError, match="mask"):
        deform_conv2d(x, torch.zeros(1, 18, 5, 5), w, padding=1, mask=torch.ones(1, 8, 5, 5))
    with pytest.raises(ValueError, match="offset groups"):
        deform_conv2d(x, torch.zeros(1, 54, 5, 5), w, padding=1)  # 3 groups do not divide 4 channels


def test_deformconv2d_module_is_plain_conv_at_init_and_learns_offsets():
    torch.manual_seed(6)
    layer = DeformConv2d(6, 5, kernel_size=3, stride=2, padding=1)
    x = torch.randn(2, 6, 9, 8)
    ref = F.conv2d(x, layer.weight, layer.bias, stride=2, padding=1)
    out = layer(x)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    # The offset/mask branch receives gradient, so offsets can be learned.
    out.square().sum().backward()
    assert layer.offset_conv.weight.grad is not None
    assert layer.offset_conv.weight.grad.abs().sum() > 0
    # And it is live: non-zero offsets change the output.
    with torch.no_grad():
        layer.offset_conv.bias[:18].fill_(0.5)
    assert (layer(x) - ref).abs().max() > 1e-3


def test_deformconv2d_layouts_weight_channels_last_output_nchw_input_gradient_as_the_input():
    """The weight is stored channels-last (the kernel's GEMM matrix, no copy): an nn.Conv2d state dict
    loads into it and keeps the layout, its gradient equals the pure-torch reference's and keeps the
    layout (autograd takes it without a copy), and an Adam step keeps it. The output is NCHW, the
    input's gradient the reference's in the input's own layout."""
    cl = torch.channels_last
    torch.manual_seed(8)
    layer = DeformConv2d(6, 5, kernel_size=3, padding=1)
    assert layer.weight.is_contiguous(memory_format=cl) and not layer.weight.is_contiguous()
    plain = nn.Conv2d(6, 5, 3, padding=1)  # an NCHW state dict, e.g. an older checkpoint's
    state = {**layer.state_dict(), "weight": plain.weight.detach().clone(), "bias": plain.bias.detach().clone()}
    layer.load_state_dict(state)
    assert layer.weight.is_contiguous(memory_format=cl)
    assert torch.equal(layer.weight, plain.weight)
    with torch.no_grad():
        layer.offset_conv.bias[:18].uniform_(-1.5, 1.5, generator=torch.Generator().manual_seed(9))
    x = torch.randn(2, 6, 7, 9, requires_grad=True)
    offset, mask = (t.detach() for t in layer.offsets_and_mask(x))
    out = _kernel_deform_conv2d(x, offset, layer.weight, layer.bias, padding=1, mask=mask)
    assert out.is_contiguous()  # NCHW for the group norm after it
    out.square().sum().backward()
    weight = plain.weight.detach().clone().requires_grad_()
    x_ref = x.detach().clone().requires_grad_()
    deform_conv2d_reference(x_ref, offset, weight, plain.bias.detach(), padding=1, mask=mask).square().sum().backward()
    torch.testing.assert_close(layer.weight.grad, weight.grad, atol=1e-4, rtol=1e-4)
    assert layer.weight.grad.is_contiguous(memory_format=cl)
    torch.testing.assert_close(x.grad, x_ref.grad, atol=1e-4, rtol=1e-4)
    assert x.grad.is_contiguous()  # the input's gradient in the input's layout (NCHW here) ...
    x_cl = x.detach().contiguous(memory_format=cl).requires_grad_()
    _kernel_deform_conv2d(x_cl, offset, layer.weight, layer.bias, padding=1, mask=mask).square().sum().backward()
    assert x_cl.grad.is_contiguous(memory_format=cl)  # ... and channels-last for a channels-last input
    torch.testing.assert_close(x_cl.grad, x_ref.grad, atol=1e-4, rtol=1e-4)
    torch.optim.Adam(layer.parameters(), lr=1e-3, fused=True).step()
    assert layer.weight.is_contiguous(memory_format=cl)


@pytest.mark.parametrize("shape", [(2, 3, 5, 7), (1, 2, 2, 2), (1, 1, 2, 9), (3, 4, 8, 2)])
def test_reflection_pad_by_slices_equals_torch_in_value_and_gradient(shape):
    """The decoder's one-pixel reflection pad (slices, explicit backward) against F.pad's reflect mode:
    equal values, equal gradients for a random upstream gradient (exact: each input pixel's sum has at
    most four terms, added in the same order), gradcheck in float64; size-1 axes replicate."""
    from fdn.nn.decoder import _pad1

    x = torch.randn(shape, dtype=torch.float64, requires_grad=True)
    ours, theirs = _pad1(x), F.pad(x, (1, 1, 1, 1), mode="reflect")
    assert torch.equal(ours, theirs)
    upstream = torch.randn_like(theirs)
    (g_ours,) = torch.autograd.grad(ours, x, upstream)
    (g_theirs,) = torch.autograd.grad(theirs, x, upstream)
    torch.testing.assert_close(g_ours, g_theirs, rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(_pad1, (x,))
    thin = torch.randn(1, 2, 1, 5)
    assert torch.equal(_pad1(thin), F.pad(thin, (1, 1, 1, 1), mode="replicate"))


@pytest.mark.parametrize("scale", [2, 3])
def test_pixel_shuffle_by_permute_equals_torch_in_value_and_gradient(scale):
    """The sub-pixel upsampler's shuffle (a view, a permute and one copy) against F.pixel_shuffle:
    the same values and the same gradient (both are permutations, so exactly), and the module
    uses it outside tracing and nn.PixelShuffle while tracing (ONNX's DepthToSpace)."""
    from fdn.nn.decoder import _pixel_shuffle

    x = torch.randn(2, 3 * scale * scale, 5, 7, dtype=torch.float64, requires_grad=True)
    ours, theirs = _pixel_shuffle(x, scale), F.pixel_shuffle(x, scale)
    assert torch.equal(ours, theirs)
    upstream = torch.randn_like(theirs)
    assert torch.equal(*(torch.autograd.grad(y, x, upstream)[0] for y in (ours, theirs)))
    up = SubPixelUpsample(channels=4).double()
    image = torch.randn(1, 4, 6, 5, dtype=torch.float64)
    with torch.no_grad():
        traced = torch.jit.trace(up, image)
        assert torch.equal(up(image), traced(image))
    assert "pixel_shuffle" in str(traced.inlined_graph)


def test_icnr_pixelshuffle_equals_nearest_upsampling_at_init():
    torch.manual_seed(7)
    up = SubPixelUpsample(channels=5)
    x = torch.randn(2, 5, 6, 7)
    out = up(x)
    # Independent reference: a C-channel conv (the ICNR kernel: every 4th
    # filter) on the same reflection-padded input, then nearest upsampling.
    kernel, bias = up.conv.weight[0::4], up.conv.bias[0::4]
    conv = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), kernel, bias)
    ref = F.interpolate(conv, scale_factor=2, mode="nearest")
    assert out.shape == (2, 5, 12, 14)
    torch.testing.assert_close(out, ref)
    # All four sub-pixel filters of a channel are identical, and not zero.
    weights = up.conv.weight.view(5, 4, *up.conv.weight.shape[1:])
    assert torch.equal(weights, weights[:, :1].expand_as(weights))
    assert weights.abs().sum() > 0


@pytest.mark.parametrize("num_layers,channels,n_deform", [(18, [64, 64, 128, 256, 512], 12),
                                                          (50, [64, 256, 512, 1024, 2048], 13)])
def test_encoder_shapes_strides_and_deformable_count(num_layers, channels, n_deform):
    torch.manual_seed(8)
    enc = ResNetEncoder(num_layers=num_layers)
    assert enc.num_ch_enc == channels
    # Paper: 12 deformable layers in ResNet18 (conv3-conv5, 2 blocks x 2 convs);
    # a bottleneck has one 3x3, so ResNet50 has 4 + 6 + 3 = 13.
    assert count_deformable(enc) == n_deform
    assert count_deformable(enc.layer1) == 0 and count_deformable(enc.conv1) == 0
    assert all(count_deformable(stage) > 0 for stage in (enc.layer2, enc.layer3, enc.layer4))
    norms = [m for m in enc.modules() if isinstance(m, nn.GroupNorm)]
    assert norms and all(m.num_groups == 32 for m in norms)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in enc.modules())
    with torch.no_grad():
        feats = enc(torch.rand(1, 3, 64, 96))
    assert len(feats) == 5
    for i, (f, c) in enumerate(zip(feats, channels)):
        stride = 2 ** (i + 1)
        assert f.shape == (1, c, 64 // stride, 96 // stride)


def test_encoder_batchnorm_plain_and_six_channels():
    enc = ResNetEncoder(18, in_channels=6, norm="batch", deformable=False)
    assert count_deformable(enc) == 0
    assert any(isinstance(m, nn.BatchNorm2d) for m in enc.modules())
    assert not any(isinstance(m, nn.GroupNorm) for m in enc.modules())
    assert enc.conv1.weight.shape == (64, 6, 7, 7)
    enc.eval()
    with torch.no_grad():
        assert enc(torch.rand(2, 6, 64, 64))[-1].shape == (2, 512, 2, 2)
    with pytest.raises(ValueError, match="num_layers"):
        ResNetEncoder(34)
    with pytest.raises(ValueError, match="norm"):
        ResNetEncoder(18, norm="layer")


def test_deformable_encoder_equals_plain_encoder_at_init():
    """He init must not touch the offset branches: with the same main weights
    (and the normalisation inside), the deformable encoder equals the plain one."""
    torch.manual_seed(9)
    deformable = ResNetEncoder(18, deformable=True)
    plain = ResNetEncoder(18, deformable=False)
    missing, unexpected = plain.load_state_dict(deformable.state_dict(), strict=False)
    assert not missing and unexpected and all("offset_conv" in key for key in unexpected)
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        for a, b in zip(deformable(x), plain(x)):
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    # Input normalisation (x - 0.45) / 0.225 happens inside: a constant 0.45 image
    # gives the same first feature as a zero image through the bare conv1 + norm + relu.
    with torch.no_grad():
        first = plain(torch.full((1, 3, 64, 64), 0.45))[0]
        bare = plain.relu(plain.norm1(plain.conv1(torch.zeros(1, 3, 64, 64))))
    torch.testing.assert_close(first, bare)


@pytest.mark.parametrize("upsample", ["pixelshuffle", "nearest"])
def test_decoder_output_scales(upsample):
    torch.manual_seed(10)
    channels = [64, 64, 128, 256, 512]
    dec = DistanceDecoder(channels, scales=(0, 2), upsample=upsample, deformable=False)
    feats = [torch.randn(1, c, 64 // 2 ** (i + 1), 32 // 2 ** (i + 1)) for i, c in enumerate(channels)]
    out = dec(feats)
    assert sorted(out) == [0, 2]
    assert out[0].shape == (1, 1, 64, 32) and out[2].shape == (1, 1, 16, 8)
    assert all(((o > 0) & (o < 1)).all() for o in out.values())
    n_sub = sum(isinstance(m, SubPixelUpsample) for m in dec.modules())
    assert n_sub == (5 if upsample == "pixelshuffle" else 0)


@pytest.mark.slow
@pytest.mark.parametrize("output,deformable,width,height", [("distance", True, 256, 128),
                                                            ("depth", False, 64, 32)])
def test_distancenet_outputs_range_and_shapes(output, deformable, width, height):
    torch.manual_seed(11)
    net = DistanceNet(18, deformable=deformable, output=output, min_value=0.5, max_value=40.0)
    assert count_deformable(net.encoder) == (12 if deformable else 0)
    assert count_deformable(net.decoder) == (10 if deformable else 0)
    image = torch.rand(1, 3, height, width)
    with torch.no_grad():
        out = net(image)
        sig = net.forward_sigmoid(image)
    assert sorted(out) == [0, 1, 2, 3]
    for s in range(4):
        assert out[s].shape == (1, 1, height // 2 ** s, width // 2 ** s)
        assert (out[s] >= 0.5).all() and (out[s] <= 40.0).all()
        expected = sigmoid_to_distance(sig[s], 0.5, 40.0) if output == "distance" else sigmoid_to_depth(sig[s], 0.5, 40.0)
        torch.testing.assert_close(out[s], expected)
    with pytest.raises(ValueError, match="multiples of 32"):
        net(torch.rand(1, 3, 100, 256))


def test_sigmoid_mappings_endpoints():
    sigma = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    distance = sigmoid_to_distance(sigma, 0.1, 100.0)
    torch.testing.assert_close(distance, torch.tensor([0.1, 50.05, 100.0], dtype=torch.float64))
    depth = sigmoid_to_depth(sigma, 0.1, 100.0)
    # sigma 0 -> 1/min_disp = max_depth, sigma 1 -> min_depth, midpoint: 1 / mean of the disparities.
    torch.testing.assert_close(depth, torch.tensor([100.0, 1.0 / (0.5 * (10.0 + 0.01)), 0.1], dtype=torch.float64))
    with pytest.raises(ValueError, match="min_depth"):
        sigmoid_to_depth(sigma, 0.0, 10.0)
    with pytest.raises(ValueError, match="max_distance"):
        sigmoid_to_distance(sigma, 5.0, 1.0)


@pytest.mark.parametrize("net_kind", ["pose", "distance"])
def test_gradients_reach_every_parameter(net_kind):
    torch.manual_seed(12)
    # 64 x 32 images keep the backward cheap; the pose decoder then sees a 1 x 2
    # map, which also exercises deform_conv2d's size-1 path.
    target, source = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    if net_kind == "distance":
        target = target[:1]
    if net_kind == "pose":
        net = PoseNet(18, deformable=True)
        assert count_deformable(net.encoder) == 12 and count_deformable(net.decoder) == 2
        euler, translation = net(target, source)
        assert euler.shape == (2, 3) and translation.shape == (2, 3)
        # Initial poses are small (output scaled by 0.01).
        assert euler.abs().max() < 0.05 and translation.abs().max() < 0.05
        loss = euler.square().sum() + (translation - 1.0).square().sum()
    else:
        net = DistanceNet(18, deformable=True)
        loss = sum(o.mean() for o in net(target).values())
    loss.backward()
    missing = [name for name, p in net.named_parameters() if p.grad is None]
    assert not missing, missing
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())
    # Gradients are not only present but non-zero in (almost) every tensor; the
    # offset branches included, so the deformation can be learned from init.
    zero = [name for name, p in net.named_parameters() if p.grad.abs().sum() == 0]
    assert not zero, zero


def test_an_inverse_distance_head_is_one_over_a_linear_map_of_the_sigmoid():
    """model.output_mapping = inverse on a distance network: D = 1 / (a sigma + b), a = 1/min - 1/max, b = 1/max."""
    net = DistanceNet(deformable=False, output="distance", mapping="inverse", min_value=0.5, max_value=40.0)
    sigma = torch.tensor([0.0, 0.25, 1.0], dtype=torch.float64)
    a, b = 1 / 0.5 - 1 / 40.0, 1 / 40.0
    torch.testing.assert_close(net.to_output(sigma), 1.0 / (a * sigma + b))  # 40 m at sigma 0, 0.5 m at 1
    assert (net.output, net.mapping) == ("distance", "inverse")
    assert DistanceNet(deformable=False, output="distance").mapping == "linear"  # the paper's choices
    assert DistanceNet(deformable=False, output="depth").mapping == "inverse"
    with pytest.raises(ValueError, match="'mapping' must be"):
        DistanceNet(deformable=False, mapping="log")


def test_output_mapping_reaches_the_network_and_a_resume_refuses_a_change():
    from fdn.checkpoint import architecture_changes, build_networks
    from fdn.config import ConfigError, load_config

    inverse = load_config("smoke", ["model.output_mapping=inverse"])
    net, _ = build_networks(inverse)
    assert (net.output, net.mapping) == ("distance", "inverse")
    assert build_networks(load_config("smoke"))[0].mapping == "linear"  # "auto": the paper's
    assert architecture_changes(load_config("smoke"), inverse) == ["model.output_mapping ('auto' -> 'inverse')"]
    with pytest.raises(ConfigError, match="model.output_mapping: must be one of"):
        load_config("smoke", ["model.output_mapping=log"])


@pytest.mark.parametrize("output,value,mapping", [("distance", 10.0, None), ("distance", 0.5, None), ("depth", 10.0, None),
                                                  ("depth", 2.0, None), ("distance", 6.0, "inverse"),
                                                  ("depth", 6.0, "linear")])  # fmt: skip
def test_initial_output_value(output, value, mapping):
    # The head biases map a zero pre-activation to `value`; with the heads' weights
    # zeroed too, every output pixel at every scale must equal it exactly.
    net = DistanceNet(deformable=False, output=output, init_value=value, mapping=mapping)
    for head in net.decoder.heads.values():
        torch.nn.init.zeros_(head.weight)
    out = net(torch.rand(1, 3, 64, 64))
    for scale, d in out.items():
        torch.testing.assert_close(d, torch.full_like(d, value), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="init_value"):
        DistanceNet(deformable=False, output=output, init_value=200.0, mapping=mapping)


# --- the C++ kernel against the pure-torch reference; dispatch; precision ----

@pytest.mark.parametrize("stride,padding,dilation,groups,offset_groups,k,height,width", _COMBOS)
def test_kernel_gradients_match_reference(stride, padding, dilation, groups, offset_groups, k, height, width):
    gen = torch.Generator().manual_seed(11)
    x = torch.randn(2, 8, height, width, generator=gen, dtype=torch.float64, requires_grad=True)
    w = torch.randn(4, 8 // groups, k, k, generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.randn(4, generator=gen, dtype=torch.float64, requires_grad=True)
    out_h = (height + 2 * padding - dilation * (k - 1) - 1) // stride + 1
    out_w = (width + 2 * padding - dilation * (k - 1) - 1) // stride + 1
    # Fractional parts in [0.1, 0.9]: the offset gradient is discontinuous at integers.
    whole = torch.randint(-3, 3, (2, 2 * offset_groups * k * k, out_h, out_w), generator=gen).to(torch.float64)
    offset = (whole + 0.1 + 0.8 * torch.rand(whole.shape, generator=gen, dtype=torch.float64)).requires_grad_(True)
    mask = torch.rand(2, offset_groups * k * k, out_h, out_w, generator=gen, dtype=torch.float64,
                      requires_grad=True)
    grad_out = torch.randn(2, 4, out_h, out_w, generator=gen, dtype=torch.float64)
    inputs = (x, offset, mask, w, b)
    fast = _kernel_deform_conv2d(x, offset, w, b, stride, padding, dilation, mask)
    ref = deform_conv2d_reference(x, offset, w, b, stride, padding, dilation, mask)
    torch.testing.assert_close(fast, ref)
    for name, g_fast, g_ref in zip(("input", "offset", "mask", "weight", "bias"),
                                   torch.autograd.grad(fast, inputs, grad_out),
                                   torch.autograd.grad(ref, inputs, grad_out)):
        torch.testing.assert_close(g_fast, g_ref, msg=lambda m, name=name: f"grad {name}: {m}")


def test_kernel_gradcheck_near_borders_float64():
    """float64 gradcheck of the explicit backward with samples straddling every border."""
    gen = torch.Generator().manual_seed(12)
    x = torch.randn(2, 3, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    w = torch.randn(2, 3, 3, 3, generator=gen, dtype=torch.float64)
    whole = torch.randint(-4, 4, (2, 18, 5, 6), generator=gen).to(torch.float64)
    offset = (whole + 0.15 + 0.7 * torch.rand(whole.shape, generator=gen, dtype=torch.float64)).requires_grad_(True)
    mask = torch.rand(2, 9, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, o, m: _kernel_deform_conv2d(a, o, w, padding=1, mask=m),
                                    (x, offset, mask), eps=1e-6, atol=1e-6)


def test_fallback_without_kernel_warns_once_and_matches(monkeypatch):
    from fdn.nn import deform

    gen = torch.Generator().manual_seed(13)
    x = torch.randn(1, 4, 6, 7, generator=gen)
    w = torch.randn(3, 4, 3, 3, generator=gen)
    offset = 2 * torch.randn(1, 18, 6, 7, generator=gen)
    monkeypatch.setattr(deform._ext, "available", lambda: False)
    monkeypatch.setattr(deform._ext, "why_unavailable", lambda: "not built")
    monkeypatch.setattr(deform, "_warned", [False])
    with pytest.warns(RuntimeWarning, match="not built"):
        out = deform_conv2d(x, offset, w, padding=1)
    torch.testing.assert_close(out, _reference_deform_conv2d(x, offset, w, None, 1, 1, 1, None))


def test_tracing_uses_the_pure_torch_path():
    """The ONNX-export contract: a traced graph holds grid_sample, never the C++ op."""
    torch.manual_seed(14)
    layer = DeformConv2d(4, 3)
    with torch.no_grad():
        layer.offset_conv.bias.normal_()
    x = torch.randn(1, 4, 8, 9)
    traced = torch.jit.trace(layer, x, check_trace=False)
    graph = str(traced.inlined_graph)
    assert "grid_sampler" in graph and "fdn::" not in graph
    torch.testing.assert_close(traced(x), layer(x), atol=1e-5, rtol=1e-5)


def test_kernel_bfloat16_autocast_close_to_float32():
    gen = torch.Generator().manual_seed(15)
    x = torch.randn(2, 32, 20, 24, generator=gen)
    w = 0.1 * torch.randn(16, 32, 3, 3, generator=gen)
    offset = 2 * torch.randn(2, 18, 20, 24, generator=gen)
    mask = torch.rand(2, 9, 20, 24, generator=gen)
    ref = deform_conv2d_reference(x, offset, w, None, 1, 1, 1, mask)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = deform_conv2d(x, offset, w, None, 1, 1, 1, mask)
    assert out.dtype == torch.bfloat16
    # bfloat16 keeps 8 bits: relative error of a 288-term sum ~ 2^-8.
    assert (out.float() - ref).abs().max() <= 0.02 * ref.abs().max()


def _fused_forward(image, offset, mask, matrix, bias, padding, tile_rows, keep_columns):
    return torch.ops.fdn.deform_conv2d_forward(image, offset, mask, matrix, bias, 3, 3, 1, 1, padding, padding,
                                               1, 1, tile_rows, keep_columns)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("tile_rows", [1, 7, 64, 10_000])
def test_fused_kernels_tiles_equal_full_im2col_and_reference_gradients(tile_rows, threads):
    """fdn::deform_conv2d_forward and _backward, any tile size (a remainder tile included) and thread count."""
    if not _ext.available():
        pytest.skip(f"C++ deformable kernel unavailable: {_ext.why_unavailable()}")
    gen = torch.Generator().manual_seed(16)
    x = torch.randn(2, 8, 9, 11, generator=gen, dtype=torch.float64)
    w = torch.randn(5, 8, 3, 3, generator=gen, dtype=torch.float64)
    b = torch.randn(5, generator=gen, dtype=torch.float64)
    offset = 6 * torch.rand(2, 18, 9, 11, generator=gen, dtype=torch.float64) - 3
    mask = torch.rand(2, 9, 9, 11, generator=gen, dtype=torch.float64)
    image = x.permute(0, 2, 3, 1).contiguous()
    matrix = w.permute(0, 2, 3, 1).reshape(5, 72).contiguous()
    columns = torch.ops.fdn.deform_im2col(image, offset, mask, 3, 3, 1, 1, 1, 1, 1, 1)
    expected = (columns.view(-1, 72) @ matrix.t() + b).view(2, 9, 11, 5)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out, kept = _fused_forward(image, offset, mask, matrix, b, 1, tile_rows, True)
        out_local, nothing = _fused_forward(image, offset, mask, matrix, None, 1, tile_rows, False)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(kept, columns)  # the same gather, tile by tile
    assert nothing.numel() == 0
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(out_local + b, expected)
    torch.testing.assert_close(out.permute(0, 3, 1, 2), _reference_deform_conv2d(x, offset, w, b, 1, 1, 1, mask))
    # The input-side backward, tile by tile: the gradients of <grad_out, reference(x, offset, mask)>.
    grad_out = torch.randn(2, 9, 11, 5, generator=gen, dtype=torch.float64)
    leaves = [t.clone().requires_grad_(True) for t in (x, offset, mask)]
    ref = _reference_deform_conv2d(leaves[0], leaves[1], w, None, 1, 1, 1, leaves[2])
    want = torch.autograd.grad((ref * grad_out.permute(0, 3, 1, 2)).sum(), leaves)
    torch.set_num_threads(threads)
    try:
        got = torch.ops.fdn.deform_conv2d_backward(grad_out.view(-1, 5), image, offset, mask, matrix, 3, 3, 1, 1,
                                                   1, 1, 1, 1, tile_rows)
    finally:
        torch.set_num_threads(before)
    torch.testing.assert_close(got[0], want[0].permute(0, 2, 3, 1))  # the image gradient is channels-last
    torch.testing.assert_close(got[1], want[1])
    torch.testing.assert_close(got[2], want[2])


def test_fused_forward_rejects_a_mismatched_weight():
    if not _ext.available():
        pytest.skip(f"C++ deformable kernel unavailable: {_ext.why_unavailable()}")
    image, offset, mask = torch.rand(1, 4, 4, 3), torch.zeros(1, 18, 4, 4), torch.ones(1, 9, 4, 4)
    with pytest.raises(RuntimeError, match="matrix must be"):
        _fused_forward(image, offset, mask, torch.rand(2, 26), None, 1, 8, False)
    with pytest.raises(RuntimeError, match="disagree"):
        _fused_forward(image, offset, torch.ones(1, 8, 4, 4), torch.rand(2, 27), None, 1, 8, False)


def test_offsets_and_mask_are_read_in_place_from_a_channels_last_branch():
    """The offset branch's channels-last output, split into offsets and mask logits, without copies:
    the same values and gradients as contiguous copies, with and without gradients."""
    gen = torch.Generator().manual_seed(17)
    x = torch.randn(2, 6, 7, 9, generator=gen, dtype=torch.float64).to(memory_format=torch.channels_last)
    branch = torch.randn(27, 6, 3, 3, generator=gen, dtype=torch.float64)
    w = torch.randn(4, 6, 3, 3, generator=gen, dtype=torch.float64)
    x.requires_grad_(True)
    branch.requires_grad_(True)
    w.requires_grad_(True)

    def run(contiguous: bool):
        offset, logits = F.conv2d(x, branch, padding=1).split((18, 9), dim=1)
        mask = 2 * torch.sigmoid(logits)
        if contiguous:
            offset, mask = offset.contiguous(), mask.contiguous()
        else:
            assert not offset.is_contiguous()
        return deform_conv2d(x, offset, w, padding=1, mask=mask)

    strided, copied = run(False), run(True)
    torch.testing.assert_close(strided, copied)
    grads = torch.autograd.grad(strided.square().sum(), (x, branch, w))
    grads_copied = torch.autograd.grad(copied.square().sum(), (x, branch, w))
    for got, want in zip(grads, grads_copied):
        torch.testing.assert_close(got, want)
    with torch.no_grad():
        torch.testing.assert_close(run(False), copied)


def test_kernel_bfloat16_autocast_gradients_close_to_float32():
    """The training path (columns kept, explicit backward) under CPU autocast."""
    if not _ext.available():
        pytest.skip(f"C++ deformable kernel unavailable: {_ext.why_unavailable()}")
    gen = torch.Generator().manual_seed(18)
    x = torch.randn(2, 16, 10, 12, generator=gen)
    w = 0.1 * torch.randn(8, 16, 3, 3, generator=gen)
    offset = 2 * torch.randn(2, 18, 10, 12, generator=gen)
    mask = torch.rand(2, 9, 10, 12, generator=gen)
    leaves = [t.clone().requires_grad_(True) for t in (x, w, offset, mask)]
    ref = deform_conv2d_reference(leaves[0], leaves[2], leaves[1], None, 1, 1, 1, leaves[3])
    want = torch.autograd.grad(ref.sum(), leaves)
    leaves = [t.clone().requires_grad_(True) for t in (x, w, offset, mask)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = deform_conv2d(leaves[0], leaves[2], leaves[1], None, 1, 1, 1, leaves[3])
    assert out.dtype == torch.bfloat16
    got = torch.autograd.grad(out.float().sum(), leaves)
    for g, r in zip(got, want):
        assert g.dtype == torch.float32
        assert (g - r).abs().max() <= 0.03 * r.abs().max()


def test_resolve_precision_and_autocast(monkeypatch):
    from fdn.nn import precision

    assert precision.resolve_precision("float32", "cpu") == torch.float32
    assert precision.resolve_precision("bfloat16", "cpu") == torch.bfloat16
    monkeypatch.setattr(precision, "cpu_has_bf16", lambda: True)
    assert precision.resolve_precision("auto", "cpu") == torch.bfloat16
    monkeypatch.setattr(precision, "cpu_has_bf16", lambda: False)
    assert precision.resolve_precision("auto", "cpu") == torch.float32
    with pytest.raises(ValueError, match="precision"):
        precision.resolve_precision("half", "cpu")
    with pytest.raises(ValueError, match="float16"):
        precision.resolve_precision("float16", "cpu")
    with precision.autocast("cpu", "float32") as dtype:
        assert dtype == torch.float32 and not torch.is_autocast_enabled("cpu")
    with precision.autocast("cpu", "bfloat16") as dtype:
        assert dtype == torch.bfloat16 and torch.is_autocast_enabled("cpu")
        y = F.conv2d(torch.randn(1, 2, 4, 4), torch.randn(3, 2, 1, 1))
    assert y.dtype == torch.bfloat16
    out = precision.to_float32({0: y, "k": [y, 3], "t": (torch.ones(1, dtype=torch.float64),)})
    assert out[0].dtype == torch.float32 and out["k"][0].dtype == torch.float32 and out["k"][1] == 3
    assert out["t"][0].dtype == torch.float64  # float64 is left alone


def test_cpu_bf16_flag_read_from_cpuinfo(tmp_path, monkeypatch):
    from fdn.nn import precision

    real_open = open
    for flags, expected in (("fpu sse avx512f amx_bf16 amx_tile", True), ("fpu sse avx2 avx512f", False),
                            ("fpu avx512_bf16", True)):
        info = tmp_path / "cpuinfo"
        info.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
        monkeypatch.setattr("builtins.open", lambda p, *a, **k: real_open(info if p == "/proc/cpuinfo" else p, *a, **k))
        precision.cpu_has_bf16.cache_clear()
        assert precision.cpu_has_bf16() is expected
    monkeypatch.undo()
    precision.cpu_has_bf16.cache_clear()


def _perturbed(net: nn.Module) -> nn.Module:
    """Non-zero offsets (about a pixel) and masks, as a trained network has."""
    gen = torch.Generator().manual_seed(16)
    for module in net.modules():
        if isinstance(module, DeformConv2d):
            with torch.no_grad():
                module.offset_conv.weight.normal_(0.0, 0.002, generator=gen)
                module.offset_conv.bias.normal_(0.0, 0.5, generator=gen)
    return net


@pytest.mark.slow
@pytest.mark.parametrize("deformable", [False, True])
def test_distancenet_bfloat16_close_to_float32(deformable):
    """Stated tolerances of the bf16 path on fixed inputs: distance relative error median <= 1% and
    99th percentile <= 4%; parameter gradients with cosine similarity >= 0.98 to the float32 ones.

    (A deformable network with larger random offsets amplifies bfloat16 rounding through its 22
    layers far more, with the pure-torch path too: precision "float32" is there for such cases.)"""
    from fdn.nn import precision

    torch.manual_seed(17)
    net = _perturbed(DistanceNet(18, deformable=deformable, init_value=8.0))
    image = torch.rand(2, 3, 64, 128, generator=torch.Generator().manual_seed(18))

    def run(prec: str) -> tuple[Tensor, Tensor]:
        net.zero_grad(set_to_none=True)
        with precision.autocast("cpu", prec):
            out = net(image)
        out = precision.to_float32(out)
        assert all(o.dtype == torch.float32 for o in out.values())
        (sum(o.mean() for o in out.values())).backward()
        grads = torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
        return out[0].detach(), grads

    d32, g32 = run("float32")
    d16, g16 = run("bfloat16")
    rel = ((d16 - d32).abs() / d32).flatten()
    assert rel.median() <= 0.01 and torch.quantile(rel, 0.99) <= 0.04
    assert F.cosine_similarity(g16, g32, dim=0) >= 0.98
