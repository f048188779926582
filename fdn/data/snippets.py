"""Training snippets from sequence folders: WoodScape schema (fdn.sources.woodscape) or raw
KITTI drives (fdn.sources.kitti), chosen by ``data.format`` ("auto" detects the layout).

A snippet is N consecutive frames (paper: N = 3) of one sequence; the centre
frame is the target of the forward sequence. Snippets with a frame slower than
``data.static_speed_kmh`` (paper: 2 km/h) are dropped: no ego-motion, no
distance signal (paper, Sec. "Datasets").

Every image is cropped (``data.crop``, to remove the bumper) and resized to
the network size; the camera goes through exactly the same two steps with
``camera.cropped(...).resized(...)``, so projection and unprojection at the
network resolution are exact (pixel-centre convention of CONVENTIONS.md).

A sample is a dict (built by fdn.data.clips.ClipDataset, the one ``__getitem__`` of the
sequence snippets and of the release pairs, fdn.data.release):

=================  ==========================  ===========================================
key                shape / type                meaning
=================  ==========================  ===========================================
images             float32 [N, 3, h, w]        un-augmented RGB in [0, 1] (the loss uses these)
images_aug         float32 [N, 3, h, w]        colour-jittered copy (network input); the same
                                               jitter for every frame of the snippet
dx                 float32 [N, N]              vehicle displacement in metres between frames i
                                               and j, 0.5 (v_i + v_j) |t_j - t_i| (symmetric)
dx_consecutive     float32 [N - 1]             dx[i, i + 1]
speed_kmh          float32 [N]                 ego speed of each frame
distance           float32 [N, 1, h, w]        ground-truth distance (0 = none), nearest
                                               resampled; evaluation / pictures only
has_distance       bool                        whether ``distance`` holds ground truth (zeros when
                                               the folder has none or load_distance=False)
T_gt               float32 [N, N, 4, 4]        ground truth T_gt[a, b] = T_{a}_{b} (camera b -> a),
                                               diagnostics / oracles only (identity when unknown)
T_world_camera     float64 [N, 4, 4]           ground-truth camera poses from poses.json (camera ->
                                               world; identity when unknown)
has_pose           bool                        whether T_gt / T_world_camera hold ground truth (False
                                               when the folder has none or load_pose=False)
camera             CameraModel                 the cropped + resized camera
sequence           str                         sequence folder
frames             int64 [N]                   frame ids
index              int                         snippet index in the dataset
=================  ==========================  ===========================================

:func:`collate_snippets` stacks samples into a batch; ``camera`` becomes one
camera when every sample has the same calibration, else a list of B cameras
(``fdn.geometry.warp`` accepts either; fdn.geometry.camera_batch).

Ground truth (distance, poses) is read only when asked: ``load_distance`` /
``load_pose``. The self-supervised trainer asks for neither, so its loss
cannot read them; oracles and evaluation do.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from fdn.config import Config, DataConfig
from fdn.data.clips import Clip, ClipDataset
from fdn.data.preprocessing import DataError, network_camera, scaled_crop
from fdn.data.release import ReleasePairDataset
from fdn.geometry.camera_batch import batch_camera, camera_key, same_camera
from fdn.sources.base import FormatError, reject_release
from fdn.sources.dataset import MANIFEST, DatasetFolder
from fdn.sources.registry import LAYOUTS, SequenceSource, detect_layout, open_source

__all__ = [
    "SnippetDataset",
    "FrameDataset",
    "collate_snippets",
    "same_camera",
    "sequences_for_split",
    "open_sequence",
]


# ----------------------------------------------------------------------------- sequences


def sequences_for_split(cfg: DataConfig, split: str) -> list[Path]:
    """Sequence folders of ``split``: data.sequences if given, else the dataset manifest's split.

    data.dataset is read by its layout (fdn.sources.registry): a dataset folder's manifest
    gives the split; a single sequence folder (or KITTI drive) works as a dataset of one.
    """
    if isinstance(cfg.sequences, (str, os.PathLike)):  # iterating it would take each character for a folder
        raise DataError(f"data.sequences: must be a list of sequence folder names, got a string {str(cfg.sequences)!r} "
                        f"(write [{str(cfg.sequences)!r}])")  # fmt: skip
    if cfg.sequences:
        seqs = [Path(s) for s in cfg.sequences]
    else:
        if not cfg.dataset:
            raise DataError("data.dataset: no dataset folder (or data.sequences) configured")
        root = Path(cfg.dataset)
        if root.exists() and not root.is_dir():  # not "no manifest.json": the path is there, the wrong kind
            raise DataError(f"{root}: is a file, not a folder (data.dataset: a dataset folder with manifest.json, "
                            "or a sequence folder)")  # fmt: skip
        reject_release(root, "a dataset (manifest.json) or sequence folder")
        layout = detect_layout(root, default="")
        if layout and LAYOUTS[layout].kind == "sequence":
            return [root]
        if layout != "dataset":
            raise DataError(f"{root / MANIFEST}: no manifest.json (data.dataset = {cfg.dataset})")
        try:
            seqs = DatasetFolder(root).sequences(split)
        except FormatError as exc:  # names the manifest and the field
            raise DataError(str(exc)) from None
    files = [str(s) for s in seqs if s.exists() and not s.is_dir()]
    if files:
        raise DataError(f"data: {', '.join(files[:5])}: is a file, not a folder (expected sequence folders)")
    missing = [str(s) for s in seqs if not s.is_dir()]
    if missing:
        raise DataError(f"data: sequence folder(s) missing: {', '.join(missing[:5])}")
    return seqs


def open_sequence(path: str | os.PathLike[str], fmt: str = "auto") -> SequenceSource:
    """Open one sequence folder: a WoodScape-schema SequenceFolder or a raw KITTI drive.

    ``fmt`` is ``data.format``: a sequence layout's value ("woodscape", "kitti"), or
    "auto": the first sequence layout of fdn.sources.registry that ``path`` has (a folder
    with image_02/data and oxts/data is a KITTI drive), else the WoodScape schema, whose
    reader names what is missing.
    """
    sequence_formats = [l.data_format for l in LAYOUTS.values() if l.kind == "sequence" and l.data_format]
    if fmt != "auto" and fmt not in sequence_formats:
        raise DataError(f"data.format: must be 'auto', {' or '.join(repr(f) for f in sequence_formats)} for sequence "
                        f"folders, got {fmt!r}")  # fmt: skip
    return open_source(path, fmt, kinds=("sequence",), default="sequence")  # type: ignore[return-value]


class _Sequence(Clip):
    """One opened sequence folder plus what the datasets need from it, read once (one long clip)."""

    def __init__(self, path: Path, cfg: DataConfig, camera_cache: dict[str, Any]):
        self.path = path
        self.folder = open_sequence(path, cfg.format)
        self.folder.validate()  # image sizes vs calibration, vehicle data: before any work starts
        # What the folder's ground truth stores: "distance" (WoodScape schema) or "depth" (KITTI).
        self.ground_truth: str = getattr(self.folder, "ground_truth", "distance")
        self.frames = [int(f) for f in self.folder.frames]
        cam = self.folder.camera
        self.crop = scaled_crop(cfg, cam.width, cam.height, where=f"{path}: data.crop")
        net_cam = network_camera(cam, self.crop, cfg.width, cfg.height)
        # Sequences with the same calibration share one camera object (cheap batching,
        # one pixel-ray cache).
        self.camera = camera_cache.setdefault(camera_key(net_cam), net_cam)
        speeds, stamps = [], []
        for f in self.frames:
            vd = self.folder.vehicle(f)
            try:
                speeds.append(float(vd["ego_speed"]))
                stamps.append(float(vd["timestamp"]))
            except (KeyError, TypeError, ValueError) as exc:
                raise DataError(f"{path}: frame {f}: vehicle data needs 'ego_speed' and 'timestamp' ({exc})") from exc
        self.speed_kmh = np.asarray(speeds, dtype=np.float64)
        self.timestamp_us = np.asarray(stamps, dtype=np.float64)
        self.ids = self.frames

    def rgb(self, frame: int) -> np.ndarray:
        return self.folder.rgb(frame)

    def raw_distance(self, frame: int) -> np.ndarray | None:
        """Recorded distance ground truth [H, W] float32 (uncropped), or None."""
        d = self._read_optional(self.folder.distance, frame)
        if d is None:
            return None
        d = np.asarray(d, dtype=np.float32)
        return d[..., 0] if d.ndim == 3 else d

    def distance_full(self, frame: int) -> np.ndarray | None:
        """Ground truth at the recorded resolution, cropped (for evaluation at GT resolution)."""
        d = self.raw_distance(frame)
        return None if d is None else self._clean(self._cropped(d))

    def raw_moving(self, frame: int) -> np.ndarray | None:
        """The recorded motion mask bool [H, W] (``dynamic/``), uncropped; None where none is recorded."""
        reader = getattr(self.folder, "dynamic", None)
        return None if reader is None else self._read_optional(reader, frame)

    def moving_full(self, frame: int) -> np.ndarray | None:
        """The motion mask (bool [H_crop, W_crop], True on moving objects) at the recorded resolution, cropped;
        None where the sequence records none (no ``dynamic/`` file, or a source without motion masks)."""
        m = self.raw_moving(frame)
        return None if m is None else self._cropped(np.asarray(m, dtype=bool))

    def depth_full(self, frame: int) -> np.ndarray | None:
        """Ground-truth depth z [H_crop, W_crop] at the recorded resolution, cropped, 0 = none.

        Read as stored for a depth folder (KITTI); a distance folder's ground truth is
        converted with the recorded camera (z = distance cos(theta)).
        """
        if hasattr(self.folder, "depth"):
            d = self._read_optional(self.folder.depth, frame)
        else:
            dist = self.raw_distance(frame)
            if dist is None:
                return None
            rays, valid = self.folder.camera.pixel_rays("cpu", torch.float64)
            d = np.where(valid.numpy(), dist * rays[..., 2].numpy(), 0.0)
        if d is None:
            return None
        return self._clean(self._cropped(np.asarray(d, dtype=np.float32)))

    def pose(self, frame: int) -> np.ndarray | None:
        T = self._read_optional(self.folder.T_world_camera, frame)
        return None if T is None else np.asarray(T, dtype=np.float64).reshape(4, 4)

    @staticmethod
    def _read_optional(reader: Any, frame: int) -> Any:
        try:
            return reader(frame)
        except (FileNotFoundError, KeyError):
            return None


class SnippetDataset(ClipDataset):
    """N-frame training snippets over sequence folders (see the module docstring for a sample).

    ``augment`` turns on the colour jitter (``data.color_augmentation`` must be on too).
    ``load_distance`` / ``load_pose`` read the ground-truth distance / camera poses
    (``distance``, ``T_gt``, ``T_world_camera``); off, those keys hold zeros / identities
    and ``has_distance`` / ``has_pose`` are False (the self-supervised default of fdn.training.train).
    The jitter of snippet ``index`` in epoch ``e`` is drawn from a generator seeded
    with (seed, e, index), so it does not depend on worker processes or on how
    many batches were drawn before: resuming mid-epoch reproduces the same batches.
    Call :meth:`set_epoch` before each epoch.
    """

    def __init__(
        self,
        sequences: Sequence[str | os.PathLike[str]],
        cfg: DataConfig,
        augment: bool = False,
        seed: int = 0,
        load_distance: bool = True,
        load_pose: bool = True,
        load_moving: bool = False,
    ):
        if not sequences:
            raise DataError("data: no sequence folders given")
        cams: dict[str, Any] = {}
        clips = [_Sequence(Path(s), cfg, cams) for s in sequences]
        self._index_clips(clips, cfg, augment, seed, load_distance, load_pose, cfg.snippet_length, cfg.frame_stride,
                          load_moving)  # fmt: skip

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        split: str | None = None,
        augment: bool | None = None,
        load_distance: bool = True,
        load_pose: bool = True,
        load_moving: bool = False,
    ) -> "SnippetDataset":
        """The snippets of ``split`` (default data.split); jitter on for the training split by default.
        ``load_moving``: also the frames' motion masks (``moving``, ``has_moving``; sequence folders only)."""
        if cfg.data.format == "woodscape-release":  # pairs, not sequences
            if load_moving:
                raise DataError("loss.motion_mask: the WoodScape release's pairs have no motion masks")
            return ReleasePairDataset.from_config(cfg, split, augment, load_distance, load_pose)  # type: ignore[return-value]
        split = split or cfg.data.split
        if augment is None:
            augment = split == cfg.data.split
        return cls(sequences_for_split(cfg.data, split), cfg.data, augment=augment, seed=cfg.train.seed,
                   load_distance=load_distance, load_pose=load_pose, load_moving=load_moving)  # fmt: skip

    @property
    def cameras(self) -> list[Any]:
        return [s.camera for s in self.sequences]


class FrameDataset(Dataset):
    """Every frame of some sequences (static ones included), for evaluation.

    A sample: image [3, h, w], camera, distance [1, h, w] at the network size
    (nearest), ``distance_full`` [H_crop, W_crop] numpy at the recorded resolution
    (cropped), has_distance, sequence, frame.
    """

    def __init__(self, sequences: Sequence[str | os.PathLike[str]], cfg: DataConfig):
        if not sequences:
            raise DataError("data: no sequence folders given")
        self.cfg = cfg
        cams: dict[str, Any] = {}
        self.sequences = [_Sequence(Path(s), cfg, cams) for s in sequences]
        self.items = [(si, f) for si, s in enumerate(self.sequences) for f in s.frames]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        si, frame = self.items[index]
        seq = self.sequences[si]
        cfg = self.cfg
        d = seq.distance(frame, cfg.width, cfg.height)
        return {
            "image": seq.image(frame, cfg.width, cfg.height),
            "camera": seq.camera,
            "distance": d if d is not None else torch.zeros(1, cfg.height, cfg.width),
            "distance_full": seq.distance_full(frame),
            "has_distance": d is not None,
            "sequence": str(seq.path),
            "frame": frame,
            "crop": seq.crop,
        }


def collate_snippets(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack snippet samples into a batch.

    Tensors are stacked along a new batch dimension; ``camera`` is one camera when all
    samples share a calibration and a list of B cameras otherwise; strings/flags
    become lists.
    """
    if not samples:
        raise ValueError("collate_snippets: empty batch")
    batch: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if key == "camera":
            batch[key] = batch_camera(values)
        elif isinstance(values[0], torch.Tensor):
            batch[key] = torch.stack(values)
        elif isinstance(values[0], bool):
            batch[key] = torch.as_tensor(values)
        elif isinstance(values[0], int):
            batch[key] = torch.as_tensor(values, dtype=torch.int64)
        else:
            batch[key] = values
    return batch

