"""What every training sample is made of: N frames of one clip, with one ``__getitem__`` for all sources.

A *clip* (:class:`Clip`) is what the datasets read from a source: its frames, their
speeds and time stamps, the network camera and crop, and readers of one frame's image,
ground-truth distance and pose. A sequence folder is one long clip (fdn.data.snippets);
a pair of the WoodScape release is a clip of two frames (fdn.data.release).
:class:`ClipDataset` cuts N-frame snippets out of clips, drops the static ones
(``data.static_speed_kmh``), thins them (``data.max_snippets``) and builds the sample dict
that fdn.data.snippets documents (images, images_aug, dx, dx_consecutive, speed_kmh,
camera, sequence, frames, index, distance, has_distance, T_gt, T_world_camera, has_pose,
with ``load_moving`` also moving [N, 1, h, w] bool and has_moving, plus a clip's own ``extra`` keys).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from fdn.config import DataConfig
from fdn.data.preprocessing import (
    CropBox,
    DataError,
    color_jitter,
    displacement_matrix,
    preprocess_image,
    resample_nearest,
    sample_jitter_params,
)
from fdn.data.subsets import evenly_spaced_items

__all__ = ["Clip", "ClipDataset"]


class Clip(ABC):
    """Frames of one camera as the datasets read them.

    Subclasses set ``path``, ``frames`` (the keys the readers take), ``ids`` (the frame
    numbers a sample reports, parallel to ``frames``), ``speed_kmh`` / ``timestamp_us``
    (float64 [F]), ``crop``, ``camera`` (the network camera) and implement :meth:`rgb`,
    :meth:`raw_distance` and :meth:`pose`.
    """

    path: Path
    frames: list[int]
    ids: list[int]
    speed_kmh: np.ndarray
    timestamp_us: np.ndarray
    crop: CropBox
    camera: Any
    #: keys a sample of this clip carries besides the common ones
    extra: dict[str, Any] = {}

    @property
    def label(self) -> str:
        """The sample's ``sequence``."""
        return str(self.path)

    @abstractmethod
    def rgb(self, frame: int) -> np.ndarray:
        """uint8 [H, W, 3] recorded image of ``frame``."""

    @abstractmethod
    def raw_distance(self, frame: int) -> np.ndarray | None:
        """Recorded distance ground truth float32 [H, W] (uncropped), or None."""

    @abstractmethod
    def pose(self, frame: int) -> np.ndarray | None:
        """float64 [4, 4] camera -> world of ``frame``, or None."""

    def raw_moving(self, frame: int) -> np.ndarray | None:
        """Recorded motion mask bool [H, W] (uncropped; True on moving objects), or None (none recorded)."""
        return None

    def windows(self, n: int, stride: int) -> list[list[int]]:
        """Positions (into ``frames``) of every N-frame snippet, ``stride`` frames apart."""
        span = (n - 1) * stride
        return [list(range(start, start + span + 1, stride)) for start in range(0, len(self.frames) - span)]

    def describe(self, pos: list[int]) -> str:
        return f"{self.path} frames {[self.frames[p] for p in pos]}"

    def image(self, frame: int, width: int, height: int) -> torch.Tensor:
        """float32 [3, height, width] in [0, 1]: cropped, then resized (fdn.data.preprocessing)."""
        return preprocess_image(np.asarray(self.rgb(frame)), self.crop, width, height)

    def _cropped(self, array: np.ndarray) -> np.ndarray:
        c = self.crop
        return array[c.y0 : c.y0 + c.height, c.x0 : c.x0 + c.width]

    @staticmethod
    def _clean(d: np.ndarray) -> np.ndarray:
        """0 wherever there is no finite positive measurement (CONVENTIONS.md)."""
        return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)

    def distance(self, frame: int, width: int, height: int) -> torch.Tensor | None:
        """float32 [1, height, width] ground truth at the network size (nearest), 0 = none; or None."""
        d = self.raw_distance(frame)
        if d is None:
            return None
        d = self._clean(resample_nearest(self._cropped(d), width, height))
        return torch.from_numpy(np.ascontiguousarray(d))[None]

    def moving(self, frame: int, width: int, height: int) -> torch.Tensor | None:
        """bool [1, height, width] motion mask at the network size, or None. A network pixel is moving
        where any recorded pixel under it is (area resampling > 0): a mask errs on the side of leaving out."""
        import cv2

        m = self.raw_moving(frame)
        if m is None:
            return None
        area = cv2.resize(self._cropped(np.asarray(m, dtype=np.float32)), (width, height), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(np.ascontiguousarray(area > 0))[None]


class ClipDataset(Dataset):
    """N-frame snippets of clips (the sample dict of fdn.data.snippets); call :meth:`set_epoch` each epoch.

    The jitter of snippet ``index`` in epoch ``e`` is drawn from a generator seeded with
    (seed, e, index): it depends neither on worker processes nor on the batches drawn before.
    """

    def _index_clips(self, clips: list[Clip], cfg: DataConfig, augment: bool, seed: int, load_distance: bool,
                     load_pose: bool, n: int, stride: int, load_moving: bool = False) -> None:  # fmt: skip
        """Set the dataset up: the snippets of ``clips`` that move, thinned to data.max_snippets."""
        self.cfg = cfg
        self.load_pose = load_pose
        self.load_moving = load_moving
        self.augment = bool(augment and cfg.color_augmentation)
        self.seed = int(seed)
        self.epoch = 0
        self.load_distance = load_distance
        self.sequences = clips
        self.snippets: list[tuple[int, list[int]]] = []
        self.num_static_dropped = 0
        for si, clip in enumerate(clips):
            for pos in clip.windows(n, stride):
                if np.any(clip.speed_kmh[pos] < cfg.static_speed_kmh):
                    self.num_static_dropped += 1
                    continue
                self.snippets.append((si, pos))
        self.snippets = evenly_spaced_items(self.snippets, cfg.max_snippets)
        if not self.snippets:
            raise DataError(self._nothing_moves(n))

    def _nothing_moves(self, n: int) -> str:
        return (f"data: no moving {n}-frame snippets in {len(self.sequences)} sequence(s) "
                f"({self.num_static_dropped} dropped as static, < {self.cfg.static_speed_kmh} km/h)")  # fmt: skip

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.snippets)

    def describe(self, index: int) -> str:
        si, pos = self.snippets[index]
        return self.sequences[si].describe(pos)

    def __getitem__(self, index: int) -> dict[str, Any]:
        cfg = self.cfg
        si, pos = self.snippets[index]
        clip = self.sequences[si]
        frames = [clip.frames[p] for p in pos]
        images = torch.stack([clip.image(f, cfg.width, cfg.height) for f in frames])
        images_aug = images
        if self.augment:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            if rng.random() < cfg.augmentation_probability:
                images_aug = color_jitter(images, sample_jitter_params(rng, cfg))
        n = len(frames)
        dx = displacement_matrix(clip.speed_kmh[pos], clip.timestamp_us[pos])
        sample: dict[str, Any] = {
            "images": images,
            "images_aug": images_aug,
            "dx": dx,
            "dx_consecutive": torch.stack([dx[i, i + 1] for i in range(n - 1)]),
            "speed_kmh": torch.as_tensor(clip.speed_kmh[pos], dtype=torch.float32),
            "camera": clip.camera,
            **clip.extra,
            "sequence": clip.label,
            "frames": torch.as_tensor([clip.ids[p] for p in pos], dtype=torch.int64),
            "index": index,
        }
        dists = [clip.distance(f, cfg.width, cfg.height) for f in frames] if self.load_distance else [None]
        if all(d is not None for d in dists):
            sample["distance"] = torch.stack(dists)
            sample["has_distance"] = True
        else:
            sample["distance"] = torch.zeros(n, 1, cfg.height, cfg.width)
            sample["has_distance"] = False
        if self.load_moving:  # only then: the default sample keeps its keys
            masks = [clip.moving(f, cfg.width, cfg.height) for f in frames]
            sample["has_moving"] = all(m is not None for m in masks)
            sample["moving"] = (torch.stack(masks) if sample["has_moving"]
                                else torch.zeros(n, 1, cfg.height, cfg.width, dtype=torch.bool))  # fmt: skip
        poses = [clip.pose(f) for f in frames] if self.load_pose else [None]
        if all(p is not None for p in poses):
            T = np.stack(poses)  # T_world_camera [N, 4, 4]
            # T_gt[a, b] = T_{a}_{b} = inv(T_world_a) @ T_world_b: camera b -> camera a.
            rel = np.einsum("aij,bjk->abik", np.linalg.inv(T), T)
            sample["T_gt"] = torch.as_tensor(rel, dtype=torch.float32)
            sample["T_world_camera"] = torch.as_tensor(T, dtype=torch.float64)
            sample["has_pose"] = True
        else:
            sample["T_gt"] = torch.eye(4).expand(n, n, 4, 4).clone()
            sample["T_world_camera"] = torch.eye(4, dtype=torch.float64).expand(n, 4, 4).clone()
            sample["has_pose"] = False
        return sample
