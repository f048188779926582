"""DistanceNet and PoseNet (paper, "Network Details" / "Implementation Details").

* `sigmoid_to_distance`: fisheye output, D = a*sigma + b spanning
  [min_distance, max_distance] (linear in sigma).
* `sigmoid_to_depth`: pinhole output, D = 1 / (a*sigma + b) with
  a*sigma + b spanning [1/max_depth, 1/min_depth] (monodepth2's disp_to_depth).
* `DistanceNet`: ResNet encoder + DistanceDecoder; forward(image) gives
  distance (or depth) per scale, `forward_sigmoid` the raw sigmoids.
* `PoseNet`: ResNet encoder on a 6-channel image pair and a monodepth2 pose
  decoder (squeeze 1x1, two 3x3 convs, 1x1 to 6, spatial mean, x0.01)
  predicting Euler angles and translation of the transform from the first
  image's camera to the second's (T_second_first). The trainer feeds pairs
  in temporal order (earlier, later) and inverts the past pair's transform,
  as monodepth2 does, so the network never has to read the sign of the
  motion from the pixels (or, ``model.pose_order = "chain"``, neighbouring
  frames only, composed into the wider pairs).
* `travel_direction`: the vehicle's direction of travel in a camera's frame,
  from its extrinsic; `PoseNet.set_initial_translation` starts the translation
  output along it (a front camera's points come closer, a rear camera's
  recede), instead of the random direction a fresh decoder has.
"""

from __future__ import annotations

import math
from typing import Any, Literal, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .decoder import DistanceDecoder
from .deform import DeformConv2d
from .resnet import ResNetEncoder

__all__ = ["sigmoid_to_distance", "sigmoid_to_depth", "DistanceNet", "PoseNet", "PoseDecoder",
           "travel_direction", "pose_pairs"]

_WHERE = "fdn/nn/networks.py"


def _check_range(low: float, high: float, low_name: str, high_name: str, where: str) -> None:
    if not (low > 0.0 and high > low):
        raise ValueError(f"{_WHERE}: {where}: need 0 < '{low_name}' < '{high_name}', got {low} and {high}")


def sigmoid_to_distance(sigma: Tensor, min_distance: float = 0.1, max_distance: float = 100.0) -> Tensor:
    """Fisheye distance D = a*sigma + b, a = max - min, b = min (paper, Implementation Details).

    sigma: any shape, in [0, 1]. Returns distance in metres, same shape, in
    [min_distance, max_distance].
    """
    _check_range(min_distance, max_distance, "min_distance", "max_distance", "sigmoid_to_distance")
    return min_distance + (max_distance - min_distance) * sigma


def sigmoid_to_depth(sigma: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> Tensor:
    """Pinhole depth D = 1 / (a*sigma + b), a = 1/min - 1/max, b = 1/max (monodepth2 disp_to_depth).

    sigma: any shape, in [0, 1]. Returns depth in [min_depth, max_depth]
    (sigma = 0 -> max_depth, sigma = 1 -> min_depth).
    """
    _check_range(min_depth, max_depth, "min_depth", "max_depth", "sigmoid_to_depth")
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * sigma)


class DistanceNet(nn.Module):
    """Deformable super-resolution distance network.

    Args:
        num_layers: ResNet depth, 18 (paper) or 50.
        norm: "group" (paper, G = 32) or "batch", encoder and decoder.
        deformable: DCNv2 in encoder conv3-conv5 and the decoder conv blocks.
        upsample: "pixelshuffle" (sub-pixel conv, ICNR) or "nearest" (ablation).
        output: "distance" (fisheye) or "depth" (pinhole): the quantity the network predicts.
        min_value, max_value: range of the output, metres.
        mapping: how the sigmoid becomes the output: "linear" (D = a sigma + b, the paper's
            fisheye head), "inverse" (D = 1 / (a sigma + b), the paper's pinhole head and
            monodepth2's disparity) or None: the paper's choice for ``output``. "inverse" on a
            distance network is a lever, not the paper: the photometric error's sensitivity to
            D falls as 1 / D^2, which an inverse map's dD / dsigma ~ D^2 balances, so far
            pixels move as fast, in parallax, as near ones (on the synthetic benchmark it did
            not change the far range's error: README, "The static scene by distance and angle").
        scales: output scales (default 0..3).
        init_value: optional initial output (metres) of every head at initialisation:
            the heads' biases are set so that sigmoid(bias) maps to it. None keeps
            zero biases (sigmoid 0.5, i.e. 50 m on 0.1-100 m), as the paper implies;
            a value near the scenes' typical distance shortens short training runs,
            because Adam moves each parameter by about lr per step.

    forward(image [B, 3, H, W] in [0, 1], H and W multiples of 32)
        -> {scale: distance_or_depth [B, 1, H/2^scale, W/2^scale]}.
    forward_sigmoid(image) -> {scale: sigmoid [B, 1, H/2^scale, W/2^scale]}
    (what the smoothness loss or a custom mapping may want); `to_output(sigma)`
    applies the configured mapping to one sigmoid map.
    """

    def __init__(
        self,
        num_layers: int = 18,
        norm: Literal["group", "batch"] = "group",
        deformable: bool = True,
        upsample: Literal["pixelshuffle", "nearest"] = "pixelshuffle",
        output: Literal["distance", "depth"] = "distance",
        min_value: float = 0.1,
        max_value: float = 100.0,
        scales: tuple[int, ...] = (0, 1, 2, 3),
        init_value: float | None = None,
        mapping: Literal["linear", "inverse"] | None = None,
    ) -> None:
        super().__init__()
        if output not in ("distance", "depth"):
            raise ValueError(f"{_WHERE}: DistanceNet: 'output' must be 'distance' or 'depth', got {output!r}")
        if mapping not in (None, "linear", "inverse"):
            raise ValueError(f"{_WHERE}: DistanceNet: 'mapping' must be 'linear', 'inverse' or None, got {mapping!r}")
        _check_range(min_value, max_value, "min_value", "max_value", "DistanceNet")
        self.output = output
        self.mapping: str = mapping or ("linear" if output == "distance" else "inverse")
        self.min_value = float(min_value)
        self.max_value = float(max_value)
        self.scales = tuple(scales)
        self.encoder = ResNetEncoder(num_layers, in_channels=3, norm=norm, deformable=deformable)
        self.decoder = DistanceDecoder(self.encoder.num_ch_enc, scales=self.scales, upsample=upsample,
                                       deformable=deformable, norm=norm)
        if init_value is not None:
            self.set_initial_output(init_value)

    def set_initial_output(self, value: float) -> None:
        """Set the heads' biases so that a zero pre-activation maps to ``value`` metres."""
        if not self.min_value < value < self.max_value:
            raise ValueError(f"{_WHERE}: DistanceNet: 'init_value' must lie in ({self.min_value}, "
                             f"{self.max_value}), got {value!r}")
        if self.mapping == "linear":
            sigma = (value - self.min_value) / (self.max_value - self.min_value)
        else:  # D = 1 / (a sigma + b), a = 1/min - 1/max, b = 1/max
            sigma = (1.0 / value - 1.0 / self.max_value) / (1.0 / self.min_value - 1.0 / self.max_value)
        logit = math.log(sigma / (1.0 - sigma))
        with torch.no_grad():
            for head in self.decoder.heads.values():
                head.bias.fill_(logit)

    def to_output(self, sigma: Tensor) -> Tensor:
        """Sigmoid -> distance or depth through the net's mapping (linear or inverse), in [min_value, max_value]."""
        if self.mapping == "linear":
            return sigmoid_to_distance(sigma, self.min_value, self.max_value)
        return sigmoid_to_depth(sigma, self.min_value, self.max_value)

    def forward_sigmoid(self, image: Tensor) -> dict[int, Tensor]:
        """image [B, 3, H, W] -> {scale: sigmoid [B, 1, H/2^scale, W/2^scale]}."""
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"{_WHERE}: DistanceNet: 'image' must be [B, 3, H, W], got shape {tuple(image.shape)}")
        height, width = image.shape[-2:]
        if height % 32 or width % 32:
            raise ValueError(f"{_WHERE}: DistanceNet: image height and width must be multiples of 32, "
                             f"got {height}x{width}")
        return self.decoder(self.encoder(image))

    def forward(self, image: Tensor) -> dict[int, Tensor]:
        """image [B, 3, H, W] -> {scale: distance_or_depth [B, 1, H/2^scale, W/2^scale]}."""
        return {scale: self.to_output(sigma) for scale, sigma in self.forward_sigmoid(image).items()}


class PoseDecoder(nn.Module):
    """monodepth2 pose decoder: 1x1 squeeze + ReLU, two 3x3 convs + ReLU, 1x1 to 6, mean, x0.01.

    features [B, C, h, w] (the encoder's last map) -> [B, 6] = (euler, translation).
    The 3x3 convs are DCNv2 layers when deformable=True. The 0.01 output
    scale keeps the initial poses small (|angle| ~ 1e-2 rad, |t| ~ 1e-2).
    """

    def __init__(self, in_ch: int, deformable: bool = True, hidden: int = 256, scale: float = 0.01) -> None:
        super().__init__()
        self.squeeze = nn.Conv2d(in_ch, hidden, kernel_size=1)
        conv = DeformConv2d if deformable else nn.Conv2d
        self.pose0 = conv(hidden, hidden, 3, 1, 1)
        self.pose1 = conv(hidden, hidden, 3, 1, 1)
        self.pose2 = nn.Conv2d(hidden, 6, kernel_size=1)
        self.scale = scale

    def forward(self, features: Tensor) -> Tensor:
        x = F.relu(self.squeeze(features))
        x = F.relu(self.pose0(x))
        x = F.relu(self.pose1(x))
        return self.scale * self.pose2(x).mean(dim=(2, 3))


def pose_pairs(images: Tensor, centre: int, sources: Sequence[int],
               order: Literal["temporal", "target_first", "chain"] = "temporal") -> tuple[Tensor, Tensor]:  # fmt: skip
    """PoseNet's inputs for the pairs of snippets: (first, second), each [B * S, 3, H, W].

    images [B, N, 3, H, W], batch-major (sample b's pairs are rows b*S .. b*S + S-1).
    ``order = "target_first"``: each pair is (I_c, I_s) for the sources in order, PoseNet's
    output is T_s_c; ``"temporal"``: each pair is (earlier, later) of (centre, source), the
    output is T_later_earlier, i.e. T_s_c for a future source and T_c_s for a past one (the
    caller inverts those); ``"chain"``: the N - 1 pairs of neighbouring frames (i, i + 1),
    i = 0 .. N - 2, each giving T_{i+1}_i, which the caller composes into T_s_c
    (fdn.objective.poses.metric_snippet_poses). A source k frames away then gets k
    predictions of one frame's motion instead of one of a k times wider motion; for N = 3
    "chain" feeds the same pairs as "temporal". ``sources`` (the N - 1 frames other than
    the centre) fixes S in every order.
    """
    if order not in ("temporal", "target_first", "chain"):
        raise ValueError(f"{_WHERE}: pose_pairs: order must be 'temporal', 'target_first' or 'chain', got {order!r}")
    _, n, ch, h, w = images.shape
    if order == "target_first":
        first, second = [centre] * len(sources), list(sources)
    elif order == "temporal":
        first, second = [min(s, centre) for s in sources], [max(s, centre) for s in sources]
    else:
        if len(sources) != n - 1:
            raise ValueError(f"{_WHERE}: pose_pairs: order 'chain' needs every other frame of the snippet as a source "
                             f"({n - 1}), got {len(sources)}")
        first, second = list(range(n - 1)), list(range(1, n))
    return images[:, first].reshape(-1, ch, h, w), images[:, second].reshape(-1, ch, h, w)


def travel_direction(T_vehicle_camera: Any) -> np.ndarray:
    """Unit direction of travel (vehicle +x, ISO 8855 forward) in the camera frame: float64 [3].

    T_vehicle_camera: [4, 4] camera -> vehicle (fdn.geometry.camera.FisheyeCamera.T_vehicle_camera).
    A front camera gets about (0, 0, 1) (its z axis), a rear camera about (0, 0, -1),
    a side camera about (+-1, 0, 0). Driving forward by d metres, the transform from the
    earlier camera to the later one, T_later_earlier, has translation -d * direction.
    """
    T = np.asarray(T_vehicle_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{_WHERE}: travel_direction: expected a 4x4 T_vehicle_camera, got shape {T.shape}")
    d = T[:3, :3].T @ np.array([1.0, 0.0, 0.0])  # R_camera_vehicle e_x
    return d / np.linalg.norm(d)


class PoseNet(nn.Module):
    """Pose network on an image pair.

    forward(first [B, 3, H, W], second [B, 3, H, W], both in [0, 1])
        -> (euler [B, 3] radians (rx, ry, rz; fdn.geometry.pose convention R = Rz Ry Rx),
            translation [B, 3])
    describing T_second_first: it maps points of the first image's camera into
    the second's. Called as (target, source) it is T_source_target (the paper's
    T_{t->t'}); called in temporal order (earlier, later) it is T_later_earlier.
    The translation is up to scale; fdn.geometry.pose.scale_translation gives it metric
    length. `set_initial_translation(v)` makes the untrained output point along v.
    """

    def __init__(self, num_layers: int = 18, norm: Literal["group", "batch"] = "group",
                 deformable: bool = True) -> None:
        super().__init__()
        self.encoder = ResNetEncoder(num_layers, in_channels=6, norm=norm, deformable=deformable)
        self.decoder = PoseDecoder(self.encoder.num_ch_enc[-1], deformable=deformable)

    def forward(self, target: Tensor, source: Tensor) -> tuple[Tensor, Tensor]:
        if target.dim() != 4 or target.shape[1] != 3 or target.shape != source.shape:
            raise ValueError(f"{_WHERE}: PoseNet: 'target' and 'source' must both be [B, 3, H, W], got "
                             f"{tuple(target.shape)} and {tuple(source.shape)}")
        pose = self.decoder(self.encoder(torch.cat((target, source), dim=1))[-1])
        return pose[:, :3], pose[:, 3:]

    def snippet(self, images: Tensor, centre: int, sources: Sequence[int],
                order: Literal["temporal", "target_first", "chain"] = "temporal") -> tuple[Tensor, Tensor]:  # fmt: skip
        """One batched pass over the pairs of a snippet (see :func:`pose_pairs`).

        images [B, N, 3, H, W]. Returns (euler, translation), each [B, S, 3], the pairs in
        :func:`pose_pairs`' order (the sources in the given order; for "chain" (i, i + 1)).
        """
        first, second = pose_pairs(images, centre, sources, order)
        euler, trans = self(first, second)
        return euler.reshape(images.shape[0], len(sources), 3), trans.reshape(images.shape[0], len(sources), 3)

    def set_initial_translation(self, direction: Any, magnitude: float = 0.01) -> None:
        """Start the translation output at ``magnitude * direction / |direction|``.

        Sets the translation biases of the last 1x1 convolution (the output is
        0.01 * its spatial mean). At initialisation the input-dependent part of the
        output is ~1e-3 (its random biases); 0.01 is ten times that, so the
        direction is the one given, and scale_translation, which keeps only the
        direction, starts the warp with the right sign of motion. The rotation is
        left as it is (small).
        """
        d = torch.as_tensor(np.asarray(direction, dtype=np.float64)).reshape(-1)
        if d.numel() != 3 or not torch.isfinite(d).all() or float(d.norm()) == 0.0:
            raise ValueError(f"{_WHERE}: PoseNet.set_initial_translation: need a non-zero finite 3-vector, "
                             f"got {np.asarray(direction).tolist()}")  # fmt: skip
        if not magnitude > 0:
            raise ValueError(f"{_WHERE}: PoseNet.set_initial_translation: magnitude must be > 0, got {magnitude}")
        head = self.decoder.pose2
        with torch.no_grad():
            head.bias[3:] = (d / d.norm() * magnitude / self.decoder.scale).to(head.bias)
