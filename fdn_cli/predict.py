"""``fdn predict``: the command line of fdn.inference.

``fdn predict --checkpoint CKPT --calib FILE --input IMAGE|FOLDER|VIDEO --out DIR``: per
input frame ``<name>.npy`` (float32 metres at the input size) and ``<name>.png``, with
``--panel`` also ``<name>_panel.png`` (fdn.inference's docstring has the details).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

from fdn import viz
from fdn.atomic import write_npy
from fdn.checkpoint import check_output_dir
from fdn.errors import UserError
from fdn.inference import Predictor, iter_inputs
from fdn.nn.precision import PRECISIONS, resolve_precision
from fdn.output_lock import OutputLock, check_owned_folder, lock_name
from fdn.sources.calibration import load_camera

__all__ = ["main"]


def main(argv: Sequence[str] | None = None, prog: str = "fdn predict") -> int:
    """``fdn predict``: distance maps (.npy, .png, panels) for every frame of the input."""
    parser = argparse.ArgumentParser(prog=prog, description="Distance maps from a checkpoint for images, folders or videos.")
    parser.add_argument("--checkpoint", required=True,
                        help="checkpoint written by fdn train (.pt), or published (the shipped benchmark model)")
    parser.add_argument("--calib", required=True, help="WoodScape calibration JSON of the input camera")
    parser.add_argument("--input", required=True, help="an image, a folder of images or a video")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--overwrite", action="store_true",
                        help="write into a non-empty --out that fdn predict did not write (files of the same names are replaced)")
    parser.add_argument("--crop", default="auto", help="auto (the checkpoint's data.crop), none, or x0,y0,w,h")
    parser.add_argument("--every", type=int, default=1, help="use every k-th frame/image")
    parser.add_argument("--max-frames", type=int, default=0, help="stop after this many frames (0 = all)")
    parser.add_argument("--max-distance", type=float, default=40.0, help="colour map range in metres")
    parser.add_argument("--panel", action="store_true", help="also write input | distance panels")
    parser.add_argument("--no-png", action="store_true", help="only the .npy distance maps")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda")
    parser.add_argument("--precision", choices=PRECISIONS, default="float32",
                        help="the network's precision (default float32; bfloat16 / auto: mixed, fdn.nn.precision)")
    args = parser.parse_args(list(argv) if argv is not None else None)
    if args.every < 1:
        raise UserError(f"--every must be >= 1, got {args.every}")
    if args.max_frames < 0:
        raise UserError(f"--max-frames must be >= 0 (0 = all), got {args.max_frames}")
    out = check_output_dir(args.out)  # before loading anything
    check_owned_folder(out, "predict", overwrite=args.overwrite)  # before the lock: a refused folder gets no lock file
    with OutputLock(out, lock_name("predict"), "fdn predict"):  # one prediction at a time writes into --out
        return _predict(args, out, prog)


def _predict(args: argparse.Namespace, out: Path, prog: str) -> int:
    """Every frame of ``args.input`` into ``out`` (owned and locked by :func:`main`)."""
    camera = load_camera(args.calib)
    predictor = Predictor(args.checkpoint, camera, crop=args.crop, device=args.device, precision=args.precision)
    try:
        resolve_precision(args.precision, predictor.device)
    except ValueError as err:  # float16 on a CPU: one line naming the value
        raise UserError(f"--precision: {str(err).split(': ', 1)[-1]}") from None
    count = 0
    for name, rgb in iter_inputs(args.input, args.every, args.max_frames):
        distance = predictor.predict(rgb, where=f"{args.input} ({name})")
        write_npy(out / f"{name}.npy", distance)
        if not args.no_png:
            colour = viz.colorize_distance(distance, args.max_distance, 0.5)
            viz.save_png(out / f"{name}.png", colour)
            if args.panel:
                # the picture for people carries the colour bar in metres; name.png stays pixel-aligned
                panel = viz.side_by_side([rgb, colour], ["input", "distance"])
                viz.save_png(out / f"{name}_panel.png", viz.with_colorbar(panel, 0.5, args.max_distance))
        count += 1
    c = predictor.crop
    print(f"{prog}: {count} distance map(s) in {out} (crop {c.x0},{c.y0},{c.width}x{c.height} -> "
          f"{predictor.cfg.data.width}x{predictor.cfg.data.height} network input)")  # fmt: skip
    return 0
