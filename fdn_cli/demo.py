"""``fdn demo``: the main job on the built-in default, end to end on a CPU.

1. camera    the real WoodScape front calibration: field of view, isolines picture;
2. render    a small synthetic set (synth/configs/demo.toml): three training scenes
             (city, residential, suburban) and a held-out test scene (another seed);
3. train     FisheyeDistanceNet, self-supervised and scale-aware, for a few minutes;
4. evaluate  against the rendered ground truth (caps 80/40/30 m, no median scaling);
5. report    report.md with the metrics table beside the paper's and the image-blind
             baselines (fdn.evaluation.baselines), the published benchmark model (fdn.checkpoint.PUBLISHED)
             evaluated on the same frames, which rows beat the per-pixel prior, the
             learning curve (ground-truth validation while training) and the pictures.

Every stage resumes: a second run reuses the rendered frames and continues training
from the checkpoint until the time budget is spent.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2

import synth
from fdn.atomic import atomic_write_text, write_json
from fdn.checkpoint import PUBLISHED, load_checkpoint
from fdn.config import load_config
from fdn.errors import UserError
from fdn.evaluation.baselines import BASELINE_NAMES
from fdn.evaluation.evaluate import evaluate
from fdn.evaluation.report import PAPER_WOODSCAPE, comparison_markdown, metrics_markdown
from fdn.geometry.camera import FisheyeCamera
from fdn.geometry.camera_info import describe
from fdn.paths import default_calibration, default_image
from fdn.training.train import Trainer
from fdn.viz import draw_theta_isolines, save_png
from synth.dataset import render_dataset

DEMO_DATASET = Path(synth.__file__).resolve().parent / "configs" / "demo.toml"


def _stage(number: int, title: str) -> float:
    print(f"\n[demo {number}/5] {title}", flush=True)
    return time.monotonic()


def _done(t0: float) -> None:
    print(f"           done in {time.monotonic() - t0:.0f} s", flush=True)


def run_demo(
    out_dir: Path,
    train_minutes: float = 6.0,
    dataset_config: Path = DEMO_DATASET,
    preset: str = "cpu",
    overrides: tuple[str, ...] = (),
    progress: bool = True,
) -> dict:
    """Run the five stages into ``out_dir``; returns the evaluation results."""

    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()

    t0 = _stage(1, "camera: the real WoodScape front calibration")
    calib = default_calibration()
    camera = FisheyeCamera.from_woodscape(calib)
    info = describe(camera)
    print(f"           {calib}: {camera.width}x{camera.height}, field of view "
          f"{info['fov_horizontal_deg']:.1f} x {info['fov_vertical_deg']:.1f} deg, "
          f"theta = 90 deg at {info['image_circle_90deg_radius_px']:.0f} px")  # fmt: skip
    rgb = cv2.cvtColor(cv2.imread(str(default_image())), cv2.COLOR_BGR2RGB)
    save_png(out_dir / "camera_isolines.png", draw_theta_isolines(rgb, camera, 15.0))
    _done(t0)

    t0 = _stage(2, f"render: synthetic fisheye sequences ({dataset_config.name})")
    data_dir = out_dir / "data"
    render_dataset(dataset_config, data_dir, progress=progress)
    _done(t0)

    t0 = _stage(3, f"train: '{preset}' preset for {train_minutes:g} minutes of CPU time")
    # the learning curve is drawn on the held-out scene when the set has no val split
    manifest = json.loads((data_dir / "manifest.json").read_text())
    val = [] if "val" in manifest.get("splits", {}) else ["data.val_split=test"]
    cfg = load_config(
        preset,
        [f"data.dataset={data_dir}", f"train.time_budget_s={60.0 * train_minutes}", "train.epochs=0", *val,
         *overrides],
    )  # fmt: skip
    cfg.train.progress = progress
    run_dir = out_dir / "train"
    resume = (run_dir / "checkpoints" / "last.pt").is_file()
    if resume:
        print(f"           resuming from {run_dir / 'checkpoints' / 'last.pt'}")
    summary = Trainer(cfg, run_dir, resume=resume).train()
    loss = summary["final_loss"]
    # a resumed run whose budget was already spent takes no step now: it has no loss of this call to show
    last = f"final loss {loss:.4f}" if math.isfinite(loss) else "no step left to take"
    print(f"           {summary['step']} steps over {summary['snippets']} snippets, {last} ({summary['reason']})")
    _done(t0)

    t0 = _stage(4, "evaluate: the held-out scene against exact rendered distance")
    eval_dir = out_dir / "eval"
    results = evaluate(summary["checkpoint"], data_dir, split="test", out_dir=eval_dir, pictures=4)
    table = metrics_markdown(results, curve=False)  # the report links the curve itself, from its own folder
    print(table)
    # the published benchmark model (fdn.checkpoint.PUBLISHED) on the same frames: what longer training gives
    published = (evaluate(PUBLISHED, data_dir, split="test", out_dir=eval_dir / "published", pictures=2,
                          baselines=False) if PUBLISHED.is_file() else None)  # fmt: skip
    comparison = _comparison(results, summary, published)
    print(comparison)
    _done(t0)

    t0 = _stage(5, "report")
    pictures = sorted((eval_dir / "pictures").glob("*.png")) if (eval_dir / "pictures").is_dir() else []
    lines = [
        "# fdn demo report",
        "",
        f"Camera: {calib} ({camera.width}x{camera.height}), horizontal field of view "
        f"{info['fov_horizontal_deg']:.1f} deg.",
        f"Data: {data_dir} rendered from {dataset_config} (Mitsuba 3, exact distance).",
        f"Training: preset '{preset}', {summary['step']} steps, {summary['elapsed_s']:.0f} s, "
        f"{summary['snippets']} snippets; checkpoint {summary['checkpoint']}.",
        "",
        "## Distance metrics on the held-out scene (no median scaling)",
        "",
        table,
        "",
        "## At 40 m beside the image-blind baselines and the published model",
        "",
        comparison,
        "",
        _prior_sentence(results, published),
        "",
        "A few minutes on a CPU is far from the paper's 25 epochs on 39k frames. The published",
        "model (fdn/resources/weights, trained for the Abs Rel benchmark: benchmarks/results/absrel.json)",
        "is evaluated on the same frames without any training, to show what a longer run reaches.",
        "",
    ]
    if results.get("curve_png"):
        lines += ["## Learning curve (ground-truth validation while training; the loss never reads it)", "",
                  f"![learning curve]({(eval_dir / results['curve_png']).relative_to(out_dir)})", ""]  # fmt: skip
    lines += ["## Pictures", ""]
    if (out_dir / "camera_isolines.png").is_file():
        lines.append("![incidence-angle isolines every 15 degrees](camera_isolines.png)")
    lines += [f"![{p.stem}]({p.relative_to(out_dir)})" for p in pictures]
    report = out_dir / "report.md"
    atomic_write_text(report, "\n".join(lines) + "\n")
    print(f"           wrote {report}")
    _done(t0)
    print(f"\n[demo] finished in {(time.monotonic() - started) / 60:.1f} minutes: {report}")
    return results


def _comparison(results: dict, summary: dict, published: dict | None) -> str:
    """One table at 40 m: this run, the published model, the image-blind baselines, the paper."""
    rows: dict = {f"this demo run ({summary['step']} steps)": results["metrics"].get("40")}
    extra = {next(iter(rows)): {"median(gt/pred)": _scale(results)}}
    if published is not None:
        state = load_checkpoint(PUBLISHED)
        name = f"published model ({state.get('step', 0)} steps)"
        rows[name] = published["metrics"].get("40")
        extra[name] = {"median(gt/pred)": _scale(published)}
    for key, title in BASELINE_NAMES.items():
        if results.get("baselines"):
            rows[title] = results["baselines"][key]["metrics"]["40"]
            extra[title] = {"median(gt/pred)": f"{results['baselines'][key]['scale']['40']:.3f}"}
    rows["Paper (WoodScape, 25 epochs of 39k frames)"] = PAPER_WOODSCAPE["40"]
    reference = BASELINE_NAMES["prior"] if results.get("baselines") else None
    return comparison_markdown(rows, reference=reference, extra=extra)


def _scale(results: dict) -> str:
    return "–" if results.get("scale_ratio") is None else f"{results['scale_ratio']:.3f}"


def _prior_sentence(results: dict, published: dict | None = None) -> str:
    """Which rows of the table beat the image-blind per-pixel prior at 40 m (Abs Rel)."""
    base = results.get("baselines")
    ours = (results.get("metrics") or {}).get("40")
    if not base or not ours or not base["prior"]["metrics"].get("40"):
        return "No image-blind baseline: the set has no training split with ground truth to fit it on."
    prior = base["prior"]["metrics"]["40"]["abs_rel"]
    const = base["constant"]["metrics"]["40"]["abs_rel"]
    candidates = [("this demo run", ours["abs_rel"])]
    if published is not None and published["metrics"].get("40"):
        candidates.append(("the published model", published["metrics"]["40"]["abs_rel"]))
    candidates += [("the constant training median", const), ("the paper (WoodScape)", PAPER_WOODSCAPE["40"]["abs_rel"])]
    beat = [name for name, v in candidates if v < prior]
    return (f"At 40 m the image-blind per-pixel prior scores Abs Rel {prior:.3f}; rows that beat it: "
            f"{', '.join(beat) if beat else 'none'}. A model that does not beat it has not yet learnt to read "
            "distance from the image.")


def main(argv: list[str], prog: str = "fdn demo") -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    parser.add_argument("--train-minutes", type=float, default=6.0, help="training time budget (default 6)")
    parser.add_argument("--dataset-config", type=Path, default=DEMO_DATASET, help="synthetic dataset config (TOML)")
    parser.add_argument("--preset", default="cpu", help="training preset or config file (default cpu)")
    parser.add_argument("overrides", nargs="*", help="training config overrides, key=value")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    if args.train_minutes <= 0:
        raise UserError("--train-minutes must be positive")
    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"{args.out}: exists and is not a folder")
    results = run_demo(args.out, args.train_minutes, args.dataset_config, args.preset, tuple(args.overrides),
                       progress=not args.no_progress)  # fmt: skip
    write_json(args.out / "summary.json", {"metrics": results.get("metrics", {})})
    return 0
