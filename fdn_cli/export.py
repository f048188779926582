"""``fdn export``: the command line of fdn.onnx_export.

``fdn export --checkpoint CKPT --out model.onnx [--size WxH] [--static-batch] [--no-verify]
[--tolerance T]``: the distance network with its head as ONNX, a JSON sidecar beside it.
"""

from __future__ import annotations

import argparse
from typing import Sequence

from fdn.errors import UserError
from fdn.onnx_export import TOLERANCE, check_export_target, export_checkpoint, export_lock, parse_size, sidecar_path

__all__ = ["main"]


def main(argv: Sequence[str] | None = None, prog: str = "fdn export") -> int:
    """``fdn export``: model.onnx and its sidecar; prints the graph's input, output and the check."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Export a checkpoint's DistanceNet (with its distance head, full resolution) to ONNX, "
                    "with a JSON sidecar (<out>.json) describing input, preprocessing and output.",
    )
    parser.add_argument("--checkpoint", required=True,
                        help="checkpoint written by fdn train (.pt), or published (the shipped benchmark model)")
    parser.add_argument("--out", required=True, help="ONNX file to write, e.g. model.onnx")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out (or its sidecar) that fdn export did not write")
    parser.add_argument("--size", default=None,
                        help="input WIDTHxHEIGHT, multiples of 32 (default: the checkpoint's network size)")
    parser.add_argument("--static-batch", action="store_true", help="fix the batch size to 1 (default: dynamic)")
    parser.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-torch check")
    parser.add_argument("--tolerance", type=float, default=TOLERANCE,
                        help=f"largest accepted relative error onnxruntime vs torch (default {TOLERANCE:g})")
    args = parser.parse_args(list(argv) if argv is not None else None)
    size = parse_size(args.size) if args.size is not None else None
    if not args.tolerance > 0:
        raise UserError(f"--tolerance must be > 0, got {args.tolerance}")
    out = check_export_target(args.out, args.overwrite)  # before the lock: a refused file gets no lock beside it
    with export_lock(out):  # one export at a time writes this model and its sidecar
        sidecar = export_checkpoint(args.checkpoint, out, size, verify=not args.no_verify,
                                    dynamic_batch=not args.static_batch, tolerance=args.tolerance)
    inp, outp = sidecar["input"], sidecar["output"]
    print(f"{args.out}: {inp['name']} [{', '.join(map(str, inp['shape']))}] RGB in [0, 1] -> {outp['name']} "
          f"[{', '.join(map(str, outp['shape']))}] metres in [{outp['min']:g}, {outp['max']:g}], "
          f"opset {sidecar['onnx']['opset']}")
    check = sidecar["verification"]
    if check and "max_relative_error" in check:
        print(f"onnxruntime {check['onnxruntime']} vs torch: max relative error {check['max_relative_error']:.2e}")
    elif check:
        print(f"not verified: {check['skipped']}")
    print(f"{sidecar_path(args.out)}: sidecar")
    return 0
