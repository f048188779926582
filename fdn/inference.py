"""Inference: the one path from an image to a distance map, and distance maps for images, folders and videos.

:class:`DistancePredictor` is how every part of fdn runs a distance network
(precision, the full-resolution scale, depth <-> distance for the pinhole
network); :func:`prepare` is the training preprocessing of a recorded image and
its camera, :func:`upsample` how a prediction is brought to a larger resolution.
``fdn predict``, ``fdn eval`` (fdn.evaluation.engine), held-out validation, the
KITTI splits and the ONNX parity check all go through them.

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
from typing import Any, Iterator, Sequence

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

__all__ = ["IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS", "DistancePredictor", "Predictor", "iter_inputs", "prepare", "upsample"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")


def prepare(rgb: np.ndarray, camera: Any, crop: CropBox, width: int, height: int) -> tuple[torch.Tensor, Any]:
    """A recorded image and its camera -> (network input [3, height, width] in [0, 1], network camera).

    The training preprocessing (fdn.data.preprocessing): crop, then resize; the camera
    goes through exactly the same steps.
    """
    return preprocess_image(rgb, crop, width, height), network_camera(camera, crop, width, height)


def upsample(pred: torch.Tensor | np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A map [h, w] -> [H, W] = ``shape``, bilinear on pixel centres (align_corners=False), float32 numpy.

    How every protocol brings a prediction to the ground truth's (or the crop's) resolution.
    """
    t = torch.as_tensor(pred, dtype=torch.float32)
    if tuple(t.shape) == tuple(shape):  # bilinear at scale 1 samples every pixel centre exactly: a copy
        return t.numpy().copy()
    return F.interpolate(t[None, None], size=tuple(shape), mode="bilinear", align_corners=False)[0, 0].numpy()


class DistancePredictor:
    """The one inference path: a distance (or depth) network, its output kind and its precision.

    ``predict(images [B, 3, h, w], cameras, quantity)`` -> [B, 1, h, w] float32 metres,
    the full-resolution scale of the network (``min(out)``, scale 0). ``quantity``
    "distance" converts a depth network's output to Euclidean distance with each
    image's network camera; "depth" converts a distance network's output to depth z
    (the KITTI protocol compares depth). ``precision`` (fdn.nn.precision): the network
    runs under autocast for "bfloat16" / "auto", plainly for "float32" (the default:
    the evaluation's exact-equality tests compare with the float32 network); the
    output is float32 either way. The network is put in eval mode for the call and
    left in the mode it had.

    Used by ``fdn predict`` (:class:`Predictor`), ``fdn eval`` and its protocols
    (fdn.evaluation.engine), held-out validation while training and the KITTI splits.

    Args:
        net: a DistanceNet (or anything returning {scale: [B, 1, h, w]}, such as the
            image-blind baselines of fdn.evaluation.baselines).
        output: what ``net`` outputs, "distance" or "depth" (``model.output``).
        precision: "float32", "bfloat16" or "auto".
    """

    def __init__(self, net: torch.nn.Module, output: str = "distance", precision: str = "float32") -> None:
        if output not in ("distance", "depth"):
            raise ValueError(f"DistancePredictor: output must be 'distance' or 'depth', got {output!r}")
        self.net, self.output, self.precision = net, output, precision
        self.cfg: Config | None = None
        self.state: dict[str, Any] = {}

    @classmethod
    def from_checkpoint(cls, checkpoint: str | os.PathLike[str], device: str = "auto",
                        precision: str = "float32") -> "DistancePredictor":  # fmt: skip
        """The distance network of ``checkpoint`` (or ``published``) on ``device``; ``.cfg`` and ``.state`` kept."""
        net, cfg, state = load_distance_net(checkpoint, resolve_device(device))
        predictor = cls(net, cfg.model.output, precision)
        predictor.cfg, predictor.state = cfg, state
        return predictor

    @property
    def device(self) -> torch.device:
        tensor = next(iter(self.net.buffers()), None)
        return tensor.device if tensor is not None else next(self.net.parameters()).device

    @torch.no_grad()
    def predict(self, images: torch.Tensor, cameras: Any, quantity: str = "distance") -> torch.Tensor:
        """images [B, 3, h, w] in [0, 1], cameras (one, or a list of B network cameras) -> [B, 1, h, w] float32."""
        if quantity not in ("distance", "depth"):
            raise ValueError(f"DistancePredictor.predict: quantity must be 'distance' or 'depth', got {quantity!r}")
        was_training = self.net.training
        self.net.eval()
        try:
            device = self.device
            with autocast(device, self.precision):
                out = self.net(images.to(device))
        finally:
            self.net.train(was_training)
        pred = to_float32(out)[min(out)][:, :1].float()
        if self.output == quantity:
            return pred
        convert = depth_to_distance if quantity == "distance" else distance_to_depth
        cams = cameras if isinstance(cameras, (list, tuple)) else [cameras] * pred.shape[0]
        if len(cams) != pred.shape[0]:
            raise ValueError(f"DistancePredictor.predict: {pred.shape[0]} images but {len(cams)} cameras")
        return torch.cat([convert(pred[k : k + 1], cam) for k, cam in enumerate(cams)])

    def predict_frame(self, image: torch.Tensor, camera: Any, quantity: str = "distance") -> torch.Tensor:
        """image [3, h, w] (network size, [0, 1]) -> [h, w] float32 on the CPU (:meth:`predict` of one)."""
        return self.predict(image[None], camera, quantity)[0, 0].cpu()


class Predictor:
    """A checkpoint's distance network plus its preprocessing, for recorded images of one camera.

    ``predict(rgb [H, W, 3] uint8)`` -> distance [H, W] float32 metres at the input size:
    the crop's prediction upsampled (:func:`upsample`) into the crop, 0 outside the crop
    and outside the camera's field of view.
    """

    def __init__(self, checkpoint: str | os.PathLike[str], camera: Any, crop: str = "auto", device: str = "auto",
                 precision: str = "float32"):  # fmt: skip
        self.distance = DistancePredictor.from_checkpoint(checkpoint, device, precision)
        self.net, self.cfg, self.device = self.distance.net, self.distance.cfg, self.distance.device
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

    def predict(self, rgb: np.ndarray, where: str = "input") -> np.ndarray:
        h, w = rgb.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise UserError(
                f"{where}: image is {w}x{h} but the calibration is {self.camera.width}x{self.camera.height}"
            )
        c, cfg = self.crop, self.cfg
        image = preprocess_image(rgb, c, cfg.data.width, cfg.data.height)
        pred = self.distance.predict_frame(image, self.net_camera, "distance")
        full = np.zeros((h, w), np.float32)
        full[c.y0 : c.y0 + c.height, c.x0 : c.x0 + c.width] = upsample(pred, (c.height, c.width))
        full[~self.valid] = 0.0
        return full


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise UserError(f"{path}: not a readable image")
    return np.ascontiguousarray(img[:, :, ::-1])


def _refuse_shared_stems(files: Sequence[Path]) -> None:
    """One line naming both files when two inputs would write the same outputs (frame.png, frame.jpg).

    The outputs are named by the input's stem (frame.npy, frame.png); renaming one of them
    silently (frame_1.npy) would break the pairing by name that fdn score and users rely on.
    """
    seen: dict[str, Path] = {}
    for p in files:
        if p.stem in seen:
            raise UserError(f"{seen[p.stem]} and {p}: both would be written as {p.stem}.npy / {p.stem}.png; "
                            "rename one of them or move it to another folder")  # fmt: skip
        seen[p.stem] = p


def iter_inputs(path: str | os.PathLike[str], every: int = 1, max_frames: int = 0) -> Iterator[tuple[str, np.ndarray]]:
    """(name, RGB uint8 [H, W, 3]) for an image, every image of a folder (sorted) or a video's frames."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith("."))
        if not files:
            raise UserError(f"{path}: no images ({', '.join(IMAGE_EXTENSIONS)})")
        files = files[::every]
        files = files[:max_frames] if max_frames > 0 else files
        _refuse_shared_stems(files)
        for p in files:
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
