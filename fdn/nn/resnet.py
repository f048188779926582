"""ResNet18 / ResNet50 encoders with group norm and deformable conv3-conv5.

Paper, "Implementation Details": group normalisation with G = 32 (batch norm
selectable) and deformable convolutions in place of the 3x3 convolutions of
stages conv3, conv4 and conv5 (torchvision's layer2, layer3, layer4): 12
deformable layers in ResNet18 (3 stages x 2 basic blocks x 2 convs); ResNet50
has one 3x3 per bottleneck, so 4 + 6 + 3 = 13.

The layout follows monodepth2's ResnetEncoder: conv1 (7x7, stride 2) + norm +
ReLU is the first feature (stride 2), then max-pool + layer1 (stride 4),
layer2 (8), layer3 (16), layer4 (32). The input in [0, 1] is normalised as
(x - 0.45) / 0.225 inside the encoder. No pretrained weights are used: He
(Kaiming, fan-out, ReLU) init for convolutions, norms at weight 1, bias 0.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from .deform import DeformConv2d
from .pool import StemMaxPool

__all__ = ["ResNetEncoder", "make_norm", "group_count", "count_deformable"]

_WHERE = "fdn/nn/resnet.py"

NormKind = Literal["group", "batch"]


def group_count(channels: int, max_groups: int = 32) -> int:
    """Largest G <= max_groups that divides `channels` (32 for any multiple of 32)."""
    if channels < 1 or max_groups < 1:
        raise ValueError(f"{_WHERE}: group_count: need channels, max_groups >= 1, got {channels}, {max_groups}")
    for groups in range(min(max_groups, channels), 0, -1):
        if channels % groups == 0:
            return groups
    return 1


def make_norm(kind: str, channels: int, max_groups: int = 32) -> nn.Module:
    """'group' -> GroupNorm(group_count(channels), channels); 'batch' -> BatchNorm2d; 'none' -> Identity."""
    if kind == "group":
        return nn.GroupNorm(group_count(channels, max_groups), channels)
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"{_WHERE}: 'norm' must be 'group', 'batch' or 'none', got {kind!r}")


def _conv3x3(in_ch: int, out_ch: int, stride: int, deformable: bool) -> nn.Module:
    if deformable:
        return DeformConv2d(in_ch, out_ch, kernel_size=3, stride=stride, padding=1, bias=False)
    return nn.Conv2d(in_ch, out_ch, kernel_size=3, stride=stride, padding=1, bias=False)


def _shortcut(in_ch: int, out_ch: int, stride: int, norm: str, groups_gn: int) -> nn.Module | None:
    """The 1x1 projection of a residual block's input, or None for an identity shortcut."""
    if stride == 1 and in_ch == out_ch:
        return None
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, kernel_size=1, stride=stride, bias=False),
                         make_norm(norm, out_ch, groups_gn))


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with an identity (or 1x1 projection) shortcut."""

    expansion = 1

    def __init__(self, in_ch: int, planes: int, stride: int, norm: str, deformable: bool,
                 groups_gn: int) -> None:
        super().__init__()
        out_ch = planes * self.expansion
        self.conv1 = _conv3x3(in_ch, planes, stride, deformable)
        self.norm1 = make_norm(norm, planes, groups_gn)
        self.conv2 = _conv3x3(planes, out_ch, 1, deformable)
        self.norm2 = make_norm(norm, out_ch, groups_gn)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, out_ch, stride, norm, groups_gn)

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (stride here, as torchvision's ResNet v1.5), 1x1 expand x4."""

    expansion = 4

    def __init__(self, in_ch: int, planes: int, stride: int, norm: str, deformable: bool,
                 groups_gn: int) -> None:
        super().__init__()
        out_ch = planes * self.expansion
        self.conv1 = nn.Conv2d(in_ch, planes, kernel_size=1, bias=False)
        self.norm1 = make_norm(norm, planes, groups_gn)
        self.conv2 = _conv3x3(planes, planes, stride, deformable)
        self.norm2 = make_norm(norm, planes, groups_gn)
        self.conv3 = nn.Conv2d(planes, out_ch, kernel_size=1, bias=False)
        self.norm3 = make_norm(norm, out_ch, groups_gn)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, out_ch, stride, norm, groups_gn)

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.relu(self.norm2(self.conv2(out)))
        out = self.norm3(self.conv3(out))
        return self.relu(out + identity)


_SPECS: dict[int, tuple[type[nn.Module], tuple[int, int, int, int]]] = {
    18: (BasicBlock, (2, 2, 2, 2)),
    50: (Bottleneck, (3, 4, 6, 3)),
}
NUM_LAYERS: tuple[int, ...] = tuple(sorted(_SPECS))  # the depths with a block table (fdn.config's choices)


def count_deformable(module: nn.Module) -> int:
    """Number of DeformConv2d layers inside `module`."""
    return sum(isinstance(m, DeformConv2d) for m in module.modules())


class ResNetEncoder(nn.Module):
    """ResNet18/50 feature pyramid for the distance and pose networks.

    Args:
        num_layers: 18 or 50.
        in_channels: 3 for the distance net, 6 for the pose net (two frames).
        norm: "group" (GroupNorm, G = group_count(C, groups_gn)) or "batch".
        deformable: DCNv2 in place of the 3x3 convs of layer2-layer4.
        groups_gn: the maximum number of groups of GroupNorm (paper: 32).

    forward(x [B, in_channels, H, W] in [0, 1]) -> list of 5 features
    [B, num_ch_enc[i], H/2^(i+1), W/2^(i+1)], strides 2, 4, 8, 16, 32.
    num_ch_enc = [64, 64, 128, 256, 512] (ResNet50: [64, 256, 512, 1024, 2048]).
    """

    def __init__(
        self,
        num_layers: int = 18,
        in_channels: int = 3,
        norm: NormKind = "group",
        deformable: bool = True,
        groups_gn: int = 32,
    ) -> None:
        super().__init__()
        if num_layers not in _SPECS:
            raise ValueError(f"{_WHERE}: ResNetEncoder: 'num_layers' must be 18 or 50, got {num_layers!r}")
        if norm not in ("group", "batch"):
            raise ValueError(f"{_WHERE}: ResNetEncoder: 'norm' must be 'group' or 'batch', got {norm!r}")
        if in_channels < 1:
            raise ValueError(f"{_WHERE}: ResNetEncoder: 'in_channels' must be >= 1, got {in_channels}")
        block, counts = _SPECS[num_layers]
        self.num_layers = num_layers
        self.in_channels = in_channels
        self.norm = norm
        self.deformable = deformable
        self.num_ch_enc = [64] + [64 * 2**i * block.expansion for i in range(4)]

        self.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.norm1 = make_norm(norm, 64, groups_gn)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = StemMaxPool()  # nn.MaxPool2d(3, 2, 1) through fdn's C++ kernel (fdn/nn/pool.py)
        stages = []
        in_ch = 64
        for index, count in enumerate(counts):
            planes = 64 * 2**index
            # conv2 (layer1) keeps plain convolutions; conv3-conv5 are deformable.
            stage_deformable = deformable and index >= 1
            blocks = []
            for block_index in range(count):
                stride = 2 if (index >= 1 and block_index == 0) else 1
                blocks.append(block(in_ch, planes, stride, norm, stage_deformable, groups_gn))
                in_ch = planes * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.register_buffer("mean", torch.tensor(0.45), persistent=False)
        self.register_buffer("std", torch.tensor(0.225), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, DeformConv2d)):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, (nn.GroupNorm, nn.BatchNorm2d)):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)
        # The loop above also reached the offset predictors (plain Conv2d
        # inside DeformConv2d): put them back to zero so each deformable
        # layer starts as a plain convolution.
        for module in self.modules():
            if isinstance(module, DeformConv2d):
                module.reset_offset_branch()

    def forward(self, x: Tensor) -> list[Tensor]:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"{_WHERE}: ResNetEncoder: input must be [B, {self.in_channels}, H, W], "
                             f"got shape {tuple(x.shape)}")
        x = (x - self.mean) / self.std
        features = [self.relu(self.norm1(self.conv1(x)))]
        features.append(self.layer1(self.maxpool(features[-1])))
        features.append(self.layer2(features[-1]))
        features.append(self.layer3(features[-1]))
        features.append(self.layer4(features[-1]))
        return features
