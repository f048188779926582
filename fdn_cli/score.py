"""``fdn score``: the command line of fdn.evaluation.score (predictions of any model against exact ground truth).

``fdn score --data DIR --predictions DIR [--split test] [--kind distance|depth] [--crop auto|none|x0,y0,w,h]
[--out DIR] [--allow-missing] [--allow-suite-mismatch]``: prints the table (and every
problem, one line each); writes ``score.json`` and ``score.md`` with ``--out``. Exit 1
when a frame was not scored (unless ``--allow-missing``), 2 for bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from fdn.checkpoint import check_output_dir
from fdn.errors import UserError
from fdn.evaluation.metrics import check_caps
from fdn.evaluation.score import score, score_markdown

__all__ = ["main"]


def main(argv: Sequence[str] | None = None, prog: str = "fdn score") -> int:
    """``fdn score``: score a folder of predictions (one .npy in metres or 16-bit .png in mm per frame)."""
    parser = argparse.ArgumentParser(prog=prog, description="Score predictions of any model against the exact ground "
                                     "truth of a dataset or frozen suite (fdn synth suite).")  # fmt: skip
    parser.add_argument("--data", required=True, help="dataset (manifest.json) or sequence folder: the ground truth")
    parser.add_argument("--predictions", required=True,
                        help="folder: <sequence>/<frame>.npy|png or <sequence>_<frame>.npy|png (metres; png: mm)")
    parser.add_argument("--split", default="test", help="split of the manifest (default: test)")
    parser.add_argument("--kind", choices=("distance", "depth"), default="distance",
                        help="what the predictions are: Euclidean distance (default) or z-depth")
    parser.add_argument("--crop", default="auto",
                        help="scored region: auto (the suite's crop, else the whole frame), none, or x0,y0,w,h")
    parser.add_argument("--caps", type=float, nargs="+", default=[80.0, 40.0, 30.0], help="distance caps in metres")
    parser.add_argument("--out", default=None, help="write score.json and score.md here")
    parser.add_argument("--allow-missing", action="store_true", help="exit 0 on a partial score (it is still marked)")
    parser.add_argument("--allow-suite-mismatch", action="store_true",
                        help="score a suite whose ground truth differs from suite.json (flagged in the result)")
    parser.add_argument("--no-baselines", action="store_true", help="skip the image-blind baselines")
    args = parser.parse_args(list(argv) if argv is not None else None)
    try:  # before any work: a NaN cap or one below the minimum distance scores no pixel
        check_caps(args.caps)
    except ValueError as err:
        parser.error(f"--caps {err}")
    if args.out is not None:
        check_output_dir(args.out)
    try:
        result = score(args.data, args.predictions, args.split, args.kind, args.crop, tuple(args.caps), allow_missing=True,
                       allow_suite_mismatch=args.allow_suite_mismatch, baselines=not args.no_baselines,
                       out_dir=args.out)  # fmt: skip
    except UserError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    print(score_markdown(result))
    if args.out is not None:
        print(f"{prog}: wrote {Path(args.out) / 'score.json'}")
    if not result["complete"] and not args.allow_missing:
        print(f"{prog}: scored {result['frames']} of {result['expected_frames']} frames; pass --allow-missing to "
              "accept a partial score", file=sys.stderr)  # fmt: skip
        return 1
    return 0
