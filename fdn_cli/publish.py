"""``fdn publish``: write the shipped weights (the published model) from a benchmark run.

``fdn publish CHECKPOINT [--record benchmarks/results/absrel.json] [--out PATH]``: the
checkpoint's DistanceNet, weights only, floating tensors in float16, with its
configuration and, under "published", the provenance read from the Abs Rel benchmark's
record (the record's path, its commit, the "self" run's steps and training seconds, the
dataset): fdn.checkpoint.publish_distance_net, written atomically. ``--out`` defaults to
the published model itself, fdn/resources/weights/synthetic_cpu.pt (fdn.checkpoint.PUBLISHED,
what ``--checkpoint published`` reads). Then commit the weights and re-record the
regression gate at that commit (``python -m benchmarks.gate --record``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Sequence

from fdn.checkpoint import PUBLISHED, publish_distance_net
from fdn.errors import UserError

__all__ = ["RECORD", "provenance", "main"]

#: The Abs Rel benchmark's record, from the root of a checkout (where the benchmarks run).
RECORD = Path("benchmarks") / "results" / "absrel.json"


def provenance(record: Path) -> dict[str, Any]:
    """What a published model stores of the benchmark record it comes from (plain types)."""
    try:
        data = json.loads(record.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"--record {record}: no such file (the Abs Rel benchmark's record, "
                        f"{RECORD.as_posix()} from the root of a checkout)") from None  # fmt: skip
    except (OSError, ValueError) as exc:
        raise UserError(f"--record {record}: cannot be read as JSON ({exc})") from exc
    try:
        run = data["runs"]["self"]
        return {"benchmark": record.as_posix(), "commit": data["commit"], "steps": run["steps"],
                "train_seconds": run["train_seconds"], "dataset": data["dataset"]}  # fmt: skip
    except (KeyError, TypeError) as exc:
        raise UserError(f"--record {record}: not an Abs Rel benchmark record (no {exc})") from exc


def main(argv: Sequence[str] | None = None, prog: str = "fdn publish") -> int:
    """``fdn publish``: the published weights from a run; prints what it wrote."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Write a run's DistanceNet as the published model: weights only, float16, with its "
                    "configuration and the benchmark record's provenance (run it from the root of a checkout).",
    )
    parser.add_argument("checkpoint", type=Path, metavar="CHECKPOINT",
                        help="the benchmark run's checkpoint (benchmarks/work/runs/absrel_self/checkpoints/last.pt)")
    parser.add_argument("--record", type=Path, default=RECORD,
                        help=f"the Abs Rel benchmark's record it comes from (default {RECORD.as_posix()})")
    parser.add_argument("--out", type=Path, default=None,
                        help="file to write (default: the shipped model, fdn/resources/weights/synthetic_cpu.pt)")
    args = parser.parse_args(list(argv) if argv is not None else None)
    out = args.out if args.out is not None else PUBLISHED
    publish_distance_net(args.checkpoint, out, provenance(args.record))
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB) from {args.checkpoint}")
    return 0
