"""What every reader of fdn.sources shares: errors that name the file, header readers, layout tests.

:class:`FormatError` (a malformed file) and :class:`MissingDataError` (a missing
one, a FileNotFoundError) name the file and the field; :func:`read_json`,
:func:`load_calibration`, :func:`image_size`, :func:`npy_shape` (the last two read
headers only, nothing is decoded) and :func:`read_distance` (ground-truth distance:
0 = no surface, anything else finite and positive) raise them. :func:`is_woodscape_release`
tells the WoodScape release's layout from a sequence folder, and :func:`reject_release`
refuses a release where another layout was asked for: the sequence readers call it,
so that a release is never read as a sequence.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fdn.errors import UserError
from fdn.geometry.camera import CalibrationError, CameraModel, FisheyeCamera
from fdn.geometry.central import CENTRAL_MODELS, CentralCamera

__all__ = [
    "FormatError",
    "MissingDataError",
    "image_size",
    "is_woodscape_release",
    "load_calibration",
    "npy_shape",
    "read_distance",
    "read_json",
    "reject_release",
]


class FormatError(UserError, ValueError):
    """A file of a sequence folder is malformed (message names the file and the field)."""


class MissingDataError(UserError, FileNotFoundError):
    """A file (or a frame's entry) of a sequence folder does not exist."""


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file; errors name the file (and line / column for syntax errors)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MissingDataError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise FormatError(f"{path}: is a folder, expected a JSON file") from None
    except OSError as e:
        raise FormatError(f"{path}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise FormatError(f"{path}: not a UTF-8 text file (byte {e.start}: {e.reason}); expected JSON") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None


def load_calibration(path: str | os.PathLike) -> CameraModel:
    """WoodScape-layout calibration JSON -> its camera (CalibrationError names file and field).

    ``intrinsic.model`` "radial_poly" (or absent): WoodScape's polynomial, FisheyeCamera;
    "kannala_brandt", "unified", "eucm", "double_sphere": fdn.geometry.central. Other
    formats (OpenCV, KITTI-360): fdn.sources.calibration.load_camera.
    """
    path = Path(path)
    if path.is_dir():
        raise CalibrationError(f"{path}: is a folder, expected a calibration JSON file")
    if not path.is_file():
        raise MissingDataError(f"{path}: calibration file not found")
    try:
        data = read_json(path)
    except FormatError as e:
        raise CalibrationError(str(e)) from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a JSON object with 'intrinsic' and 'extrinsic'")
    intrinsic = data.get("intrinsic")
    model = intrinsic.get("model", "radial_poly") if isinstance(intrinsic, dict) else "radial_poly"
    try:
        if model in CENTRAL_MODELS:
            return CentralCamera.from_dict(data, source=path)
        return FisheyeCamera.from_woodscape(path)
    except CalibrationError:
        raise
    except (TypeError, ValueError, KeyError) as e:
        raise CalibrationError(f"{path}: {e}") from None


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file from its header (PIL; the pixels are not decoded)."""
    from PIL import Image, UnidentifiedImageError  # PIL only here: the readers decode with OpenCV

    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except FileNotFoundError:
        raise MissingDataError(f"{path}: file not found") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise FormatError(f"{path}: not a readable image ({e})") from None


def npy_shape(path: str | os.PathLike) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of a .npy file from its header (the array is not read)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read_header(f)
    except FileNotFoundError:
        raise MissingDataError(f"{path}: file not found") from None
    except (OSError, ValueError, SyntaxError) as e:
        raise FormatError(f"{path}: not a readable .npy array ({e})") from None
    return tuple(int(n) for n in shape), dtype


def read_distance(path: str | os.PathLike) -> np.ndarray:
    """float32 [H, W] ground-truth distance (metres, 0 = no surface) of a .npy file; FormatError otherwise.

    A [H, W, 1] array is accepted. NaN, infinite or negative values are refused, counted
    in one line: the renderer writes 0 where there is no surface, so any of those is a
    corrupt or foreign file, and silently reading it as "no ground truth" there would
    evaluate on a different set of pixels than the file claims.
    """
    try:
        d = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise FormatError(f"{path}: not a readable .npy array ({e})") from None
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2 or d.dtype.kind != "f":
        raise FormatError(f"{path}: expected a float [H, W] array, got {d.dtype} {d.shape}")
    d = d.astype(np.float32, copy=False)
    finite = np.isfinite(d)
    if not finite.all() or (d < 0).any():  # one pass in the common case: every value valid
        counts = {"NaN": int(np.isnan(d).sum()), "infinite": int(np.isinf(d).sum()), "negative": int((d < 0).sum())}
        found = ", ".join(f"{n} {what}" for what, n in counts.items() if n)
        raise FormatError(f"{path}: ground-truth distance has {found} of {d.size} pixels "
                          "(0 marks no surface; every other value must be a finite distance > 0 m)")  # fmt: skip
    return d


def is_woodscape_release(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like a WoodScape release root (rgb_images/ with previous_images/ or calibration_data/)."""
    p = Path(path)
    return (p / "rgb_images").is_dir() and ((p / "previous_images").is_dir() or (p / "calibration_data").is_dir())


def reject_release(path: str | os.PathLike, expected: str) -> None:
    """FormatError when ``path`` is a WoodScape release but ``expected`` (another layout) was asked for.

    Its rgb_images/ would otherwise read as a sequence: unrelated images of four cameras
    as consecutive frames, with one calibration for all.
    """
    if is_woodscape_release(path):
        raise FormatError(
            f"{path}: this is a WoodScape release (rgb_images/ + previous_images/ pairs, one calibration per "
            f"image), not {expected}; read it with data.format = woodscape-release data.root={path} "
            "(preset: --config woodscape)"
        )
