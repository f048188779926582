"""``fdn eval``: the command line of fdn.evaluation.

``fdn eval --checkpoint CKPT --data DIR [--split test] [--out DIR] ...`` evaluates on a
dataset, a sequence folder or a KITTI drive (fdn.evaluation.evaluate); a rendered
WoodScape release root goes to fdn.evaluation.release (per camera); ``--kitti-split
eigen|eigen_benchmark`` to fdn.evaluation.kitti_eigen, which has options of its own
(``--split-file``, ``--benchmark``, ``--max-images``).
"""

from __future__ import annotations

import argparse
import sys
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Sequence

from fdn.atomic import atomic_write_text, write_json
from fdn.checkpoint import check_output_dir
from fdn.errors import UserError
from fdn.evaluation.evaluate import evaluate
from fdn.evaluation.kitti_eigen import evaluate_checkpoint
from fdn.evaluation.metrics import check_caps
from fdn.evaluation.release import evaluate_release
from fdn.evaluation.report import kitti_markdown, metrics_markdown
from fdn.nn.precision import PRECISIONS
from fdn.output_lock import OutputLock, check_owned_folder, lock_name
from fdn.sources.registry import detect_layout
from fdn.sources.kitti_eigen import KITTI_SPLITS
from fdn.training.run_dir import RUN_ENTRIES

__all__ = ["EVAL_OUTPUTS", "kitti_main", "main"]

#: What marks a folder as fdn eval's own besides its lock file (outputs from before the lock
#: existed), and a training run's entries: evaluating into the run's folder keeps the
#: metrics beside the checkpoint (fdn.training.run_dir.clear_run leaves them there).
EVAL_OUTPUTS: tuple[str, ...] = ("metrics.json", *RUN_ENTRIES)


def main(argv: Sequence[str] | None = None, prog: str = "fdn eval") -> int:
    """``fdn eval``: a dataset, sequence folder or KITTI drive; a rendered WoodScape release; a KITTI split."""
    argv = list(argv) if argv is not None else sys.argv[1:]
    if any(a.split("=")[0] == "--kitti-split" for a in argv):  # a KITTI test split as released: fdn/evaluation/kitti_eigen.py
        return kitti_main(argv, prog)
    parser = argparse.ArgumentParser(prog=prog, description="Evaluate a checkpoint against ground-truth distance (or depth, for a depth network).")
    parser.add_argument("--checkpoint", required=True,
                        help="checkpoint written by fdn train (.pt), or published (the shipped benchmark model)")
    parser.add_argument("--data", required=True, help="dataset folder with manifest.json, or one sequence folder")
    parser.add_argument("--split", default="test", help="split of the manifest (default: test)")
    parser.add_argument("--out", default="runs/eval", help="output folder (metrics.json, metrics.md, pictures/)")
    parser.add_argument("--overwrite", action="store_true",
                        help="write into a non-empty --out that fdn eval did not write (files of the same names are replaced)")
    parser.add_argument("--caps", type=float, nargs="+", default=[80.0, 40.0, 30.0], help="distance caps in metres")
    parser.add_argument("--compare-at", choices=("gt", "network"), default="gt",
                        help="gt: upsample the prediction to the ground truth (default); network: resample GT (nearest)")
    parser.add_argument("--median-scaling", action=argparse.BooleanOptionalAction, default=None,
                        help="per-image median scaling (pinhole/KITTI protocol; default: on for a depth network)")
    parser.add_argument("--eigen-crop", action=argparse.BooleanOptionalAction, default=None,
                        help="evaluate inside the Eigen crop (default: on for a depth network)")
    parser.add_argument("--pictures", type=int, default=8, help="number of frames drawn to pictures/")
    parser.add_argument("--save-predictions", action="store_true", help="write predictions/*.npy")
    parser.add_argument("--max-frames", type=int, default=0, help="evaluate an evenly spaced subset (0 = all)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda")
    parser.add_argument("--precision", choices=PRECISIONS, default="float32",
                        help="the network's precision (default float32; bfloat16 / auto: mixed, fdn.nn.precision)")
    parser.add_argument("--kitti-split", choices=("eigen", "eigen_benchmark"),
                        help="KITTI test split as released (--data RAW --split-file FILE [--benchmark DIR]); "
                             "see fdn/evaluation/kitti_eigen.py")  # fmt: skip
    args = parser.parse_args(argv)
    _check_options(parser, args)
    out = check_output_dir(args.out)  # before the evaluation, not after it
    check_owned_folder(out, "eval", EVAL_OUTPUTS, args.overwrite)  # before the lock: a refused folder gets no lock file
    with OutputLock(out, lock_name("eval"), "fdn eval"):  # one evaluation at a time writes into --out
        result = _evaluate(args)
    print(metrics_markdown(result))
    print(f"{prog}: wrote {Path(args.out) / 'metrics.json'}")
    return 0


def _evaluate(args: argparse.Namespace) -> dict[str, Any]:
    """The evaluation ``fdn eval`` asked for (a release, or a dataset / sequence / drive), into args.out."""
    # the layout from fdn.sources.registry; a folder of none goes to evaluate(), whose readers name what is missing
    if detect_layout(args.data, default="") == "woodscape-release":  # a rendered release (pairs): fdn/evaluation/release.py
        if args.precision != "float32":
            raise UserError(f"{args.data}: --precision {args.precision} is not supported for a WoodScape release "
                            "(its pairs are evaluated in float32)")
        result = evaluate_release(args.checkpoint, args.data, args.split, args.out, args.caps, args.device,
                                  args.max_frames)  # fmt: skip
    else:
        result = evaluate(args.checkpoint, args.data, args.split, args.out, args.caps, args.compare_at,
                          args.median_scaling, args.pictures, args.device, args.save_predictions, args.max_frames,
                          args.eigen_crop, precision=args.precision)  # fmt: skip
    return result


def _check_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Before any work: bad caps, a negative number of pictures or frames end in one usage line."""
    try:
        check_caps(args.caps)
    except ValueError as err:
        parser.error(f"--caps {err}")
    for option, value in (("--pictures", args.pictures), ("--max-frames", args.max_frames)):
        if value < 0:
            parser.error(f"{option} must be >= 0, got {value}")


def kitti_main(argv: Sequence[str] | None = None, prog: str = "fdn eval") -> int:
    """``fdn eval --kitti-split eigen|eigen_benchmark``: a KITTI test split as released (its own options)."""
    parser = argparse.ArgumentParser(prog=prog, description="Evaluate a checkpoint on a KITTI test split "
                                     "(eigen: Velodyne ground truth; eigen_benchmark: depth-benchmark maps).")  # fmt: skip
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--raw", "--data", dest="raw", required=True,
                        help="KITTI raw root (<date>/<date>_drive_<id>_sync/...)")
    parser.add_argument("--split", "--kitti-split", dest="split", required=True, choices=sorted(KITTI_SPLITS))
    parser.add_argument("--split-file", required=True, help="monodepth2's splits/<split>/test_files.txt")
    parser.add_argument("--benchmark", help="eigen_benchmark: the depth benchmark's data_depth_annotated root")
    parser.add_argument("--out", help="write metrics.json and metrics.md here")
    parser.add_argument("--overwrite", action="store_true",
                        help="write into a non-empty --out that fdn eval did not write")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--max-images", type=int, default=0, help="only the first N (0 = all)")
    args = parser.parse_args(list(argv) if argv is not None else None)
    if args.max_images < 0:
        parser.error(f"--max-images must be >= 0 (0 = all), got {args.max_images}")
    lock: OutputLock | nullcontext[None] = nullcontext()
    if args.out:  # owned and locked as in main()
        out = check_output_dir(args.out)
        check_owned_folder(out, "eval", EVAL_OUTPUTS, args.overwrite)
        lock = OutputLock(out, lock_name("eval"), "fdn eval")
    with lock:
        results = evaluate_checkpoint(args.checkpoint, args.raw, args.split, args.split_file, args.benchmark,
                                      args.device, args.max_images)  # fmt: skip
        text = kitti_markdown(results)
        if args.out:
            write_json(out / "metrics.json", results)
            atomic_write_text(out / "metrics.md", text)
    print(text)
    return 0
