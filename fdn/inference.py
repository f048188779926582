"""Inference: distance maps for images, folders of images and videos.

``fdn predict --checkpoint CKPT --calib FILE --input IMAGE|FOLDER|VIDEO --out DIR``

Each image is cropped and resized as in training (``data.crop`` of the
checkpoint's configuration, scaled to this image's size; ``--crop none`` or
``--crop x0,y0,w,h`` override it), the distance network runs at the network
size, and its full-resolution output is upsampled bilinearly (pixel centres) back
to the crop and placed into a map of the **input** resolution. Pixels outside
the crop or outside the camera's field of view are 0 (no prediction).

Per input frame: ``<name>.npy`` (float32 metres, [H, W] of the input) and
``<name>.png`` (the colour-mapped distance, near = warm, 0 = black); with
``--panel`` also ``<name>_panel.png`` (input | distance). Videos are read with
cv2.VideoCapture; frame k becomes ``<video>_<k:06d>``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from fdn.checkpoint import load_distance_net, resolve_device
from fdn.config import Config
from fdn.data.preprocessing import CropBox, network_camera, preprocess_image, scaled_crop
from fdn.errors import UserError
from fdn.geometry.camera import depth_to_distance, distance_to_depth
from fdn.nn.precision import autocast, to_float32

__all__ = ["IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "Predictor", "iter_inputs", "predict_frame"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")


@torch.no_grad()
def predict_frame(
    distance_net: torch.nn.Module, image: torch.Tensor, camera: Any, cfg: Config, quantity: str = "distance",
    precision: str = "float32",
) -> torch.Tensor:  # fmt: skip
    """image [3, h, w] (network size, [0, 1]) -> distance (or depth) [h, w] in metres (full-resolution output).

    ``quantity = "distance"``: a depth network's output is converted to Euclidean
    distance with ``camera``; ``"depth"``: a distance network's output is converted to
    depth z, a depth network's returned as is. ``precision`` (fdn.nn.precision): the
    network under autocast ("bfloat16", "auto") or not ("float32", the default: the
    evaluation's exact-equality tests compare with the float32 network); the output is
    float32 either way.
    """
    if quantity not in ("distance", "depth"):
        raise ValueError(f"predict_frame: quantity must be 'distance' or 'depth', got {quantity!r}")
    device = next(distance_net.parameters()).device
    with autocast(device, precision):
        out = distance_net(image[None].to(device))
    out = to_float32(out)
    pred = out[min(out)][:, :1]
    if cfg.model.output == "depth" and quantity == "distance":
        pred = depth_to_distance(pred, camera)
    elif cfg.model.output == "distance" and quantity == "depth":
        pred = distance_to_depth(pred, camera)
    return pred[0, 0].float().cpu()


class Predictor:
    """A distance network plus the preprocessing of its checkpoint.

    ``predict(rgb [H, W, 3] uint8)`` -> distance [H, W] float32 metres at the input size.
    """

    def __init__(self, checkpoint: str | os.PathLike[str], camera: Any, crop: str = "auto", device: str = "auto"):
        self.device = resolve_device(device)
        self.net, self.cfg, _ = load_distance_net(checkpoint, self.device)
        self.camera = camera
        self.crop = self._crop(crop, self.cfg, camera.width, camera.height)
        self.net_camera = network_camera(camera, self.crop, self.cfg.data.width, self.cfg.data.height)
        self.valid = camera.pixel_rays("cpu")[1].numpy()

    @staticmethod
    def _crop(spec: str, cfg: Config, width: int, height: int) -> CropBox:
        if spec == "auto":
            return scaled_crop(cfg.data, width, height, where="checkpoint config data.crop (use --crop none to skip)")
        if spec == "none":
            return CropBox(0, 0, width, height)
        try:
            x0, y0, w, h = (int(v) for v in spec.split(","))
        except ValueError:
            raise UserError(f"--crop: expected auto, none or x0,y0,width,height, got {spec!r}") from None
        if x0 < 0 or y0 < 0 or w <= 0 or h <= 0 or x0 + w > width or y0 + h > height:
            raise UserError(f"--crop {spec}: does not fit the {width}x{height} image")
        return CropBox(x0, y0, w, h)

    @torch.no_grad()
    def predict(self, rgb: np.ndarray, where: str = "input") -> np.ndarray:
        h, w = rgb.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise UserError(
                f"{where}: image is {w}x{h} but the calibration is {self.camera.width}x{self.camera.height}"
            )
        c, cfg = self.crop, self.cfg
        image = preprocess_image(rgb, c, cfg.data.width, cfg.data.height)
        out = self.net(image[None].to(self.device))
        pred = out[min(out)][:, :1]
        if cfg.model.output == "depth":
            pred = depth_to_distance(pred, self.net_camera)
        pred = F.interpolate(pred.float(), size=(c.height, c.width), mode="bilinear", align_corners=False)
        full = np.zeros((h, w), np.float32)
        full[c.y0 : c.y0 + c.height, c.x0 : c.x0 + c.width] = pred[0, 0].cpu().numpy()
        full[~self.valid] = 0.0
        return full


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise UserError(f"{path}: not a readable image")
    return np.ascontiguousarray(img[:, :, ::-1])


def iter_inputs(path: str | os.PathLike[str], every: int = 1, max_frames: int = 0) -> Iterator[tuple[str, np.ndarray]]:
    """(name, RGB uint8 [H, W, 3]) for an image, every image of a folder (sorted) or a video's frames."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith("."))
        if not files:
            raise UserError(f"{path}: no images ({', '.join(IMAGE_EXTENSIONS)})")
        for k, p in enumerate(files[::every]):
            if max_frames and k >= max_frames:
                return
            yield p.stem, _read_rgb(p)
        return
    if not path.is_file():
        raise UserError(f"--input {path}: no such file or folder")
    if path.suffix.lower() in IMAGE_EXTENSIONS:
        yield path.stem, _read_rgb(path)
        return
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise UserError(f"{path}: neither an image ({', '.join(IMAGE_EXTENSIONS)}) nor a video OpenCV can open")
    try:
        k = emitted = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if k % every == 0:
                yield f"{path.stem}_{k:06d}", np.ascontiguousarray(frame[:, :, ::-1])
                emitted += 1
                if max_frames and emitted >= max_frames:
                    break
            k += 1
        if emitted == 0:
            raise UserError(f"{path}: the video has no readable frames")
    finally:
        cap.release()
