"""Abs Rel benchmark: train a preset for a fixed time budget on a fixed synthetic train
set, evaluate on held-out scenes (other seeds), record the Eigen metrics.

Run (the real one takes ~20 min of training plus rendering, cached and resumable):

    .venv/bin/python -m benchmarks.absrel [--budget 1200] [--preset cpu] [--ablation]
    .venv/bin/python -m benchmarks.absrel --budget 60 --tiny          # a quick check

The data are rendered once with synth.dataset into benchmarks/work/ (resumable;
a rerun reuses finished frames). Writes benchmarks/results/absrel.json
{"commit", "machine", "preset", "train_seconds", "train_frames", "test_frames",
"metrics": {"80": {...}, "40": {...}, "30": {...}}, "scale_ratio", ...} and prints a
Markdown table next to the paper's WoodScape rows. ``--ablation`` trains the same
preset once per ablation flag (backward sequence, super-resolution, CSDCL,
deformable convolutions switched off; each with ``--ablation-budget``) plus the
full configuration at that budget, and writes benchmarks/results/ablation.json.
``--tiny`` results go to *_tiny.json so the recorded benchmark is never overwritten.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, commit, machine, write_json
from fdn.atomic import atomic_write_text

WORK = Path(__file__).resolve().parent / "work"

#: The fixed synthetic sets: train scenes and held-out test scenes (other seeds).
DATASETS = {
    "full": """# benchmarks/absrel.py: fixed train set (6 scenes), validation scenes (3) and held-out test scenes (3, other seeds)
name = "absrel"
frames = 40
size = "320x240"
fps = 15
spp = 8
shading = "path"

[splits.train]
city = [1, 2]
residential = [1, 2]
suburban = [1, 2]

[splits.val]
city = [201]
residential = [202]
suburban = [203]

[splits.test]
city = [101]
residential = [102]
suburban = [103]
""",
    "tiny": """# benchmarks/absrel.py --tiny: a seconds-scale check of the whole pipeline
name = "absrel_tiny"
frames = 8
size = "128x96"
fps = 15
shading = "albedo"

[splits.train]
city = [1]

[splits.test]
city = [101]
""",
}

ABLATIONS = {
    "no_backward_sequence": ["loss.backward_sequence=false"],
    "no_super_resolution": ["model.upsample=nearest"],
    "no_csdcl": ["loss.csdcl=false"],
    "no_deformable": ["model.deformable=false"],
}

PAPER_TABLE_40 = {"abs_rel": 0.152, "sq_rel": 0.768, "rmse": 2.723, "rmse_log": 0.210, "a1": 0.812, "a2": 0.954, "a3": 0.974}
_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
_TITLES = ("Abs Rel", "Sq Rel", "RMSE", "RMSE log", "δ<1.25", "δ<1.25²", "δ<1.25³")


def render(kind: str) -> Path:
    """Render (or resume) the fixed dataset; returns its folder (with manifest.json)."""
    from synth.dataset import render_dataset

    WORK.mkdir(parents=True, exist_ok=True)
    config = WORK / f"dataset_{kind}.toml"
    if not config.exists() or config.read_text() != DATASETS[kind]:
        atomic_write_text(config, DATASETS[kind])
    out = WORK / f"data_{kind}"
    render_dataset(config, out, progress=sys.stderr.isatty())
    return out


def count_frames(dataset: Path, split: str) -> int:
    manifest = json.loads((dataset / "manifest.json").read_text())
    return sum(len(list((dataset / d / "rgb").glob("*.png"))) for d in manifest["splits"].get(split, []))


def train_and_evaluate(name: str, preset: str, dataset: Path, budget_s: float, overrides: list[str],
                       device: str) -> dict[str, Any]:  # fmt: skip
    """Train ``preset`` + overrides for ``budget_s`` seconds from scratch, evaluate on the test split."""
    from fdn.config import load_config
    from fdn.evaluate import evaluate
    from fdn.train import Trainer

    run_dir = WORK / "runs" / name
    if run_dir.exists():  # a benchmark run always starts from scratch
        import shutil

        shutil.rmtree(run_dir)
    cfg = load_config(preset, [f"data.dataset={dataset}", f"train.time_budget_s={budget_s}",
                               f"train.device={device}", "train.progress=false", *overrides])  # fmt: skip
    trainer = Trainer(cfg, run_dir)
    t0 = time.perf_counter()
    summary = trainer.train()
    wall = time.perf_counter() - t0
    result = evaluate(summary["checkpoint"], dataset, "test", run_dir / "eval", pictures=4, device=device)
    return {
        "overrides": overrides,
        "train_seconds": summary["elapsed_s"],
        "train_wall_seconds": wall,
        "steps": summary["step"],
        "epochs": summary["epoch"],
        "snippets": summary["snippets"],
        "final_loss": summary["final_loss"],
        "metrics": result["metrics"],
        "scale_ratio": result["scale_ratio"],
        "test_frames": result["frames"],
        "eval_dir": str(run_dir / "eval"),
    }


def table(rows: dict[str, dict[str, float] | None], cap: str = "40") -> str:
    lines = [f"| Run (cap {cap} m) | " + " | ".join(_TITLES) + " |", "|---|" + "---|" * len(_TITLES)]
    for name, m in rows.items():
        cells = ["–"] * len(_KEYS) if m is None else [f"{m[k]:.3f}" for k in _KEYS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--budget", type=float, default=1200.0, help="training seconds (default 20 min)")
    parser.add_argument("--preset", default="cpu", help="training preset (default: cpu)")
    parser.add_argument("--tiny", action="store_true", help="tiny render and network size: a quick pipeline check")
    parser.add_argument("--ablation", action="store_true", help="also train once per ablation flag")
    parser.add_argument("--ablation-only", action="store_true", help="run the ablation without the main benchmark")
    parser.add_argument("--ablation-budget", type=float, default=None, help="seconds per ablation run (default budget/3)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--override", action="append", default=[], metavar="key=value",
                        help="extra config override for every run (repeatable)")
    args = parser.parse_args(argv)
    kind = "tiny" if args.tiny else "full"
    suffix = "_tiny" if args.tiny else ""
    dataset = render(kind)
    overrides = list(args.override)
    if args.tiny:
        overrides += ["data.width=128", "data.height=64", "train.batch_size=2"]
    info = {"commit": commit(), "machine": machine(), "preset": args.preset, "tiny": args.tiny,
            "dataset": DATASETS[kind], "train_frames": count_frames(dataset, "train"),
            "test_frames": count_frames(dataset, "test")}  # fmt: skip
    if not args.ablation_only:
        run = train_and_evaluate(f"absrel{suffix}", args.preset, dataset, args.budget, overrides, args.device)
        result = {**info, "budget_s": args.budget, **run, "paper_woodscape_40": PAPER_TABLE_40}
        write_json(RESULTS / f"absrel{suffix}.json", result)
        print(table({f"{args.preset} preset, {run['train_seconds']:.0f} s, {run['steps']} steps": run["metrics"].get("40"),
                     "Paper (WoodScape)": PAPER_TABLE_40}))  # fmt: skip
        print(f"\nscale check median(gt/pred) = {run['scale_ratio']:.3f}; wrote {RESULTS / f'absrel{suffix}.json'}")
    if args.ablation or args.ablation_only:
        # As the paper's ablation table: the full method (every component on,
        # deformable convolutions included, whatever the preset says), then each
        # component switched off, all with the same training budget.
        budget = args.ablation_budget or args.budget / 3
        full = overrides + ["model.deformable=true"]
        runs: dict[str, Any] = {"full": train_and_evaluate(f"ablation{suffix}_full", args.preset, dataset, budget,
                                                           full, args.device)}  # fmt: skip
        for name, flags in ABLATIONS.items():
            runs[name] = train_and_evaluate(f"ablation{suffix}_{name}", args.preset, dataset, budget,
                                            full + flags, args.device)  # fmt: skip
        write_json(RESULTS / f"ablation{suffix}.json", {**info, "budget_s": budget, "runs": runs})
        print()
        print(table({k: (v["metrics"].get("40") if "metrics" in v else None) for k, v in runs.items()}))
        print(f"wrote {RESULTS / f'ablation{suffix}.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
