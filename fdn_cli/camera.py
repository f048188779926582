"""``fdn camera``: inspect a WoodScape calibration.

Prints the field of view and the image circle, and writes a picture: the image
(the real one when given, else a grey canvas) with the incidence-angle isolines
every ``--step`` degrees, the 90-degree line emphasised, and the valid-pixel
boundary (drawn by :func:`fdn.viz.draw_theta_isolines`).
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import cv2
import numpy as np

from fdn.errors import UserError
from fdn.geometry.camera_info import describe
from fdn.memory import check_memory
from fdn.paths import default_calibration, default_image
from fdn.sources.calibration import load_camera
from fdn.viz import draw_theta_isolines, save_png

__all__ = ["camera_memory_bytes", "check_output_path", "main"]


def camera_memory_bytes(width: int, height: int) -> float:
    """Estimated peak memory of ``fdn camera`` on a ``width`` x ``height`` calibration: 55 bytes a pixel
    measured (maximum resident set, 640x483 against 2560x1932, at 06e61cd), 64 used, + 0.3 GB for
    numpy, torch and OpenCV."""
    return 0.3e9 + 64.0 * int(width) * int(height)


def check_output_path(path: Path, option: str = "--out") -> None:
    """UserError (naming ``option`` and ``path``) unless a file can be written at ``path``.

    Checked before any work: ``path`` must not be a folder, and its nearest existing
    ancestor must be a writable folder (not a file used as a folder).
    """
    if path.is_dir():
        raise UserError(f"{option} {path}: is a folder, expected a file name")
    parent = path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise UserError(f"{option} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{option} {path}: folder {parent} is not writable")


def main(argv: list[str], prog: str = "fdn camera") -> int:
    """``fdn camera``: print the field of view of a calibration and write its isolines picture."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("--calib", type=Path, default=None,
                        help="calibration: WoodScape JSON (any intrinsic.model), OpenCV fisheye YAML / JSON or KITTI-360 "
                             "YAML (default: the front camera)")
    parser.add_argument("--image", type=Path, default=None, help="image to draw on (default: the real front image when the default calibration is used)")
    parser.add_argument("--step", type=float, default=15.0, help="isoline step in degrees (default 15)")
    parser.add_argument("--out", type=Path, default=Path("camera_isolines.png"), help="picture to write")
    parser.add_argument("--max-memory-gb", type=float, default=None,
                        help="refuse a calibration whose picture would need more memory than this "
                             "(default $FDN_MAX_MEMORY_GB or 75%% of RAM)")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.step) and 0 < args.step <= 180):
        parser.error(f"--step must be a number of degrees in (0, 180], got {args.step}")
    if args.max_memory_gb is not None and not (math.isfinite(args.max_memory_gb) and args.max_memory_gb > 0):
        parser.error(f"--max-memory-gb must be a positive number of GB, got {args.max_memory_gb}")
    check_output_path(args.out)
    calib = args.calib or default_calibration()
    camera = load_camera(calib)  # a folder, non-UTF-8, bad fields: CalibrationError naming the file
    # the picture, the incidence-angle map and the pixel rays are per-pixel arrays: refuse a size
    # the machine cannot hold before allocating the first of them
    check_memory(camera_memory_bytes(camera.width, camera.height),
                 f"{calib}: a {camera.width}x{camera.height} calibration", args.max_memory_gb)  # fmt: skip
    image_path = args.image if args.image is not None else (default_image() if args.calib is None else None)
    if image_path is not None:
        bgr = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UserError(f"{image_path}: cannot read the image")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if rgb.shape[:2] != (camera.height, camera.width):
            raise UserError(f"{image_path}: image is {rgb.shape[1]}x{rgb.shape[0]} but {calib} is {camera.width}x{camera.height}")
    else:
        rgb = np.full((camera.height, camera.width, 3), 60, np.uint8)
    info = describe(camera)
    print(f"camera {camera.name or '?'} from {calib}: {camera.width}x{camera.height}")
    print(f"  field of view: horizontal {info['fov_horizontal_deg']:.1f} deg, vertical {info['fov_vertical_deg']:.1f} deg, "
          f"diagonal {info['fov_diagonal_deg']:.1f} deg (corner at {info['theta_image_deg']:.1f} deg)")  # fmt: skip
    print(f"  image circle: theta = 90 deg at radius {info['image_circle_90deg_radius_px']:.1f} px; "
          f"image corners at {info['image_corner_radius_px']:.1f} px; rho monotonic up to "
          f"{info['theta_max_deg']:.1f} deg ({info['model_circle_radius_px']:.1f} px)")  # fmt: skip
    print(f"  {100 * info['fraction_pixels_beyond_90deg']:.1f}% of the pixels see beyond 90 deg")
    try:
        save_png(args.out, draw_theta_isolines(rgb, camera, args.step))
    except OSError as e:  # the checks above cannot foresee everything (disk full, a race)
        raise UserError(f"--out {args.out}: cannot write ({e.strerror or e})") from None
    print(f"  wrote {args.out}")
    return 0
