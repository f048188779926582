"""Training pairs from the WoodScape release as published (fdn.sources.woodscape_release).

The release has no sequences, only (previous, current) pairs of one camera, so a
training sample is a snippet of N = 2 frames: index 0 the previous image t-1,
index 1 the current image t. fdn.training.train's objective with N = 2 takes the centre
c = N // 2 = 1, the current image, as the target, and runs every term a pair
allows (paper Eq. 13):

* forward sequence: I_t reconstructed from I_{t-1} with T_{t-1 <- t} (Eq. 7-10);
* backward sequence: I_{t-1} reconstructed from I_t with the inverse pose;
* CSDCL (Eq. 12) on the one pair, both directions;
* smoothness (Eq. 11) on both distance maps.

What a third frame (t+1, which the release does not ship) would add: a second
source for the forward sequence, so the per-pixel minimum reprojection (Eq. 9)
could pick, for each pixel, the neighbour in which it is not occluded (with one
source an occluded pixel is only masked by the automask or clipped by the
percentile); two more CSDCL pairs; and a second, independently scaled pose.

Each sample carries its own calibration (one file per image), cropped and resized
exactly like its images; a batch mixes cameras, and
:func:`fdn.data.snippets.collate_snippets` then passes a list of B cameras to fdn.geometry.warp.
The sample dict is :class:`fdn.data.snippets.SnippetDataset`'s (images [2, 3, h, w], dx
[2, 2], camera, ...) plus ``camera_name`` ("FV", "MVL", "MVR", "RV") and
``sample`` ("00019_FV").
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from fdn.config import Config, ConfigError, DataConfig
from fdn.data.preprocessing import (
    DataError,
    color_jitter,
    displacement_matrix,
    evenly_thinned,
    network_camera,
    preprocess_image,
    resample_nearest,
    sample_jitter_params,
    scaled_crop,
)
from fdn.sources.woodscape_release import ReleaseSample, WoodScapeRelease

__all__ = ["RELEASE_FORMAT", "ReleasePairDataset"]

RELEASE_FORMAT = "woodscape-release"


class ReleasePairDataset(Dataset):
    """(previous, current) pairs of a WoodScape release as N = 2 training snippets.

    ``root`` is data.root; ``split`` a split file or "all"; samples of
    ``cfg.cameras`` only when that is set. Pairs with a speed under
    ``cfg.static_speed_kmh`` are dropped (``num_static_dropped``). ``augment``,
    ``seed``, ``set_epoch``, ``load_distance`` and ``load_pose`` behave as in SnippetDataset
    (ground truth exists only in a rendered release).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        cfg: DataConfig,
        split: str | None = "all",
        augment: bool = False,
        seed: int = 0,
        load_distance: bool = True,
        load_pose: bool = True,
    ) -> None:
        if cfg.snippet_length != 2:
            raise ConfigError(
                f"data.snippet_length = {cfg.snippet_length}, but a WoodScape release holds pairs "
                "(previous_images/, rgb_images/): set data.snippet_length = 2"
            )
        if cfg.frame_stride != 1:
            raise ConfigError(f"data.frame_stride = {cfg.frame_stride}: a WoodScape release pair has no stride; set 1")
        self.cfg = cfg
        self.release = WoodScapeRelease(root, split, cameras=tuple(cfg.cameras))
        self.release.validate()  # calibrations, image sizes, vehicle data: before any work starts
        self.root = self.release.root
        self.augment = bool(augment and cfg.color_augmentation)
        self.seed = int(seed)
        self.epoch = 0
        self.load_distance = bool(load_distance) and self.release.has_ground_truth
        self.load_pose = bool(load_pose) and self.release.has_ground_truth
        self._net_cams: dict[int, Any] = {}  # id(recorded camera) -> network camera
        self._crops: dict[int, Any] = {}
        self.pairs: list[tuple[ReleaseSample, np.ndarray, np.ndarray]] = []  # sample, speeds [2], stamps [2]
        self.num_static_dropped = 0
        for s in self.release.samples:
            prev, cur = self.release.vehicle(s)
            speeds = np.array([prev["ego_speed"], cur["ego_speed"]], dtype=np.float64)
            stamps = np.array([prev["timestamp"], cur["timestamp"]], dtype=np.float64)
            self._network_camera(s)  # every calibration is read (and checked) before training starts
            if np.any(speeds < cfg.static_speed_kmh):
                self.num_static_dropped += 1
                continue
            self.pairs.append((s, speeds, stamps))
        self.pairs = evenly_thinned(self.pairs, cfg.max_snippets)
        if not self.pairs:
            raise DataError(
                f"{self.root}: no moving pairs among {len(self.release)} samples "
                f"({self.num_static_dropped} dropped as static, < {cfg.static_speed_kmh} km/h)"
            )

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        split: str | None = None,
        augment: bool | None = None,
        load_distance: bool = True,
        load_pose: bool = True,
    ) -> "ReleasePairDataset":
        """The pairs of ``split`` (default data.split) under data.root; jitter on for the training split."""
        if not cfg.data.root:
            raise ConfigError("data.root: no WoodScape release folder configured (data.format = woodscape-release)")
        # data.split / data.val_split: a split file, a name looked up as ROOT/<name>[.txt], or "all"
        split = cfg.data.split if split is None else split
        if augment is None:
            augment = split == cfg.data.split
        return cls(cfg.data.root, cfg.data, split=split, augment=augment, seed=cfg.train.seed,
                   load_distance=load_distance, load_pose=load_pose)  # fmt: skip

    # ------------------------------------------------------------------ cameras
    def _network_camera(self, s: ReleaseSample) -> Any:
        cam = self.release.camera(s)
        key = id(cam)  # the release shares one object per distinct calibration file content
        if key not in self._net_cams:
            crop = scaled_crop(self.cfg, cam.width, cam.height, where=f"{self.release.calibration_path(s)}: data.crop")
            self._crops[key] = crop
            self._net_cams[key] = network_camera(cam, crop, self.cfg.width, self.cfg.height)
        return self._net_cams[key], self._crops[key]

    @property
    def cameras(self) -> list[Any]:
        """The distinct network cameras of the dataset."""
        return list(self._net_cams.values())

    # ------------------------------------------------------------------ Dataset
    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.pairs)

    def describe(self, index: int) -> str:
        s = self.pairs[index][0]
        return f"{self.release.previous_path(s)} -> {self.release.image_path(s)}"

    def _ground_truth(self, s: ReleaseSample, crop: Any) -> torch.Tensor | None:
        cfg = self.cfg
        maps = []
        for previous in (True, False):
            d = self.release.distance(s, previous)[crop.y0 : crop.y0 + crop.height, crop.x0 : crop.x0 + crop.width]
            d = resample_nearest(d, cfg.width, cfg.height)
            maps.append(torch.from_numpy(np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32))[None])
        return torch.stack(maps)

    def __getitem__(self, index: int) -> dict[str, Any]:
        cfg = self.cfg
        s, speeds, stamps = self.pairs[index]
        camera, crop = self._network_camera(s)
        images = torch.stack([preprocess_image(self.release.rgb(s, previous), crop, cfg.width, cfg.height)
                              for previous in (True, False)])  # fmt: skip
        images_aug = images
        if self.augment:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            if rng.random() < cfg.augmentation_probability:
                images_aug = color_jitter(images, sample_jitter_params(rng, cfg))
        dx = displacement_matrix(speeds, stamps)
        sample: dict[str, Any] = {
            "images": images,
            "images_aug": images_aug,
            "dx": dx,
            "dx_consecutive": dx[0, 1].reshape(1),
            "speed_kmh": torch.as_tensor(speeds, dtype=torch.float32),
            "camera": camera,
            "camera_name": s.camera,
            "sample": s.id,
            "sequence": str(self.release.image_path(s)),
            "frames": torch.as_tensor([s.number, s.number], dtype=torch.int64),
            "index": index,
        }
        gt = self._ground_truth(s, crop) if self.load_distance else None
        sample["distance"] = gt if gt is not None else torch.zeros(2, 1, cfg.height, cfg.width)
        sample["has_distance"] = gt is not None
        if self.load_pose:
            T = np.stack([self.release.T_world_camera(s, True), self.release.T_world_camera(s, False)])
            # T_gt[a, b] = T_{a}_{b} = inv(T_world_a) @ T_world_b: camera b -> camera a.
            sample["T_gt"] = torch.as_tensor(np.einsum("aij,bjk->abik", np.linalg.inv(T), T), dtype=torch.float32)
            sample["T_world_camera"] = torch.as_tensor(T, dtype=torch.float64)
            sample["has_pose"] = True
        else:
            sample["T_gt"] = torch.eye(4).expand(2, 2, 4, 4).clone()
            sample["T_world_camera"] = torch.eye(4, dtype=torch.float64).expand(2, 4, 4).clone()
            sample["has_pose"] = False
        return sample
