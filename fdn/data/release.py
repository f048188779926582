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
from pathlib import Path
from typing import Any

import numpy as np

from fdn.config import Config, ConfigError, DataConfig
from fdn.data.clips import Clip, ClipDataset
from fdn.data.preprocessing import CropBox, network_camera, scaled_crop
from fdn.sources.woodscape_release import ReleaseSample, WoodScapeRelease

__all__ = ["RELEASE_FORMAT", "ReleasePairDataset"]

RELEASE_FORMAT = "woodscape-release"


class _ReleasePair(Clip):
    """One sample of the release as a clip of two frames: 0 = previous_images/ (t-1), 1 = rgb_images/ (t)."""

    def __init__(self, release: WoodScapeRelease, s: ReleaseSample, camera: Any, crop: CropBox) -> None:
        self.release, self.sample = release, s
        self.path = release.image_path(s)
        self.frames = [0, 1]
        self.ids = [s.number, s.number]
        prev, cur = release.vehicle(s)
        self.speed_kmh = np.array([prev["ego_speed"], cur["ego_speed"]], dtype=np.float64)
        self.timestamp_us = np.array([prev["timestamp"], cur["timestamp"]], dtype=np.float64)
        self.camera, self.crop = camera, crop
        self.extra = {"camera_name": s.camera, "sample": s.id}

    def windows(self, n: int, stride: int) -> list[list[int]]:
        return [[0, 1]]  # the pair itself (n = 2, checked by ReleasePairDataset; no stride within a pair)

    def describe(self, pos: list[int]) -> str:
        return f"{self.release.previous_path(self.sample)} -> {self.release.image_path(self.sample)}"

    def rgb(self, frame: int) -> np.ndarray:
        return self.release.rgb(self.sample, previous=frame == 0)

    def raw_distance(self, frame: int) -> np.ndarray | None:
        # a rendered release has every file (a missing one is an error); a real one has none
        return self.release.distance(self.sample, frame == 0) if self.release.has_ground_truth else None

    def pose(self, frame: int) -> np.ndarray | None:
        return self.release.T_world_camera(self.sample, frame == 0) if self.release.has_ground_truth else None


class ReleasePairDataset(ClipDataset):
    """(previous, current) pairs of a WoodScape release as N = 2 training snippets (fdn.data.clips).

    ``root`` is data.root; ``split`` a split file or "all"; samples of
    ``cfg.cameras`` only when that is set. Pairs with a speed under
    ``cfg.static_speed_kmh`` are dropped (``num_static_dropped``). ``augment``,
    ``seed``, ``set_epoch``, ``load_distance`` and ``load_pose`` behave as in SnippetDataset
    (ground truth exists only in a rendered release). ``pairs``: (sample, speeds [2] km/h,
    time stamps [2] us) of each snippet; ``cameras``: the distinct network cameras.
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
        self.release = WoodScapeRelease(root, split=split, cameras=tuple(cfg.cameras))
        self.release.validate()  # image sizes vs calibrations, vehicle data: before any work starts
        self.root: Path = self.release.root
        self._net_cams: dict[int, tuple[Any, CropBox]] = {}  # id(recorded camera) -> (network camera, crop)
        # every calibration is read (and checked) before training starts, static pairs' too
        clips = [_ReleasePair(self.release, s, *self._network_camera(s, cfg)) for s in self.release.samples]
        has_gt = self.release.has_ground_truth
        self._index_clips(clips, cfg, augment, seed, bool(load_distance) and has_gt, bool(load_pose) and has_gt, 2, 1)

    def _nothing_moves(self, n: int) -> str:
        return (f"{self.root}: no moving pairs among {len(self.release)} samples "
                f"({self.num_static_dropped} dropped as static, < {self.cfg.static_speed_kmh} km/h)")  # fmt: skip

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

    def _network_camera(self, s: ReleaseSample, cfg: DataConfig) -> tuple[Any, CropBox]:
        cam = self.release.camera(s)
        key = id(cam)  # the release shares one object per distinct calibration file content
        if key not in self._net_cams:
            crop = scaled_crop(cfg, cam.width, cam.height, where=f"{self.release.calibration_path(s)}: data.crop")
            self._net_cams[key] = (network_camera(cam, crop, cfg.width, cfg.height), crop)
        return self._net_cams[key]

    @property
    def cameras(self) -> list[Any]:
        """The distinct network cameras of the dataset."""
        return [cam for cam, _ in self._net_cams.values()]

    @property
    def pairs(self) -> list[tuple[ReleaseSample, np.ndarray, np.ndarray]]:
        """(sample, speeds [2] km/h, time stamps [2] us) of each snippet, in index order."""
        return [(c.sample, c.speed_kmh, c.timestamp_us) for c in (self.sequences[si] for si, _ in self.snippets)]
