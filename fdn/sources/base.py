"""What every reader of fdn.sources shares: errors that name the file, header readers, layout tests.

:class:`FormatError` (a malformed file) and :class:`MissingDataError` (a missing
one, a FileNotFoundError) name the file and the field; :func:`read_json`,
:func:`load_calibration`, :func:`image_size`, :func:`rgb_size`, :func:`npy_shape` (the
last three read headers only, nothing is decoded), :func:`read_rgb` (a colour frame,
decoded in full: the one rule for frames, shared by the readers and ``fdn doctor``) and
:func:`read_distance` (ground-truth distance: 0 = no surface, anything else finite and
positive) raise them. Each checks first that its file is a regular file
(:func:`check_regular_file`: a FIFO named like a frame would block the open);
:func:`require_folder` tells a missing folder from a file given as one.
:data:`MIN_IMAGE_SIDE` is the smallest image side rendering, training and evaluation
accept. :func:`is_woodscape_release`
tells the WoodScape release's layout from a sequence folder, and :func:`reject_release`
refuses a release where another layout was asked for: the sequence readers call it,
so that a release is never read as a sequence.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

import numpy as np

from fdn.errors import UserError
from fdn.geometry.camera import CalibrationError, CameraModel, FisheyeCamera
from fdn.geometry.central import CENTRAL_MODELS, CentralCamera

__all__ = [
    "MIN_IMAGE_SIDE",
    "FormatError",
    "MissingDataError",
    "check_regular_file",
    "image_size",
    "is_woodscape_release",
    "load_calibration",
    "npy_shape",
    "read_distance",
    "read_json",
    "read_rgb",
    "reject_release",
    "require_folder",
    "rgb_size",
]


#: The smallest image side (px) a recording may have, after data.crop, to be rendered, trained or
#: evaluated on: half the network's smallest input side (2^5 = 32, its total stride). A smaller
#: recording is upsampled more than 2x into the network, so its deepest feature cells see less
#: than one recorded pixel each; a 1x1 sequence rendered and trained without a word before.
MIN_IMAGE_SIDE = 16


class FormatError(UserError, ValueError):
    """A file of a sequence folder is malformed (message names the file and the field)."""


class MissingDataError(UserError, FileNotFoundError):
    """A file (or a frame's entry) of a sequence folder does not exist."""


_SPECIAL = ((stat.S_ISFIFO, "a named pipe (FIFO)"), (stat.S_ISCHR, "a character device"),
            (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))  # fmt: skip


def check_regular_file(path: str | os.PathLike, expected: str = "a file") -> None:
    """MissingDataError when ``path`` does not exist, FormatError unless it is a regular file (or a link to one).

    Every reader of fdn.sources calls this before opening a file: opening a FIFO blocks
    until some process writes to it (``fdn doctor`` hung on one named like a frame), and
    a device can read forever. The message names the path and what it is.
    """
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise MissingDataError(f"{path}: file not found") from None
    except OSError as e:
        raise FormatError(f"{path}: cannot read ({e.strerror})") from None
    if stat.S_ISREG(mode):
        return
    if stat.S_ISDIR(mode):
        raise FormatError(f"{path}: is a folder, expected {expected}")
    what = next((name for test, name in _SPECIAL if test(mode)), "not a regular file")
    raise FormatError(f"{path}: is {what}, not a regular file; expected {expected} "
                      "(not opened: reading it could block)")  # fmt: skip


def require_folder(path: str | os.PathLike, what: str = "folder", where: str = "") -> None:
    """MissingDataError when ``path`` does not exist, FormatError when it is a file (not "not found":
    the path is there, it is the wrong kind). ``what`` names the folder expected ("sequence folder"),
    ``where`` (optional) the file and field that gave the path, as a prefix."""
    p = Path(path)
    prefix = f"{where}: " if where else ""
    if p.is_dir():
        return
    if p.exists():
        raise FormatError(f"{prefix}{p}: is a file, not a folder (expected a {what})")
    raise MissingDataError(f"{prefix}{p}: {what} not found")


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file; errors name the file (and line / column for syntax errors)."""
    path = Path(path)
    check_regular_file(path, "a JSON file")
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
    if not path.exists():
        raise MissingDataError(f"{path}: calibration file not found")
    try:
        check_regular_file(path, "a calibration JSON file")  # a FIFO would block the read below
    except FormatError as e:
        raise CalibrationError(str(e)) from None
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
    w, h, _ = _image_header(path)
    return w, h


#: PIL modes a frame may have: colour, 8 bits per channel (alpha and palettes are converted to RGB,
#: as OpenCV's IMREAD_COLOR did before). Grey ("L", "LA", "1") and 16-bit / float single-channel
#: modes ("I;16", "I", "F") are refused: the network, the photometric loss and the colour jitter
#: take RGB, and a grey frame inside a colour sequence would be a different camera's (or a mask).
_COLOUR_MODES = ("RGB", "RGBA", "RGBX", "P", "PA", "CMYK", "YCbCr")


def _open_image(path: str | os.PathLike) -> Any:
    """The opened PIL image (its header parsed, nothing decoded); errors name the file."""
    from PIL import Image, UnidentifiedImageError  # PIL only in this module

    check_regular_file(path, "an image file")
    try:
        return Image.open(path)
    except FileNotFoundError:
        raise MissingDataError(f"{path}: file not found") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise FormatError(f"{path}: not a readable image ({e})") from None


def _image_header(path: str | os.PathLike) -> tuple[int, int, str]:
    with _open_image(path) as im:
        return int(im.size[0]), int(im.size[1]), str(im.mode)


def _check_colour(path: str | os.PathLike, mode: str) -> None:
    if mode not in _COLOUR_MODES:
        what = "grey (single-channel)" if mode in ("L", "LA", "1", "I;16", "I;16B", "I;16L", "I", "F") else mode
        raise FormatError(f"{path}: image is {what} (PIL mode {mode}); expected an 8-bit colour (RGB) image like "
                          "the other frames (convert it, e.g. with PIL Image.convert('RGB'))")  # fmt: skip


def rgb_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of a colour frame from its header, refusing grey frames (nothing decoded).

    The header-only half of :func:`read_rgb`: the readers' ``validate()`` and ``fdn doctor
    --quick`` use it; a truncated file passes here and fails in :func:`read_rgb`.
    """
    w, h, mode = _image_header(path)
    _check_colour(path, mode)
    return w, h


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """uint8 [H, W, 3] RGB of a colour frame, decoded in full: the one validity rule of frames.

    The sequence readers (training, evaluation) and ``fdn doctor`` call this, so a file
    one accepts the other does too, with the same one-line message: not a regular file,
    not an image, grey (:func:`rgb_size`), or truncated / corrupt (PIL's strict decoder:
    OpenCV returned a half-grey picture for a truncated JPEG without an error). Pixels
    are OpenCV's IMREAD_COLOR ones (the same libpng / libjpeg-turbo decode).
    """
    with _open_image(path) as im:  # one open: the header checks, then the decode
        _check_colour(path, im.mode)
        try:
            im.load()  # decodes every row: a truncated or corrupt file raises here
            rgb = np.asarray(im if im.mode == "RGB" else im.convert("RGB"))
        except (OSError, ValueError, SyntaxError) as e:
            raise FormatError(f"{path}: truncated or corrupt image ({e})") from None
    return np.ascontiguousarray(rgb, dtype=np.uint8)


def npy_shape(path: str | os.PathLike) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of a .npy file from its header (the array is not read)."""
    check_regular_file(path, "a .npy file")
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
    check_regular_file(path, "a .npy file")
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
