"""Reader of one raw KITTI drive (the pinhole variant of the paper, KITTI Eigen split).

Layout (KITTI raw data devkit, readme.txt; only the left colour camera is read)::

    <root>/<date>/calib_cam_to_cam.txt                 P_rect_02 (3x4), S_rect_02 (W H)
    <root>/<date>/<date>_drive_<id>_sync/              <- the drive folder (KittiDrive(path))
        image_02/data/0000000000.png                   rectified RGB, S_rect_02 pixels
        image_02/timestamps.txt                        one "YYYY-MM-DD HH:MM:SS.fffffffff" per frame
        oxts/data/0000000000.txt                       30 numbers: lat lon alt roll pitch yaw vn ve vf ...
        oxts/timestamps.txt
        proj_depth/groundtruth/image_02/0000000005.png optional: KITTI depth benchmark, uint16 / 256 m, 0 = none

Conversions at this border (CONVENTIONS.md):

* camera: ``PinholeCamera.from_matrix(P_rect_02[:, :3], *S_rect_02)``; KITTI's
  rectified pixel coordinates put pixel centres on integers, like this project.
  The translation column of P_rect_02 (stereo baseline) is not used.
* ``vehicle(i)``: ``{"timestamp": us, "ego_speed": km/h, "yaw_rate": deg/s}``
  with ego_speed = 3.6 vf (oxts field 8, forward velocity in m/s; a standing
  car's measurement noise, vf in [-0.1, 0) m/s, reads as 0; faster backwards
  driving is an error: the scale from speed needs forward motion) and yaw_rate =
  degrees(wu) (field 22, rad/s about the vehicle's up axis). The timestamp is
  the camera's (image_02/timestamps.txt: the exposure the image belongs to),
  or the oxts one when the camera has none; integer microseconds since the
  Unix epoch (the clock is taken as UTC), parsed with integer arithmetic and
  rounded half-up from nanoseconds (no float in between).
* Ground truth is DEPTH (z), as KITTI stores it: ``depth(i)`` returns it as is.
  ``distance(i)`` converts it to Euclidean distance with the recorded camera
  (distance = z / cos(theta), exact per pixel) for the parts of the pipeline
  that compare distances; the evaluation of a depth network (``model.output =
  depth``) compares depth with ``depth(i)`` directly (fdn.evaluation.evaluate).

Malformed files raise :class:`fdn.sources.base.FormatError` (calibration:
:class:`fdn.geometry.camera.CalibrationError`), missing ones :class:`MissingDataError`;
messages name the file, the line and the field. :meth:`KittiDrive.validate`
checks a whole drive before training or evaluation starts (image sizes from the
PNG headers, one timestamp per frame, the vehicle data as a series).
"""

from __future__ import annotations

import calendar
import math
import os
import re
from pathlib import Path

import numpy as np
import torch

from fdn.geometry.camera import CalibrationError, PinholeCamera, depth_to_distance
from fdn.sources.base import FormatError, MissingDataError, check_regular_file, image_size, read_rgb, rgb_size
from fdn.sources.vehicle import STRICT, ProblemSink, check_vehicle_series

__all__ = [
    "OXTS_FIELDS",
    "parse_timestamp_us",
    "read_timestamps",
    "read_calib_cam_to_cam",
    "read_calib_fields",
    "read_oxts",
    "read_depth_png",
    "is_kitti_drive",
    "is_kitti_raw",
    "kitti_speed_kmh",
    "KittiDrive",
    "KittiRaw",
]

#: The 30 values of an oxts line, in order (KITTI raw devkit readme.txt).
OXTS_FIELDS: tuple[str, ...] = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip
_VF = OXTS_FIELDS.index("vf")  # 8
_WU = OXTS_FIELDS.index("wu")  # 22
#: |vf| below this (m/s) on a standing car is measurement noise: a negative vf that small reads as 0.
VF_NOISE_MPS = 0.1

_TIMESTAMP = re.compile(r"^(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?$")
_FRAME_NAME = re.compile(r"^(\d+)\.png$", re.IGNORECASE)
CALIB_FILE = "calib_cam_to_cam.txt"
DEPTH_DIR = Path("proj_depth") / "groundtruth" / "image_02"


def parse_timestamp_us(text: str, where: str = "timestamp") -> int:
    """``"YYYY-MM-DD HH:MM:SS.fffffffff"`` -> integer microseconds since the Unix epoch (UTC).

    Integer arithmetic only: the fraction (up to 9 digits) is read as nanoseconds
    and rounded half-up to microseconds. ``where`` names the file and line in errors.
    """
    m = _TIMESTAMP.match(text.strip())
    if m is None:
        raise FormatError(f"{where}: expected 'YYYY-MM-DD HH:MM:SS.fffffffff', got {text.strip()!r}")
    year, month, day, hour, minute, second = (int(g) for g in m.groups()[:6])
    if not (1 <= month <= 12 and 1 <= day <= 31 and hour < 24 and minute < 60 and second < 61):
        raise FormatError(f"{where}: date/time out of range in {text.strip()!r}")
    frac = m.group(7) or ""
    ns = int(frac.ljust(9, "0")) if frac else 0
    seconds = calendar.timegm((year, month, day, hour, minute, second, 0, 0, 0))
    return seconds * 1_000_000 + (ns + 500) // 1000


def read_timestamps(path: str | os.PathLike) -> list[int]:
    """timestamps.txt -> one integer microsecond timestamp per (non-empty) line, in frame order."""
    path = Path(path)
    check_regular_file(path)  # missing: "file not found"; a FIFO or device is named, not opened
    lines = path.read_text(encoding="utf-8").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    return [parse_timestamp_us(line, f"{path}: line {k + 1}") for k, line in enumerate(lines)]


def _numbers(path: Path, key: str, text: str, count: int, lineno: int) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise CalibrationError(f"{path}: line {lineno}: field '{key}' is not a list of numbers: {text.strip()!r}") from None
    if values.size != count:
        raise CalibrationError(f"{path}: line {lineno}: field '{key}' needs {count} numbers, got {values.size}")
    if not np.isfinite(values).all():
        raise CalibrationError(f"{path}: line {lineno}: field '{key}' has non-finite values")
    return values


def read_calib_fields(path: str | os.PathLike, fields: dict[str, int]) -> dict[str, np.ndarray]:
    """``KEY: numbers`` lines of a KITTI calibration file -> {key: float64 [count]} for ``fields`` {key: count}.

    Other keys are ignored; a missing, repeated or malformed field is a CalibrationError
    naming the file, the line and the key.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"{path}: calibration file not found")
    found: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if ":" not in line:
            continue
        key, value = line.split(":", 1)
        key = key.strip()
        if key in fields:
            if key in found:
                raise CalibrationError(f"{path}: line {lineno}: field '{key}' given twice")
            found[key] = _numbers(path, key, value, fields[key], lineno)
    for key in fields:
        if key not in found:
            raise CalibrationError(f"{path}: missing field '{key}'")
    return found


def read_calib_cam_to_cam(path: str | os.PathLike, camera: str = "02") -> PinholeCamera:
    """calib_cam_to_cam.txt -> the rectified PinholeCamera of camera ``camera`` (``"02"``: left colour).

    K = P_rect_XX[:, :3] (3x4 row-major, 12 numbers), size = S_rect_XX (W H). Raises
    CalibrationError naming the file, the line and the key for a missing or malformed
    field, a skewed or non-canonical K (P[2, :3] must be (0, 0, 1)).
    """
    found = read_calib_fields(path, {f"P_rect_{camera}": 12, f"S_rect_{camera}": 2})
    P = found[f"P_rect_{camera}"].reshape(3, 4)
    size = found[f"S_rect_{camera}"]
    key_p, key_s = f"P_rect_{camera}", f"S_rect_{camera}"
    if not np.allclose(P[2, :3], (0.0, 0.0, 1.0), atol=1e-9):
        raise CalibrationError(f"{path}: field '{key_p}': third row of K must be (0, 0, 1), got {P[2, :3].tolist()}")
    if abs(P[0, 1]) > 1e-9 * max(abs(P[0, 0]), 1.0) or abs(P[1, 0]) > 1e-9:
        raise CalibrationError(f"{path}: field '{key_p}': skewed K is not supported (K[0, 1] = {P[0, 1]})")
    if not all(float(s).is_integer() and s > 0 for s in size):
        raise CalibrationError(f"{path}: field '{key_s}': image size must be positive integers, got {size.tolist()}")
    try:
        cam = PinholeCamera.from_matrix(P[:, :3], int(size[0]), int(size[1]))
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: field '{key_p}': {exc}") from None
    cam.name = f"kitti_{camera}"
    return cam


def read_oxts(path: str | os.PathLike) -> np.ndarray:
    """One oxts/data/*.txt file -> float64 [30] (fields in :data:`OXTS_FIELDS` order)."""
    path = Path(path)
    check_regular_file(path)  # missing: "file not found"; a FIFO or device is named, not opened
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    if len(lines) != 1:
        raise FormatError(f"{path}: expected one line of {len(OXTS_FIELDS)} numbers, got {len(lines)} lines")
    parts = lines[0].split()
    if len(parts) != len(OXTS_FIELDS):
        raise FormatError(f"{path}: line 1: expected {len(OXTS_FIELDS)} numbers, got {len(parts)}")
    values = np.empty(len(parts), dtype=np.float64)
    for k, p in enumerate(parts):
        try:
            values[k] = float(p)
        except ValueError:
            raise FormatError(f"{path}: line 1: field '{OXTS_FIELDS[k]}' (value {k}) is not a number: {p!r}") from None
    for k in (_VF, _WU):
        if not math.isfinite(values[k]):
            raise FormatError(f"{path}: line 1: field '{OXTS_FIELDS[k]}' is not finite: {parts[k]!r}")
    return values


def read_depth_png(path: str | os.PathLike) -> np.ndarray:
    """KITTI depth-benchmark PNG (uint16, depth * 256, 0 = no measurement) -> float32 [H, W] metres."""
    import cv2

    path = Path(path)
    check_regular_file(path)  # missing: "file not found"; a FIFO or device is named, not opened
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
        what = "unreadable" if raw is None else f"{raw.dtype} {raw.shape}"
        raise FormatError(f"{path}: expected a single-channel uint16 depth PNG, got {what}")
    return (raw.astype(np.float32) / 256.0).astype(np.float32)


def is_kitti_drive(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like a raw KITTI drive folder (image_02/data and oxts/data)."""
    p = Path(path)
    return (p / "image_02" / "data").is_dir() and (p / "oxts" / "data").is_dir()


def is_kitti_raw(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like a KITTI raw root: calib_cam_to_cam.txt in it or in one of its (date) folders."""
    p = Path(path)
    return (p / CALIB_FILE).is_file() or any((d / CALIB_FILE).is_file() for d in p.iterdir() if d.is_dir())


def kitti_speed_kmh(vf: float, where: str, sink: ProblemSink = STRICT) -> float | None:
    """oxts ``vf`` (m/s, signed) -> ego speed in km/h: 3.6 vf, a standing car's noise vf in
    [-VF_NOISE_MPS, 0) read as 0; faster backwards is an error (``where`` names the file and line),
    then None when ``sink`` collects."""
    if vf < -VF_NOISE_MPS:
        sink.error(f"{where}: field 'vf' is {vf!r} m/s: driving backwards is not supported (the metric scale "
                   "needs forward motion)")  # fmt: skip
        return None
    return max(vf, 0.0) * 3.6


class KittiDrive:
    """One raw KITTI drive folder, with the interface of fdn.sources.woodscape.SequenceFolder.

    ``frames``: sorted frame indices (from image_02/data); ``camera``: PinholeCamera
    at S_rect_02 size (from ``<drive>/../calib_cam_to_cam.txt``, or one inside the
    drive folder). Readers by frame index: ``rgb(i) -> uint8 [H, W, 3]``,
    ``vehicle(i) -> {"timestamp": us, "ego_speed": km/h, "yaw_rate": deg/s}``,
    ``depth(i) -> float32 [H, W]`` metres (z, 0 = none), ``distance(i) -> float32
    [H, W]`` (the depth converted to Euclidean distance with ``camera``).
    ``has_distance`` / ``has_depth``: proj_depth/groundtruth/image_02 exists;
    ``has_poses`` is False (``T_world_camera`` raises MissingDataError).
    ``ground_truth = "depth"`` tells the evaluation what the files store.
    """

    ground_truth = "depth"

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise MissingDataError(f"{self.path}: KITTI drive folder not found")
        image_dir = self.path / "image_02" / "data"
        if not image_dir.is_dir():
            raise MissingDataError(f"{self.path}: no image_02/data folder (not a raw KITTI drive)")
        self._rgb: dict[int, Path] = {}
        for p in sorted(image_dir.iterdir()):
            m = _FRAME_NAME.match(p.name)
            if m:
                self._rgb[int(m.group(1))] = p
        if not self._rgb:
            raise MissingDataError(f"{image_dir}: no .png images")
        self.frames: list[int] = sorted(self._rgb)
        self._camera: PinholeCamera | None = None
        self._stamps: dict[str, list[int] | None] = {}

    # ------------------------------------------------------------------ calibration
    @property
    def calibration_path(self) -> Path:
        for p in (self.path.parent / CALIB_FILE, self.path / CALIB_FILE):
            if p.is_file():
                return p
        raise MissingDataError(f"{self.path.parent / CALIB_FILE}: calibration file not found")

    @property
    def camera(self) -> PinholeCamera:
        if self._camera is None:
            self._camera = read_calib_cam_to_cam(self.calibration_path, "02")
        return self._camera

    # ------------------------------------------------------------------ per frame
    def _name(self, i: int) -> str:
        p = self._rgb.get(int(i))
        if p is None:
            raise MissingDataError(f"{self.path}: no frame {i}")
        return p.stem

    def rgb(self, i: int) -> np.ndarray:
        """uint8 [H, W, 3] RGB of frame i (must have the calibration's S_rect_02 size)."""
        p = self.path / "image_02" / "data" / f"{self._name(i)}.png"
        img = read_rgb(p)  # the doctor's rule: decoded in full, grey refused
        cam = self.camera
        if img.shape[:2] != (cam.height, cam.width):
            raise FormatError(
                f"{p}: image is {img.shape[1]}x{img.shape[0]} but {self.calibration_path}: "
                f"S_rect_02 says {cam.width}x{cam.height}"
            )
        return img

    def _timestamps(self, sensor: str) -> list[int] | None:
        if sensor not in self._stamps:
            p = self.path / sensor / "timestamps.txt"
            self._stamps[sensor] = read_timestamps(p) if p.is_file() else None
        return self._stamps[sensor]

    def timestamp_us(self, i: int) -> int:
        """Integer microseconds of frame i: image_02/timestamps.txt, else oxts/timestamps.txt."""
        self._name(i)
        for sensor in ("image_02", "oxts"):
            stamps = self._timestamps(sensor)
            if stamps is not None:
                if int(i) >= len(stamps):
                    raise FormatError(
                        f"{self.path / sensor / 'timestamps.txt'}: no line for frame {i} ({len(stamps)} lines)"
                    )
                return stamps[int(i)]
        raise MissingDataError(f"{self.path}: no image_02/timestamps.txt or oxts/timestamps.txt")

    def oxts(self, i: int) -> np.ndarray:
        """float64 [30] oxts record of frame i (fields :data:`OXTS_FIELDS`)."""
        return read_oxts(self.path / "oxts" / "data" / f"{self._name(i)}.txt")

    def vehicle(self, i: int) -> dict:
        """{"timestamp": us (int), "ego_speed": km/h (3.6 vf), "yaw_rate": deg/s (wu)} of frame i.

        vf in [-VF_NOISE_MPS, 0) (a standing car's noise) gives 0; below that, FormatError.
        """
        o = self.oxts(i)
        speed = kitti_speed_kmh(float(o[_VF]), f"{self.path / 'oxts' / 'data' / (self._name(i) + '.txt')}: line 1")
        return {
            "timestamp": self.timestamp_us(i),
            "ego_speed": speed,
            "yaw_rate": math.degrees(float(o[_WU])),
        }

    def validate(self) -> None:
        """Check the whole drive before work starts; raises a UserError naming the file and the field.

        The calibration; every image's size against S_rect_02 (PNG headers, nothing
        decoded); every depth PNG present has that size too; one timestamp per frame;
        the vehicle data as a series (fdn.sources.vehicle.check_vehicle_series).
        """
        cam = self.camera
        for i in self.frames:
            p = self._rgb[i]
            w, h = rgb_size(p)  # header only, grey refused
            if (w, h) != (cam.width, cam.height):
                raise FormatError(
                    f"{p}: image is {w}x{h} but {self.calibration_path}: field 'S_rect_02' says {cam.width}x{cam.height}"
                )
            d = self.path / DEPTH_DIR / p.name
            if d.is_file() and image_size(d) != (cam.width, cam.height):
                w, h = image_size(d)
                raise FormatError(f"{d}: depth map is {w}x{h}, the camera ({self.calibration_path}: 'S_rect_02') is {cam.width}x{cam.height}")
        records = [self.vehicle(i) for i in self.frames]
        sensor = "image_02" if self._timestamps("image_02") is not None else "oxts"
        where = [f"{self.path / sensor / 'timestamps.txt'}: line {int(i) + 1}" for i in self.frames]
        check_vehicle_series([r["timestamp"] for r in records], [r["ego_speed"] for r in records], where, self.frames)

    @property
    def has_depth(self) -> bool:
        return (self.path / DEPTH_DIR).is_dir()

    has_distance = has_depth

    @property
    def has_poses(self) -> bool:
        return False

    def depth(self, i: int) -> np.ndarray:
        """float32 [H, W] ground-truth depth z in metres of frame i, 0 = none (MissingDataError if absent)."""
        p = self.path / DEPTH_DIR / f"{self._name(i)}.png"
        d = read_depth_png(p)
        cam = self.camera
        if d.shape != (cam.height, cam.width):
            raise FormatError(f"{p}: depth map is {d.shape[1]}x{d.shape[0]}, the camera is {cam.width}x{cam.height}")
        return d

    def distance(self, i: int) -> np.ndarray:
        """float32 [H, W] Euclidean distance of frame i: depth(i) / cos(theta) per pixel, 0 = none."""
        depth = torch.from_numpy(np.asarray(self.depth(i), dtype=np.float64))
        # the camera's cached pixel rays: no per-frame rebuild of the ray table
        return depth_to_distance(depth, self.camera).numpy().astype(np.float32)

    def dynamic(self, i: int) -> np.ndarray:
        raise MissingDataError(f"{self.path}: KITTI drives have no dynamic-object masks")

    def T_world_camera(self, i: int) -> np.ndarray:
        raise MissingDataError(f"{self.path}: poses from oxts are not read (no T_world_camera)")

    def T_world_vehicle(self, i: int) -> np.ndarray:
        raise MissingDataError(f"{self.path}: poses from oxts are not read (no T_world_vehicle)")

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f"KittiDrive({str(self.path)!r}, {len(self.frames)} frames)"


class KittiRaw:
    """A KITTI raw root: ``<root>/<date>/<date>_drive_<id>_sync/`` drives (or drives beside a
    calib_cam_to_cam.txt in ``root`` itself). ``drives``: their folders, sorted (date folders
    first, then drives of the root); each opens as a :class:`KittiDrive`."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise MissingDataError(f"{self.path}: KITTI raw folder not found")
        dates = sorted(d for date in self.path.iterdir() if date.is_dir() for d in date.iterdir() if is_kitti_drive(d))
        own = sorted(d for d in self.path.iterdir() if is_kitti_drive(d)) if (self.path / CALIB_FILE).is_file() else []
        self.drives: list[Path] = dates + own

    def validate(self) -> None:
        """Every drive's :meth:`KittiDrive.validate`; MissingDataError when there is none."""
        if not self.drives:
            raise MissingDataError(f"{self.path}: no drive folders (<date>_drive_<id>_sync with image_02/data and oxts/data)")
        for d in self.drives:
            KittiDrive(d).validate()

    def __len__(self) -> int:
        return len(self.drives)

    def __repr__(self) -> str:
        return f"KittiRaw({str(self.path)!r}, {len(self.drives)} drives)"
