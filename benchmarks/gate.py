"""The published model and the regression gate.

The published model is the DistanceNet of the recorded Abs Rel benchmark
(benchmarks/results/absrel.json), weights only, in half precision, with its
configuration: fdn/resources/weights/synthetic_cpu.pt (fdn.checkpoint.PUBLISHED).
``fdn eval --checkpoint published ...`` and ``fdn predict --checkpoint published ...``
use it without any training.

The gate: the published weights evaluated on a small fixed rendered set
(:data:`GATE_DATASET`: the benchmark's three held-out test scenes, their first
frames, at the benchmark's rendering settings) must reproduce the Abs Rel recorded
in benchmarks/results/published.json to 1e-3. Any drift in rendering, geometry,
preprocessing, the networks or the metrics moves it. ``make test`` runs it
(tests/test_gate.py).

    fdn publish benchmarks/work/runs/absrel_self/checkpoints/last.pt
        # write the published weights from a benchmark run (fdn_cli/publish.py; then commit them)
    python -m benchmarks.gate --record
        # at a clean commit: evaluate the published weights on the benchmark's test set
        # and on the gate set, write benchmarks/results/published.json
    python -m benchmarks.gate
        # check: the published weights on the gate set against published.json (exit 1 on drift)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from benchmarks.absrel import render, render_config_text
from benchmarks.common import RESULTS, commit, machine, write_json
from fdn.atomic import file_sha256
from fdn.checkpoint import PUBLISHED
from fdn.errors import UserError

RECORD = RESULTS / "published.json"
#: Abs Rel (and the other metrics) of the gate set must reproduce the record to this.
TOLERANCE = 1e-3

#: The benchmark's held-out test scenes (benchmarks/absrel.py DATASETS["full"]), 4 frames each.
GATE_DATASET = """# benchmarks/gate.py: the regression gate's fixed set (the benchmark's test scenes, 4 frames each)
name = "gate"
frames = 4
size = "320x240"
fps = 15
spp = 8
shading = "path"

[splits.test]
city = [101]
residential = [102]
suburban = [103]
"""
GATE_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")

#: The learning gate's set (tests/test_learning_gate.py, benchmarks/camera_models.py): three training scenes and a
#: held-out one (another seed), at the benchmark's rendering settings.
LEARNING_GATE_SET = """name = "learning_gate"
frames = 16
size = "320x240"
fps = 15
shading = "path"
spp = 8

[splits.train]
city = [1]
residential = [2]
suburban = [3]

[splits.test]
city = [101]
"""
#: Its training steps.
LEARNING_GATE_STEPS = 120


def render_gate(folder: Path) -> Path:
    """Render (or resume) the gate set into ``folder``; returns the dataset folder."""
    return render_config_text(GATE_DATASET, folder / "gate.toml", folder / "data")


def evaluate_weights(weights: Path, data: Path, split: str = "test", baselines: bool = False,
                     precision: str = "float32") -> dict[str, Any]:  # fmt: skip
    """Metrics of ``weights`` on ``split`` (caps 80 / 40 m, no median scaling, no pictures).

    ``baselines``: also the image-blind per-pixel prior's Abs Rel at 40 m ("prior_40_abs_rel");
    ``precision``: the network's (fdn.inference.DistancePredictor).
    """
    from fdn.evaluation.evaluate import evaluate

    result = evaluate(weights, data, split, out_dir=None, caps=(80.0, 40.0), pictures=0, device="cpu",
                      baselines=baselines, precision=precision)  # fmt: skip
    out = {"metrics": result["metrics"], "scale_ratio": result["scale_ratio"], "frames": result["frames"]}
    if baselines and result.get("baselines"):
        out["prior_40_abs_rel"] = result["baselines"]["prior"]["metrics"]["40"]["abs_rel"]
    return out


def drift(measured: dict[str, Any], recorded: dict[str, Any], tolerance: float = TOLERANCE) -> list[str]:
    """``cap key: recorded -> measured`` for every gate metric that moved by more than ``tolerance``."""
    out = []
    for cap, metrics in recorded["metrics"].items():
        for key in GATE_KEYS:
            a, b = metrics[key], measured["metrics"][cap][key]
            if abs(a - b) > tolerance:
                out.append(f"{cap} m {key}: recorded {a:.4f}, now {b:.4f}")
    if measured["frames"] != recorded["frames"]:
        out.append(f"frames: recorded {recorded['frames']}, now {measured['frames']}")
    return out


def check(work: Path) -> list[str]:
    """Render the gate set into ``work``, evaluate the published weights, compare with the record."""
    if not RECORD.is_file():
        raise UserError(f"{RECORD}: no record (python -m benchmarks.gate --record)")
    record = json.loads(RECORD.read_text())
    if record["weights_sha256"] != file_sha256(PUBLISHED):
        raise UserError(f"{PUBLISHED}: not the weights {RECORD.name} was recorded with (sha256 differs)")
    return drift(evaluate_weights(PUBLISHED, render_gate(work)), record["gate"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--publish", type=Path, metavar="CHECKPOINT", help=argparse.SUPPRESS)  # moved: fdn publish
    parser.add_argument("--record", action="store_true", help="evaluate the published weights, write published.json")
    parser.add_argument("--work", type=Path, default=Path(__file__).resolve().parent / "work" / "gate",
                        help="where the gate set is rendered (default benchmarks/work/gate)")
    args = parser.parse_args(argv)
    if args.publish:
        print(f"benchmarks.gate: --publish moved: `fdn publish {args.publish}` writes the published weights",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.record:
        gate = evaluate_weights(PUBLISHED, render_gate(args.work))
        test = evaluate_weights(PUBLISHED, render("full"), baselines=True)
        path = write_json(RECORD, {"commit": commit(), "machine": machine(), "weights": str(PUBLISHED),
                                   "weights_sha256": file_sha256(PUBLISHED), "tolerance": TOLERANCE,
                                   "gate_dataset": GATE_DATASET, "gate": gate, "benchmark_test": test})  # fmt: skip
        print(f"gate: Abs Rel {gate['metrics']['40']['abs_rel']:.4f} at 40 m on {gate['frames']} frames; "
              f"benchmark test set: {test['metrics']['40']['abs_rel']:.4f} on {test['frames']} frames; wrote {path}")
        return 0
    problems = check(args.work)
    if problems:
        print("gate: REGRESSED\n  " + "\n  ".join(problems))
        return 1
    print(f"gate: pass (the published weights reproduce {RECORD.name} to {TOLERANCE:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
