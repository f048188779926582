"""Reader of the WoodScape release as published (pairs, one calibration per image).

The official release (valeoai/WoodScape; read the same way by OmniDet's loader)
is a set of *pairs*, not sequences::

    ROOT/rgb_images/{frame}_{cam}.png                      the current image t
    ROOT/previous_images/{frame}_{cam}_prev.png            the previous image t-1 of the same camera
    ROOT/vehicle_data/rgb_images/{frame}_{cam}.json        {"timestamp": us, "ego_speed": km/h, ...} at t
    ROOT/vehicle_data/previous_images/{frame}_{cam}.json   the same at t-1 (no "_prev" in this name)
    ROOT/calibration_data/calibration/{frame}_{cam}.json   WoodScape calibration of that image

``frame`` is a zero-padded number (``00019``), unique across the four cameras
``cam`` in FV, MVL, MVR, RV, with gaps: consecutive numbers are unrelated
images, usually of other cameras. Only (previous, current) of one sample are a
temporal pair. OmniDet's split files (omnidet/data/train.txt, val.txt) list one
sample per line as ``00019_FV.png``.

A rendered release (``fdn synth dataset --layout woodscape-release``) adds
ground truth the real release does not have, under ``ROOT/synthetic/``::

    synthetic/ground_truth/distance/rgb_images/{frame}_{cam}.npy        float32 metres, 0 = none
    synthetic/ground_truth/distance/previous_images/{frame}_{cam}.npy
    synthetic/ground_truth/poses/{frame}_{cam}.json   {"T_world_camera", "T_world_camera_previous"}

Errors name the file and the field (:class:`fdn.sources.base.FormatError`,
:class:`~fdn.sources.base.MissingDataError`); a folder in another layout is
rejected with the layout that was expected, never read as something else.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from fdn.atomic import atomic_write_text
from fdn.geometry.camera import FisheyeCamera
from fdn.sources.base import FormatError, MissingDataError, check_regular_file, load_calibration, read_distance, read_json, read_rgb, rgb_size
from fdn.sources.vehicle import STRICT, check_timestamp, displacement_m, vehicle_record

__all__ = [
    "CAMERAS",
    "RELEASE_LAYOUT",
    "ReleaseSample",
    "WoodScapeRelease",
    "parse_sample_name",
    "read_split_file",
    "read_vehicle_file",
    "resolve_split_file",
    "sample_paths",
    "write_split_file",
]

CAMERAS = ("FV", "MVL", "MVR", "RV")
_NAME = re.compile(r"^(\d+)_([A-Z]+)$")

RELEASE_LAYOUT = (
    "rgb_images/{frame}_{cam}.png, previous_images/{frame}_{cam}_prev.png, "
    "vehicle_data/{rgb_images,previous_images}/{frame}_{cam}.json, "
    "calibration_data/calibration/{frame}_{cam}.json"
)
_FOLDERS = ("rgb_images", "previous_images", "vehicle_data/rgb_images", "vehicle_data/previous_images",
            "calibration_data/calibration")  # fmt: skip
_GT = Path("synthetic") / "ground_truth"


@dataclass(frozen=True, order=True)
class ReleaseSample:
    """One (previous, current) pair: ``frame`` as spelled in the file names (``"00019"``), ``camera``."""

    frame: str
    camera: str

    @property
    def id(self) -> str:
        return f"{self.frame}_{self.camera}"

    @property
    def number(self) -> int:
        return int(self.frame)


def sample_paths(root: str | os.PathLike, s: ReleaseSample) -> dict[str, Path]:
    """The five files of a sample: image, previous_image, vehicle, previous_vehicle, calibration."""
    root = Path(root)
    return {
        "image": root / "rgb_images" / f"{s.id}.png",
        "previous_image": root / "previous_images" / f"{s.id}_prev.png",
        "vehicle": root / "vehicle_data" / "rgb_images" / f"{s.id}.json",
        "previous_vehicle": root / "vehicle_data" / "previous_images" / f"{s.id}.json",  # no "_prev" here
        "calibration": root / "calibration_data" / "calibration" / f"{s.id}.json",
    }


def parse_sample_name(name: str, where: str) -> ReleaseSample:
    """``00019_FV.png`` (or ``00019_FV``, or ``rgb_images/00019_FV.png``) -> ReleaseSample; FormatError else."""
    stem = Path(name.strip()).name
    for ext in (".png", ".jpg", ".jpeg", ".json"):
        if stem.lower().endswith(ext):
            stem = stem[: -len(ext)]
            break
    m = _NAME.match(stem)
    if not m:
        raise FormatError(f"{where}: expected a sample name FRAME_CAMERA.png such as 00019_FV.png, got {name.strip()!r}")
    if m.group(2) not in CAMERAS:
        raise FormatError(f"{where}: unknown camera {m.group(2)!r} in {name.strip()!r} (cameras: {', '.join(CAMERAS)})")
    return ReleaseSample(m.group(1), m.group(2))


def read_split_file(path: str | os.PathLike) -> list[ReleaseSample]:
    """Samples of an OmniDet split file (one ``00019_FV.png`` per line; blank lines and ``#`` comments skipped)."""
    path = Path(path)
    if path.exists():
        check_regular_file(path, "a split file")  # a FIFO given as --split would block read_text
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise MissingDataError(f"{path}: split file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise FormatError(f"{path}: cannot read the split file ({e})") from None
    samples: list[ReleaseSample] = []
    seen: dict[ReleaseSample, int] = {}
    for n, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        s = parse_sample_name(text, f"{path}: line {n}")
        if s in seen:
            raise FormatError(f"{path}: line {n}: sample {s.id} already listed on line {seen[s]}")
        seen[s] = n
        samples.append(s)
    if not samples:
        raise FormatError(f"{path}: the split file lists no samples")
    return samples


def resolve_split_file(root: str | os.PathLike, split: str) -> Path | None:
    """The split file that ``data.split`` names, or None for ``"all"`` (every rgb_images/ file).

    Looked up as given (absolute or relative to the current folder), then as
    ``ROOT/<split>`` and ``ROOT/<split>.txt``; MissingDataError names all three.
    """
    if split in ("", "all"):
        return None
    root = Path(root)
    candidates = [Path(split), root / split, root / f"{split}.txt"]
    for c in candidates:
        if c.is_file():
            return c
    raise MissingDataError(
        f"data.split = {split!r}: no split file (looked for {', '.join(str(c) for c in candidates)}); "
        "give a file listing samples such as 00019_FV.png (OmniDet's omnidet/data/train.txt), or 'all'"
    )


def read_vehicle_file(path: str | os.PathLike) -> dict[str, float]:
    """One vehicle_data JSON -> {"timestamp": us, "ego_speed": km/h} (floats); errors name file and field."""
    path = Path(path)
    record = vehicle_record(read_json(path), path, STRICT, optional=())  # fdn.sources.vehicle
    assert record is not None  # STRICT raised otherwise
    check_timestamp(record["timestamp"], str(path), STRICT)  # the doctor's range: nothing it rejects reads here
    return record


class WoodScapeRelease:
    """A WoodScape release root (see the module docstring).

    ``samples``: the pairs of the split (a split file, or every rgb_images/ file
    when ``split`` is None / "all"), sorted, optionally only some ``cameras``.
    Every file of every sample is checked to exist when the reader opens, so a
    missing file fails before training, naming the file. Per sample:
    ``image_path``, ``previous_path``, ``vehicle_path(s, previous)``,
    ``calibration_path``; ``rgb(s, previous=False) -> uint8 [H, W, 3]``,
    ``camera(s) -> FisheyeCamera`` (its own calibration, at the stored size),
    ``vehicle(s) -> (previous, current)`` dicts, ``displacement(s)`` in metres.
    A rendered release also has ``distance(s, previous)`` and ``T_world_camera(s, previous)``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | os.PathLike | None = None,
        cameras: Sequence[str] = (),
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise MissingDataError(f"{self.root}: WoodScape release folder not found")
        missing = [f for f in _FOLDERS if not (self.root / f).is_dir()]
        if missing:
            raise MissingDataError(
                f"{self.root}: not a WoodScape release: no {', '.join(f + '/' for f in missing)} "
                f"(expected {RELEASE_LAYOUT})"
            )
        for cam in cameras:
            if cam not in CAMERAS:
                raise FormatError(f"data.cameras: unknown camera {cam!r} (cameras: {', '.join(CAMERAS)})")
        split_file = resolve_split_file(self.root, str(split)) if split is not None else None
        self.split_file = split_file
        if split_file is not None:
            samples = read_split_file(split_file)
        else:
            samples = self._scan()
        if cameras:
            samples = [s for s in samples if s.camera in cameras]
        self.samples: list[ReleaseSample] = sorted(samples)
        if not self.samples:
            which = f"cameras {', '.join(cameras)}" if cameras else "any camera"
            raise MissingDataError(f"{split_file or self.root / 'rgb_images'}: no samples of {which}")
        self._check_files()
        self._cameras: dict[str, FisheyeCamera] = {}  # calibration JSON text -> camera
        self._by_sample: dict[str, FisheyeCamera] = {}  # sample id -> camera (each file read once)

    @property
    def path(self) -> Path:
        """The release root (``root``; the name fdn.sources.registry.Source gives it)."""
        return self.root

    # ------------------------------------------------------------------ listing
    def _scan(self) -> list[ReleaseSample]:
        out = []
        for p in sorted((self.root / "rgb_images").iterdir()):
            if p.name.startswith(".") or p.suffix.lower() not in (".png", ".jpg", ".jpeg"):
                continue
            out.append(parse_sample_name(p.name, str(p)))
        return out

    def _check_files(self) -> None:
        problems = []
        for s in self.samples:
            for p in (self.image_path(s), self.previous_path(s), self.vehicle_path(s, False),
                      self.vehicle_path(s, True), self.calibration_path(s)):  # fmt: skip
                if not p.is_file():
                    problems.append(p)
        if problems:
            more = f" (and {len(problems) - 1} more missing files)" if len(problems) > 1 else ""
            where = f" listed in {self.split_file}" if self.split_file else ""
            raise MissingDataError(f"{problems[0]}: file not found, needed by a sample{where}{more}")

    # ------------------------------------------------------------------ paths
    def image_path(self, s: ReleaseSample) -> Path:
        return sample_paths(self.root, s)["image"]

    def previous_path(self, s: ReleaseSample) -> Path:
        return sample_paths(self.root, s)["previous_image"]

    def vehicle_path(self, s: ReleaseSample, previous: bool) -> Path:
        return sample_paths(self.root, s)["previous_vehicle" if previous else "vehicle"]

    def calibration_path(self, s: ReleaseSample) -> Path:
        return sample_paths(self.root, s)["calibration"]

    # ------------------------------------------------------------------ data
    def camera(self, s: ReleaseSample) -> FisheyeCamera:
        """The sample's own calibration (shared object for identical calibration files)."""
        if s.id in self._by_sample:
            return self._by_sample[s.id]
        path = self.calibration_path(s)
        check_regular_file(path, "a calibration JSON file")  # a FIFO would block the read
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise MissingDataError(f"{path}: cannot read the calibration ({e.strerror})") from None
        cam = self._cameras.get(text)
        if cam is None:
            cam = load_calibration(path)
            self._cameras[text] = cam
        if cam.name and cam.name != s.camera:
            raise FormatError(f"{path}: field 'name' is {cam.name!r} but the file is of camera {s.camera}")
        self._by_sample[s.id] = cam
        return cam

    def vehicle(self, s: ReleaseSample) -> tuple[dict[str, float], dict[str, float]]:
        """(previous, current) vehicle data; FormatError unless time goes forward from previous to current."""
        prev = read_vehicle_file(self.vehicle_path(s, True))
        cur = read_vehicle_file(self.vehicle_path(s, False))
        if not cur["timestamp"] > prev["timestamp"]:
            raise FormatError(
                f"{self.vehicle_path(s, False)}: field 'timestamp' {cur['timestamp']:.0f} us is not after the "
                f"previous image's {prev['timestamp']:.0f} us ({self.vehicle_path(s, True)})"
            )
        return prev, cur

    def displacement(self, s: ReleaseSample) -> float:
        """Vehicle displacement from previous to current, metres: 0.5 (v_prev + v_cur) (t_cur - t_prev)
        (fdn.geometry.pose.vehicle_displacement)."""
        prev, cur = self.vehicle(s)
        return displacement_m(prev, cur)

    def rgb(self, s: ReleaseSample, previous: bool = False) -> np.ndarray:
        """uint8 [H, W, 3] RGB of the current (or previous) image; FormatError when its size is not the calibration's."""
        p = self.previous_path(s) if previous else self.image_path(s)
        img = read_rgb(p)  # the doctor's rule: decoded in full, grey refused
        cam = self.camera(s)
        if img.shape[:2] != (cam.height, cam.width):
            raise FormatError(
                f"{p}: image is {img.shape[1]}x{img.shape[0]} but {self.calibration_path(s)} "
                f"(fields 'intrinsic.width/height') is {cam.width}x{cam.height}"
            )
        return img

    def validate(self) -> None:
        """Check every sample before work starts (as SequenceFolder.validate): its calibration
        loads, both images have its size (headers only), both vehicle records parse and time
        goes forward from previous to current. Raises a UserError naming the file and the field.
        """
        for s in self.samples:
            cam = self.camera(s)
            for p in (self.previous_path(s), self.image_path(s)):
                w, h = rgb_size(p)
                if (w, h) != (cam.width, cam.height):
                    raise FormatError(f"{p}: image is {w}x{h} but {self.calibration_path(s)} "
                                      f"(fields 'intrinsic.width/height') is {cam.width}x{cam.height}")  # fmt: skip
            self.vehicle(s)

    # ------------------------------------------------------------------ rendered ground truth
    @property
    def has_ground_truth(self) -> bool:
        return (self.root / _GT).is_dir()

    def distance(self, s: ReleaseSample, previous: bool = False) -> np.ndarray:
        """float32 [H, W] rendered distance (metres, 0 = none); MissingDataError on a real release."""
        p = self.root / _GT / "distance" / ("previous_images" if previous else "rgb_images") / f"{s.id}.npy"
        if not p.is_file():
            raise MissingDataError(f"{p}: file not found (ground truth exists for rendered releases only)")
        return read_distance(p)  # NaN / inf / negative: FormatError counting them

    def T_world_camera(self, s: ReleaseSample, previous: bool = False) -> np.ndarray:
        """float64 [4, 4] camera -> world of the current (or previous) image (rendered releases)."""
        p = self.root / _GT / "poses" / f"{s.id}.json"
        data = read_json(p)
        key = "T_world_camera_previous" if previous else "T_world_camera"
        if not isinstance(data, dict) or key not in data:
            raise FormatError(f"{p}: missing field '{key}'")
        T = np.asarray(data[key], dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise FormatError(f"{p}: field '{key}' must be a finite 4x4 matrix")
        return T

    def __len__(self) -> int:
        return len(self.samples)

    def __repr__(self) -> str:
        cams = sorted({s.camera for s in self.samples})
        return f"WoodScapeRelease({str(self.root)!r}, {len(self.samples)} pairs, cameras {', '.join(cams)})"


def write_split_file(path: str | os.PathLike, samples: Iterable[ReleaseSample]) -> None:
    """Write an OmniDet-style split file (one ``00019_FV.png`` per line), atomically."""
    atomic_write_text(path, "".join(f"{s.id}.png\n" for s in samples))
