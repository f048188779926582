"""Preprocessing shared by every sample: the crop and resize of images and cameras, colour jitter, dx.

Every image is cropped (``data.crop``, to remove the bumper; :func:`scaled_crop` scales it
to the recording) and resized to the network size (:func:`preprocess_image`); the camera
goes through exactly the same two steps (:func:`network_camera`), so projection and
unprojection at the network resolution are exact (pixel-centre convention of
CONVENTIONS.md). :func:`color_jitter` draws one jitter for all frames of a snippet;
:func:`displacement_matrix` is the paper's dx between every pair of frames. Both the
sequence snippets (fdn.data.snippets) and the release pairs (fdn.data.release) use these.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np
import torch

from fdn.config import DataConfig
from fdn.errors import UserError
from fdn.geometry.pose import vehicle_displacement
from fdn.sources.base import MIN_IMAGE_SIDE

__all__ = [
    "DataError",
    "CropBox",
    "scaled_crop",
    "network_camera",
    "resize_image",
    "resample_nearest",
    "preprocess_image",
    "sample_jitter_params",
    "color_jitter",
    "displacement_matrix",
]


class DataError(UserError, ValueError):
    """Bad dataset input; the message names the folder/file and the field."""


@dataclass(frozen=True)
class CropBox:
    """A crop in pixels of the recording: left, top, width, height."""

    x0: int
    y0: int
    width: int
    height: int


def scaled_crop(cfg: DataConfig, width: int, height: int, where: str = "data.crop") -> CropBox:
    """The crop for a recording of ``width x height`` pixels (the whole image when no crop).

    ``data.crop`` is in pixels of ``data.crop_reference`` when that is set, and is
    scaled to this recording (rounded to whole pixels, then clipped into the image).
    """
    if not cfg.crop:
        _check_min_size(width, height, width, height, where)
        return CropBox(0, 0, width, height)
    x0, y0, cw, ch = cfg.crop
    if cfg.crop_reference:
        sx = width / cfg.crop_reference[0]
        sy = height / cfg.crop_reference[1]
        x0, cw = int(round(x0 * sx)), int(round(cw * sx))
        y0, ch = int(round(y0 * sy)), int(round(ch * sy))
        cw, ch = min(cw, width - x0), min(ch, height - y0)
    if x0 < 0 or y0 < 0 or cw <= 0 or ch <= 0 or x0 + cw > width or y0 + ch > height:
        raise DataError(
            f"{where}: crop {list(cfg.crop)} -> ({x0}, {y0}, {cw}, {ch}) does not fit a {width}x{height} image"
        )
    _check_min_size(cw, ch, width, height, where)
    return CropBox(x0, y0, cw, ch)


def _check_min_size(cw: int, ch: int, width: int, height: int, where: str) -> None:
    """DataError when the image the network sees (``cw x ch`` of a ``width x height`` recording) is under
    fdn.sources.base.MIN_IMAGE_SIDE a side."""
    if cw < MIN_IMAGE_SIDE or ch < MIN_IMAGE_SIDE:
        cropped = "" if (cw, ch) == (width, height) else f" (the crop of a {width}x{height} recording)"
        raise DataError(f"{where}: the image is {cw}x{ch} px{cropped}, smaller than the minimum "
                        f"{MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE} px to train or evaluate on")  # fmt: skip


def network_camera(camera: Any, crop: CropBox, width: int, height: int) -> Any:
    """The camera of the network input: exactly ``camera.cropped(crop).resized(width, height)``."""
    if (crop.x0, crop.y0, crop.width, crop.height) != (0, 0, camera.width, camera.height):
        camera = camera.cropped(crop.x0, crop.y0, crop.width, crop.height)
    if (camera.width, camera.height) != (width, height):
        camera = camera.resized(width, height)
    return camera


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize an [H, W, C] image; area averaging when shrinking, bilinear when enlarging.

    OpenCV samples pixel centres (u' = s (u + 0.5) - 0.5), the project's convention.
    """
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    interp = cv2.INTER_AREA if (width <= w and height <= h) else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interp)


def resample_nearest(array: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resample of [H, W, ...] with centre-consistent indexing.

    Output pixel u samples source pixel floor((u + 0.5) W / w) (the source pixel whose
    area contains the output pixel's centre); no blending, so sparse ground truth and
    0 = no measurement survive. (cv2's INTER_NEAREST is offset by half a pixel.)
    """
    h_in, w_in = array.shape[:2]
    if (w_in, h_in) == (width, height):
        return array
    cols = np.minimum(np.floor((np.arange(width) + 0.5) * w_in / width).astype(np.int64), w_in - 1)
    rows = np.minimum(np.floor((np.arange(height) + 0.5) * h_in / height).astype(np.int64), h_in - 1)
    return array[rows[:, None], cols[None, :]]


def preprocess_image(rgb: np.ndarray, crop: CropBox, width: int, height: int) -> torch.Tensor:
    """uint8/float [H, W, 3] RGB -> float32 [3, height, width] in [0, 1] (crop, then resize)."""
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise DataError(f"expected an [H, W, 3] RGB image, got shape {rgb.shape}")
    rgb = rgb[crop.y0 : crop.y0 + crop.height, crop.x0 : crop.x0 + crop.width, :3]
    if rgb.dtype == np.uint8:
        img = rgb.astype(np.float32) / 255.0
    elif rgb.dtype == np.uint16:
        img = rgb.astype(np.float32) / 65535.0
    else:
        img = rgb.astype(np.float32)
    img = resize_image(np.ascontiguousarray(img), width, height)
    return torch.from_numpy(np.clip(img, 0.0, 1.0)).permute(2, 0, 1).contiguous()


# ----------------------------------------------------------------------------- colour augmentation

_GRAY = (0.299, 0.587, 0.114)


def _gray(x: torch.Tensor) -> torch.Tensor:
    return (_GRAY[0] * x[:, 0:1] + _GRAY[1] * x[:, 1:2] + _GRAY[2] * x[:, 2:3])


def _rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:
    r, g, b = x.unbind(1)
    maxc, _ = x.max(1)
    minc, _ = x.min(1)
    delta = maxc - minc
    v = maxc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    dz = delta.clamp_min(1e-12)
    h = torch.where(maxc == r, ((g - b) / dz) % 6, torch.where(maxc == g, (b - r) / dz + 2, (r - g) / dz + 4))
    h = torch.where(delta > 0, h / 6.0, torch.zeros_like(h)) % 1.0
    return torch.stack([h, s, v], 1)


def _hsv_to_rgb(x: torch.Tensor) -> torch.Tensor:
    h, s, v = x.unbind(1)
    k = lambda n: (n + h * 6.0) % 6.0  # noqa: E731
    f = lambda n: v - v * s * torch.clamp(torch.minimum(k(n), 4.0 - k(n)), 0.0, 1.0)  # noqa: E731
    return torch.stack([f(5.0), f(3.0), f(1.0)], 1)


def sample_jitter_params(rng: np.random.Generator, cfg: DataConfig) -> dict[str, Any]:
    """Draw one colour jitter (brightness/contrast/saturation factors, hue shift, order)."""
    return {
        "brightness": float(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)),
        "contrast": float(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)),
        "saturation": float(rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)),
        "hue": float(rng.uniform(-cfg.hue, cfg.hue)),
        "order": [int(i) for i in rng.permutation(4)],
    }


def color_jitter(images: torch.Tensor, params: dict[str, Any]) -> torch.Tensor:
    """Apply one colour jitter to every frame: images [N, 3, H, W] in [0, 1] -> same shape.

    Semantics of torchvision's ColorJitter (brightness scales, contrast blends with the
    frame's mean grey, saturation blends with the grey image, hue rotates H in HSV),
    in the drawn order, clamped to [0, 1] after each step. The parameters are the same
    for all frames so that the photometric constancy between frames is kept.
    """
    x = images
    for op in params["order"]:
        if op == 0:
            x = (x * params["brightness"]).clamp(0, 1)
        elif op == 1:
            mean = _gray(x).mean(dim=(1, 2, 3), keepdim=True)
            x = ((x - mean) * params["contrast"] + mean).clamp(0, 1)
        elif op == 2:
            g = _gray(x)
            x = ((x - g) * params["saturation"] + g).clamp(0, 1)
        elif op == 3 and params["hue"] != 0.0:
            hsv = _rgb_to_hsv(x)
            hsv = torch.stack([(hsv[:, 0] + params["hue"]) % 1.0, hsv[:, 1], hsv[:, 2]], 1)
            x = _hsv_to_rgb(hsv).clamp(0, 1)
    return x


# ----------------------------------------------------------------------------- vehicle data and subsets


def displacement_matrix(speeds_kmh: Sequence[float], timestamps_us: Sequence[float]) -> torch.Tensor:
    """[N, N] vehicle displacement (metres) between every pair of frames, via fdn.geometry.pose.

    dx[i, j] = 0.5 (v_i + v_j) |t_j - t_i| (speeds km/h -> m/s, times us -> s); the
    paper's Delta x for the pose of frame i relative to frame j.
    """
    v = torch.as_tensor(np.asarray(speeds_kmh, dtype=np.float64))
    t = torch.as_tensor(np.asarray(timestamps_us, dtype=np.float64))
    dx = vehicle_displacement(v[:, None], v[None, :], t[:, None], t[None, :])
    return torch.as_tensor(dx, dtype=torch.float64).to(torch.float32)

