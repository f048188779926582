"""Readers of WoodScape-schema sequence folders (rendered by synth, or real).

Layout (docs/ARCHITECTURE.md, "Data on disk"; synth.sequence writes it)::

    calibration.json          WoodScape intrinsic + extrinsic + name (also: calibration/<one>.json)
    rgb/000000.png            8-bit RGB (also: rgb_images/, .jpg; names like 00000_FV.png)
    vehicle_data/000000.json  {"timestamp": us, "ego_speed": km/h, "yaw_rate": deg/s}
    distance/000000.npy       optional: float32 metres, 0 = no surface
    dynamic/000000.png        optional: uint8, 255 where a moving object is seen
    poses.json                optional: [{"frame", "timestamp", "T_world_camera", "T_world_vehicle"}, ...]

A real WoodScape recording has rgb + vehicle_data + calibration only; asking
for a missing optional item raises :class:`MissingDataError` (a
FileNotFoundError). Malformed files raise :class:`FormatError`; both name the
file and the field. fdn never imports synth: this module is the only reader.

:meth:`SequenceFolder.validate` checks a whole folder before training or
evaluation starts (fdn.data.snippets calls it): every image's size and colour mode
against the calibration (headers only, nothing decoded; :meth:`SequenceFolder.rgb`
decodes with :func:`fdn.sources.base.read_rgb`, the doctor's rule), every ground-truth file's shape,
and the vehicle data as a series (:func:`fdn.sources.vehicle.check_vehicle_series`, re-exported
here): timestamps in microseconds, strictly increasing, 1 ms to 10 s apart; speeds finite and >= 0.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from fdn.geometry.camera import FisheyeCamera
from fdn.sources.base import (
    FormatError,
    MissingDataError,
    check_regular_file,
    image_size,
    load_calibration,
    npy_shape,
    read_distance,
    read_json,
    read_rgb,
    reject_release,
    require_folder,
    rgb_size,
)
from fdn.sources.vehicle import (
    MAX_FRAME_INTERVAL_US,
    MIN_FRAME_INTERVAL_US,
    STRICT,
    check_speed,
    check_timestamp,
    check_vehicle_series,
    vehicle_record,
)

__all__ = [
    "MIN_FRAME_INTERVAL_US",
    "MAX_FRAME_INTERVAL_US",
    "check_vehicle_series",
    "is_sequence_folder",
    "SequenceFolder",
]

_RGB_DIRS = ("rgb", "rgb_images")
_IMAGE_EXT = (".png", ".jpg", ".jpeg")
_STEM = re.compile(r"^(\d+)")


def _matrix(value: Any, where: str) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FormatError(f"{where}: not a 4x4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise FormatError(f"{where}: expected a finite 4x4 matrix, got shape {T.shape}")
    return T


def is_sequence_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like a sequence folder: rgb/ (or rgb_images/) and calibration.json (or calibration/)."""
    p = Path(path)
    # exists(), not is_file(): a FIFO or folder named calibration.json is a sequence whose reader names the fault
    return any((p / d).is_dir() for d in _RGB_DIRS) and ((p / "calibration.json").exists() or (p / "calibration").is_dir())


class SequenceFolder:
    """One sequence folder (see the module docstring).

    ``frames``: sorted frame indices (from the rgb file names); ``camera``: the
    calibration (FisheyeCamera, at the stored image size). Readers by frame
    index: ``rgb(i) -> uint8 [H, W, 3]``, ``distance(i) -> float32 [H, W]``,
    ``dynamic(i) -> bool [H, W]``, ``vehicle(i) -> dict``, ``T_world_camera(i)
    -> float64 [4, 4]``, ``T_world_vehicle(i)``; ``has_distance``, ``has_poses``.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        require_folder(self.path, "sequence folder")  # absent: not found; a file: "is a file, not a folder"
        reject_release(self.path, "a sequence folder (calibration.json, rgb/, vehicle_data/)")
        rgb_dir = next((self.path / d for d in _RGB_DIRS if (self.path / d).is_dir()), None)
        if rgb_dir is None:
            raise MissingDataError(f"{self.path}: no rgb/ (or rgb_images/) folder")
        self._rgb: dict[int, Path] = {}
        for p in sorted(rgb_dir.iterdir()):
            m = _STEM.match(p.name)
            if m and p.suffix.lower() in _IMAGE_EXT and not p.name.startswith("."):
                i = int(m.group(1))
                if i in self._rgb:
                    raise FormatError(f"{p}: two images for frame {i} ({self._rgb[i].name})")
                self._rgb[i] = p
        if not self._rgb:
            raise MissingDataError(f"{rgb_dir}: no images")
        self.frames: list[int] = sorted(self._rgb)
        self._camera: FisheyeCamera | None = None
        self._poses: dict[int, dict] | None = None

    # ------------------------------------------------------------------ calibration
    @property
    def calibration_path(self) -> Path:
        p = self.path / "calibration.json"
        if p.exists():  # a FIFO or a folder of that name: load_calibration names it
            return p
        d = self.path / "calibration"
        if d.is_dir():
            files = sorted(d.glob("*.json"))
            if len(files) == 1:
                return files[0]
            if len(files) > 1:
                raise FormatError(f"{d}: {len(files)} calibration files, expected one")
        raise MissingDataError(f"{self.path}: calibration.json not found")

    @property
    def camera(self) -> FisheyeCamera:
        if self._camera is None:
            self._camera = load_calibration(self.calibration_path)
        return self._camera

    # ------------------------------------------------------------------ per frame
    def _stem(self, i: int) -> str:
        try:
            return self._rgb[int(i)].stem
        except KeyError:
            raise MissingDataError(f"{self.path}: no frame {i}") from None

    def _find(self, folder: str, i: int, ext: str) -> Path:
        p = self.path / folder / f"{self._stem(i)}{ext}"
        if not p.is_file():
            raise MissingDataError(f"{p}: file not found")
        return p

    def rgb_path(self, i: int) -> Path:
        """The image file of frame i (MissingDataError for an unknown frame)."""
        p = self._rgb.get(int(i))
        if p is None:
            raise MissingDataError(f"{self.path}: no frame {i}")
        return p

    def distance_path(self, i: int) -> Path:
        """The ground-truth distance file of frame i (MissingDataError when it does not exist)."""
        return self._find("distance", i, ".npy")

    def rgb(self, i: int) -> np.ndarray:
        """uint8 [H, W, 3] RGB of frame i (fdn.sources.base.read_rgb: the doctor's rule and message)."""
        p = self.rgb_path(i)
        img = read_rgb(p)
        self._check_size(p, img.shape[1], img.shape[0], "image")
        return img

    def _check_size(self, p: Path, width: int, height: int, what: str) -> None:
        cam = self.camera
        if (width, height) != (cam.width, cam.height):
            raise FormatError(
                f"{p}: {what} is {width}x{height} but {self.calibration_path}: fields 'intrinsic.width', "
                f"'intrinsic.height' say {cam.width}x{cam.height}"
            )

    def distance(self, i: int) -> np.ndarray:
        """float32 [H, W] metres of frame i, 0 = no surface (MissingDataError if absent)."""
        return read_distance(self.distance_path(i))  # NaN / inf / negative: FormatError counting them

    def dynamic(self, i: int) -> np.ndarray:
        """bool [H, W] of frame i: a moving object is seen (MissingDataError if absent)."""
        import cv2

        p = self._find("dynamic", i, ".png")
        check_regular_file(p, "a PNG mask")  # a FIFO would block cv2.imread
        m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if m is None or m.ndim != 2:
            raise FormatError(f"{p}: expected a single-channel PNG mask")
        return m > 127

    def vehicle(self, i: int) -> dict:
        """vehicle_data of frame i: {"timestamp": us, "ego_speed": km/h, "yaw_rate": deg/s, ...}."""
        p = self.path / "vehicle_data" / f"{self._stem(i)}.json"
        data = read_json(p)
        record = vehicle_record(data, p, STRICT)  # fields present, numbers, finite (fdn.sources.vehicle)
        assert record is not None  # STRICT raised otherwise
        check_speed(record["ego_speed"], str(p), STRICT)
        check_timestamp(record["timestamp"], str(p), STRICT)
        return data

    # ------------------------------------------------------------------ validation
    def validate(self) -> None:
        """Check the whole folder before work starts; raises a UserError naming the file and the field.

        The calibration (loads, usable field of view); every image's size against it and
        its colour mode (headers only, via PIL: a truncated frame is found when it is read,
        by :func:`fdn.sources.base.read_rgb`, or before by ``fdn doctor``); every distance / dynamic file present has that size
        too (headers only); the vehicle data of every frame, as a series
        (:func:`check_vehicle_series`). About 0.1 ms per frame: nothing is decoded.
        """
        self.camera  # noqa: B018 (loads and checks the calibration: CalibrationError names the field)
        for i in self.frames:
            p = self._rgb[i]
            self._check_size(p, *rgb_size(p), "image")  # header only; grey frames refused here already
        for i in self.frames:
            p = self.path / "distance" / f"{self._stem(i)}.npy"
            if p.is_file():
                shape, dtype = npy_shape(p)
                if shape[-1:] == (1,) and len(shape) == 3:
                    shape = shape[:2]
                if len(shape) != 2 or dtype.kind != "f":
                    raise FormatError(f"{p}: expected a float [H, W] array, got {dtype} {shape}")
                self._check_size(p, shape[1], shape[0], "distance map")
            p = self.path / "dynamic" / f"{self._stem(i)}.png"
            if p.is_file():
                self._check_size(p, *image_size(p), "dynamic mask")
        where = [str(self.path / "vehicle_data" / f"{self._stem(i)}.json") for i in self.frames]
        records = [self.vehicle(i) for i in self.frames]
        check_vehicle_series([r["timestamp"] for r in records], [r["ego_speed"] for r in records], where, self.frames)

    # ------------------------------------------------------------------ poses
    @property
    def has_poses(self) -> bool:
        return (self.path / "poses.json").is_file()

    @property
    def has_distance(self) -> bool:
        return (self.path / "distance").is_dir()

    def _pose_table(self) -> dict[int, dict]:
        if self._poses is None:
            p = self.path / "poses.json"
            data = read_json(p)
            if not isinstance(data, list):
                raise FormatError(f"{p}: expected a list of per-frame objects")
            table = {}
            for k, entry in enumerate(data):
                if not isinstance(entry, dict) or "frame" not in entry:
                    raise FormatError(f"{p}: entry {k} has no field 'frame'")
                table[int(entry["frame"])] = entry
            self._poses = table
        return self._poses

    def _pose(self, i: int, key: str) -> np.ndarray:
        table = self._pose_table()
        if int(i) not in table:
            raise MissingDataError(f"{self.path / 'poses.json'}: no entry for frame {i}")
        entry = table[int(i)]
        if key not in entry:
            raise FormatError(f"{self.path / 'poses.json'}: frame {i}: missing field '{key}'")
        return _matrix(entry[key], f"{self.path / 'poses.json'}: frame {i}: field '{key}'")

    def T_world_camera(self, i: int) -> np.ndarray:
        """float64 [4, 4] camera -> world of frame i (MissingDataError without poses.json)."""
        return self._pose(i, "T_world_camera")

    def T_world_vehicle(self, i: int) -> np.ndarray:
        """float64 [4, 4] vehicle -> world of frame i."""
        return self._pose(i, "T_world_vehicle")

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f"SequenceFolder({str(self.path)!r}, {len(self.frames)} frames)"
