"""Abs Rel benchmark: train a preset for a fixed time budget on a fixed synthetic train
set, evaluate on held-out scenes (other seeds), record the Eigen metrics.

Run (the real one takes ~20 min of training plus rendering, cached and resumable):

    .venv/bin/python -m benchmarks.absrel [--budget 1200] [--preset cpu] [--ablation]
    .venv/bin/python -m benchmarks.absrel --budget 60 --tiny          # a quick check
    .venv/bin/python -m benchmarks.absrel --check       # re-train the record's steps: pass or regress
    .venv/bin/python -m benchmarks.absrel --ladder --pose-ablation --steps 150 \
        --override data.width=128 --override data.height=64              # the oracle ladder

The data are rendered once with synth.dataset into benchmarks/work/ (resumable;
a rerun reuses finished frames). Writes benchmarks/results/absrel.json
{"commit", "machine", "preset", "train_seconds", "train_frames", "test_frames",
"metrics": {"80": {...}, "40": {...}, "30": {...}}, "scale_ratio", ...} and prints a
Markdown table next to the paper's WoodScape rows. ``--ablation`` trains the same
preset once per ablation flag (backward sequence, super-resolution, CSDCL,
deformable convolutions switched off; each with ``--ablation-budget``) plus the
full configuration at that budget, once per seed of ``--ablation-seeds`` (default
0,1), and writes benchmarks/results/ablation.json with the mean and spread over the
seeds; ``--summarise A.json B.json`` merges the records of seeds trained by separate
processes (e.g. one per core) into ablation<tag>.json.
``--tiny`` results go to *_tiny.json so the recorded benchmark is never overwritten.

``--ladder`` trains the oracle ladder with the same data, architecture and number
of optimiser steps (``--steps``): DistanceNet on ground-truth distance
(``train.supervision=gt_distance``), the self-supervised objective with
ground-truth poses (``gt_pose``) and the full method (``self``); ``--pose-ablation``
trains the method with PoseNet's temporal input order and its initial translation
along the travel switched off, each alone and both. Each run logs a learning curve
on the val split (``train.val_every``); the record (ladder.json, pose_ablation.json)
holds the test metrics, the curves, the image-blind baselines (fdn.evaluation.baselines) on
the test split and on the curve's val subset, and a table; ladder.png /
pose_ablation.png draw Abs Rel against steps and seconds with the baselines.

``--sweep NAME --variant LABEL:key=value,... [--variant ...]`` trains each variant
with the same data and budget and records them the same way (sweep_NAME.json and
.png). The main benchmark (no --ladder / --sweep) records absrel.json in that form
too: the preset's run ("self") with its curve, the baselines and the table.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, ROOT, commit, machine, t_interval, write_json
from fdn.atomic import atomic_write_text
from fdn.evaluation.bands import BAND_FAMILIES, band_label
from fdn.evaluation.report import PAPER_WOODSCAPE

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

[splits.val]
city = [201]

[splits.test]
city = [101]
""",
}

# The same scenes at twice the size: the cpu/paper crop (1024x512 of 1280x966, scaled) is then
# 512x256 native pixels, the paper's network input, instead of an enlarged 256x128 crop.
DATASETS["paper_size"] = (DATASETS["full"].replace('name = "absrel"', 'name = "absrel_paper_size"')
                          .replace('size = "320x240"', 'size = "640x480"')
                          .replace("# benchmarks/absrel.py: fixed", "# benchmarks/absrel.py --data paper_size: at 640x480, fixed"))  # fmt: skip

# More training scenes (issue 17's lever "the number and variety of training scenes"): 8 seeds
# of each preset instead of 2 (the full set's 6 among them), the same validation and test
# scenes and render settings, so a run on it differs from one on the full set only in its data.
DATASETS["scenes24"] = (DATASETS["full"].replace('name = "absrel"', 'name = "absrel_scenes24"')
                        .replace("# benchmarks/absrel.py: fixed train set (6 scenes)",
                                 "# benchmarks/absrel.py --data scenes24: 24 train scenes (the full set's 6 and 18 more)")
                        .replace("[splits.train]\ncity = [1, 2]\nresidential = [1, 2]\nsuburban = [1, 2]",
                                 "[splits.train]\n" + "".join(f"{p} = [1, 2, 3, 4, 5, 6, 7, 8]\n"
                                                              for p in ("city", "residential", "suburban")).rstrip()))  # fmt: skip

# Brighter renders (issue 17's lever "exposure and tone mapping of the renders": at the metered
# exposure ~40-50% of a city or residential frame's pixels are below 30/255, the façades' shadows
# where the photometric loss has little contrast): the full set's scenes, every split, one stop
# brighter (the linear radiance doubled before the same tone curve). The ground truth is identical,
# so a run on it differs from one on the full set only in its images.
DATASETS["exposure_1ev"] = (DATASETS["full"].replace('name = "absrel"', 'name = "absrel_exposure_1ev"')
                            .replace('shading = "path"\n', 'shading = "path"\nexposure_ev = 1.0\n')
                            .replace("# benchmarks/absrel.py: fixed train set (6 scenes)",
                                     "# benchmarks/absrel.py --data exposure_1ev: one stop brighter; fixed train set (6 scenes)"))  # fmt: skip

# Fresh test scenes (issue 17): seeds no benchmark or gate configuration trains, validates or
# tests on, rendered exactly as the "full" set; only scored (--fresh), their baselines fitted
# on the full set's training scenes.
DATASETS["fresh"] = (DATASETS["full"].split("[splits.train]")[0]  # the full set's render settings
                      .replace('name = "absrel"', 'name = "absrel_fresh"')
                      .replace("# benchmarks/absrel.py: fixed train set (6 scenes), validation scenes (3) and held-out test "
                               "scenes (3, other seeds)",
                               "# benchmarks/absrel.py --fresh: a second test split of unused seeds, rendered as the full set")
                      + """[splits.test]
city = [301, 304]
residential = [302, 305]
suburban = [303, 306]
""")  # fmt: skip

ABLATIONS = {
    "no_backward_sequence": ["loss.backward_sequence=false"],
    "no_super_resolution": ["model.upsample=nearest"],
    "no_csdcl": ["loss.csdcl=false"],
    "no_deformable": ["model.deformable=false"],
}



def render(kind: str) -> Path:
    """Render (or resume) the fixed dataset; returns its folder (with manifest.json)."""
    return render_config_text(DATASETS[kind], WORK / f"dataset_{kind}.toml", WORK / f"data_{kind}")


def render_config_text(text: str, config: Path, out: Path) -> Path:
    """Write the dataset config ``text`` to ``config`` (when it differs) and render (or resume) it into ``out``.

    A set that is already complete for this config (its manifest holds the same config and
    every frame verifies) is not touched: benchmarks started side by side on one set read it
    without taking the folders' render locks.
    """
    from synth.dataset import load_config as load_dataset_config
    from synth.dataset import render_dataset, verify_dataset

    config.parent.mkdir(parents=True, exist_ok=True)
    if not config.exists() or config.read_text() != text:
        atomic_write_text(config, text)
    manifest = out / "manifest.json"
    if manifest.is_file():
        wanted = json.loads(json.dumps(load_dataset_config(config)))
        if json.loads(manifest.read_text()).get("config") == wanted and verify_dataset(out, config).complete:
            return out
    render_dataset(config, out, progress=sys.stderr.isatty())
    return out


def count_frames(dataset: Path, split: str) -> int:
    manifest = json.loads((dataset / "manifest.json").read_text())
    return sum(len(list((dataset / d / "rgb").glob("*.png"))) for d in manifest["splits"].get(split, []))


def train_and_evaluate(name: str, preset: str, dataset: Path, budget_s: float, overrides: list[str],
                       device: str, steps: int = 0, drop_step: int | None = None) -> dict[str, Any]:  # fmt: skip
    """Train ``preset`` + overrides from scratch, evaluate on the test split.

    ``steps`` > 0: exactly that many optimiser steps (the learning rate drops for the
    last optim.final_fraction of them, or at ``drop_step``), whatever the time; else
    ``budget_s`` seconds.
    The run's learning curve (train.val_every, on the val split) comes back as "curve".
    """
    from fdn.config import load_config
    from fdn.evaluation.curve import load_curve
    from fdn.evaluation.evaluate import evaluate
    from fdn.training.train import Trainer

    run_dir = WORK / "runs" / name
    if run_dir.exists():  # a benchmark run always starts from scratch
        import shutil

        shutil.rmtree(run_dir)
    bound = ([f"train.max_steps={steps}", "train.time_budget_s=0", "train.epochs=1000000"] if steps > 0
             else [f"train.time_budget_s={budget_s}"])  # fmt: skip
    cfg = load_config(preset, [f"data.dataset={dataset}", *bound, f"train.device={device}", "train.progress=false",
                               *overrides])  # fmt: skip
    trainer = Trainer(cfg, run_dir)
    if steps > 0 and cfg.optim.final_fraction > 0:  # the step schedule of a fixed-step run
        trainer.schedule.drop_step = drop_step or int(round((1 - cfg.optim.final_fraction) * steps))
    t0 = time.perf_counter()
    summary = trainer.train()
    wall = time.perf_counter() - t0
    result = evaluate(summary["checkpoint"], dataset, "test", run_dir / "eval", pictures=4, device=device)
    curve = load_curve(summary["curve"])["points"] if summary.get("curve") else []
    return {
        "supervision": cfg.train.supervision,
        "pose_order": cfg.model.pose_order,
        "pose_init": cfg.model.pose_init,
        "network_size": [cfg.data.width, cfg.data.height],
        "batch_size": cfg.train.batch_size,
        "curve": curve,
        "overrides": overrides,
        "train_seconds": summary["elapsed_s"],
        "train_wall_seconds": wall,
        "steps": summary["step"],
        "lr_drop_step": trainer.schedule.drop_step,
        "epochs": summary["epoch"],
        "snippets": summary["snippets"],
        "final_loss": summary["final_loss"],
        "metrics": result["metrics"],
        "bands": result.get("bands"),  # distance / row / incidence-angle bands of the test split
        "scale_ratio": result["scale_ratio"],
        "test_frames": result["frames"],
        "eval_dir": str(run_dir / "eval"),
        "checkpoint": str(summary["checkpoint"]),
    }


#: The oracle ladder (train.supervision): from the ceiling down to the method.
LADDER = {
    "self": ["train.supervision=self"],  # the method first: a run cut short still records it
    "gt_distance": ["train.supervision=gt_distance"],
    "gt_pose": ["train.supervision=gt_pose"],
}
#: PoseNet's input order and initial translation, each alone and both (the last = the default).
POSE_ABLATION = {
    "neither": ["model.pose_order=target_first", "model.pose_init=random"],
    "order_only": ["model.pose_order=temporal", "model.pose_init=random"],
    "init_only": ["model.pose_order=target_first", "model.pose_init=travel"],
    "both": ["model.pose_order=temporal", "model.pose_init=travel"],
}


def baseline_rows(preset: str, dataset: Path, overrides: list[str], split: str, max_frames: int = 0) -> dict[str, Any]:
    """The image-blind baselines (fitted on the train split) scored on ``split`` (fdn.evaluation.baselines)."""
    from fdn.config import load_config
    from fdn.evaluation.baselines import evaluate_baselines

    cfg = load_config(preset, [f"data.dataset={dataset}", *overrides])
    return evaluate_baselines(cfg, dataset, split, max_frames=max_frames)


def draw_ladder(runs: dict[str, dict[str, Any]], lines: dict[str, float], out: Path, title: str) -> None:
    """Abs Rel (40 m, val subset) vs step and vs training seconds, baselines as horizontal lines."""
    from fdn import viz
    from fdn.evaluation.curve import series

    by_step = {k: series(v["curve"], "metrics.40.abs_rel") for k, v in runs.items() if v.get("curve")}
    by_time = {k: series(v["curve"], "metrics.40.abs_rel", x="elapsed_s") for k, v in runs.items() if v.get("curve")}
    top = viz.draw_curves(by_step, lines, xlabel="optimiser step", title=title)
    bottom = viz.draw_curves(by_time, lines, xlabel="training seconds")
    viz.save_png(out, viz.stack_rows([top, bottom]))


def run_set(kind: str, runs_spec: dict[str, list[str]], args: argparse.Namespace, dataset: Path,
            overrides: list[str], info: dict[str, Any], suffix: str,
            reuse: dict[str, Any] | None = None) -> dict[str, Any]:  # fmt: skip
    """Train and evaluate every entry of ``runs_spec`` with the same data and steps; record and draw them."""
    val_frames = 24
    common = overrides + [f"train.val_every={args.val_every}", f"train.val_every_s={args.val_every_s}",
                          f"train.val_frames={val_frames}"]
    runs: dict[str, Any] = {}
    pending = dict(runs_spec)
    for name, run in (reuse or {}).items():  # a run of another set with the same configuration
        runs[name] = run
        pending.pop(name, None)
    test_base = baseline_rows(args.preset, dataset, overrides, "test")
    val_base = baseline_rows(args.preset, dataset, overrides, "val", max_frames=val_frames)
    record = {**info, "kind": kind, "steps": args.steps, "budget_s": None if args.steps else args.budget,
              "val_every": args.val_every, "val_every_s": args.val_every_s, "val_frames": val_frames,
              "overrides": overrides,
              "baselines_test": test_base, "baselines_val": val_base, "runs": runs,
              "paper_woodscape_40": PAPER_WOODSCAPE["40"],
              "note": args.note}  # fmt: skip
    for name, flags in pending.items():
        runs[name] = train_and_evaluate(f"{kind}{suffix}_{name}", args.preset, dataset, args.budget,
                                        common + flags, args.device, steps=args.steps)  # fmt: skip
        write_json(RESULTS / f"{kind}{suffix}.json", record)  # after every run: a partial record survives a kill
        print(f"{kind}: {name}: Abs Rel {runs[name]['metrics']['40']['abs_rel']:.3f} at 40 m, "
              f"scale {runs[name]['scale_ratio']:.3f}, {runs[name]['steps']} steps", flush=True)
    from fdn.evaluation.baselines import BASELINE_NAMES
    from fdn.evaluation.report import comparison_markdown

    rows: dict[str, Any] = {name: r["metrics"]["40"] for name, r in runs.items()}
    extra = {name: {"steps": str(r["steps"]), "median(gt/pred)": f"{r['scale_ratio']:.3f}"} for name, r in runs.items()}
    for key, title in BASELINE_NAMES.items():
        rows[title] = test_base[key]["metrics"]["40"]
        extra[title] = {"median(gt/pred)": f"{test_base[key]['scale']['40']:.3f}"}
    rows["Paper (WoodScape, 25 epochs of 39k frames)"] = PAPER_WOODSCAPE["40"]
    text = comparison_markdown(rows, reference=BASELINE_NAMES["prior"], extra=extra)
    record["table_40"] = text
    written = write_json(RESULTS / f"{kind}{suffix}.json", record)
    lines = {BASELINE_NAMES[k]: val_base[k]["metrics"]["40"]["abs_rel"] for k in BASELINE_NAMES}
    # the picture beside the record actually written (a dirty tree's goes beside its .dirty.json)
    draw_ladder(runs, lines, written.with_suffix(".png"), f"{kind}: Abs Rel at 40 m on the val subset")
    print(text)
    return record


#: ``--check`` passes when Abs Rel at 40 m is at most this much above the record (bfloat16
#: on another CPU, thread counts and library versions move a re-trained network a little).
CHECK_TOLERANCE = 0.01


def check_against_record(args: argparse.Namespace, dataset: Path) -> int:
    """Re-train absrel.json's configuration for its recorded steps; print pass or regress (exit 1)."""
    path = RESULTS / "absrel.json"
    if not path.is_file():
        print(f"{path}: no record to check against (run python -m benchmarks.absrel at a commit first)")
        return 2
    record = json.loads(path.read_text())
    ref = record["runs"]["self"]
    # the recorded steps, not the recorded seconds: the result must not depend on this machine's speed
    run = train_and_evaluate("absrel_check", record["preset"], dataset, 0.0, list(ref["overrides"]), args.device,
                             steps=ref["steps"], drop_step=ref.get("lr_drop_step"))  # fmt: skip
    prior = record["baselines_test"]["prior"]["metrics"]["40"]["abs_rel"]
    now, then = run["metrics"]["40"], ref["metrics"]["40"]
    print(f"{'':24s} {'recorded':>10s} {'now':>10s}")
    for key in ("abs_rel", "rmse", "a1"):
        print(f"{key + ' (40 m)':24s} {then[key]:10.4f} {now[key]:10.4f}")
    print(f"{'median(gt/pred)':24s} {ref['scale_ratio']:10.4f} {run['scale_ratio']:10.4f}")
    problems = []
    if now["abs_rel"] > then["abs_rel"] + CHECK_TOLERANCE:
        problems.append(f"Abs Rel {now['abs_rel']:.4f} > recorded {then['abs_rel']:.4f} + {CHECK_TOLERANCE}")
    if now["abs_rel"] >= prior:
        problems.append(f"Abs Rel {now['abs_rel']:.4f} does not beat the image-blind prior ({prior:.4f})")
    print(f"absrel check ({ref['steps']} steps, record at {record['commit'][:10]}): "
          + ("REGRESSED: " + "; ".join(problems) if problems else "pass"))  # fmt: skip
    return 1 if problems else 0


def read_record(path: str | Path, option: str) -> dict[str, Any]:
    """A benchmark record named on the command line; one line naming the option and the file where it cannot be read."""
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise SystemExit(f"{option} {path}: no such record") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SystemExit(f"{option} {path}: not a readable JSON record ({exc})") from None
    if not isinstance(record, dict) or not isinstance(record.get("runs"), dict):
        raise SystemExit(f"{option} {path}: field 'runs' is missing: not a benchmarks.absrel record")
    return record


#: The band families of a run's "bands" (fdn.evaluation.bands) that the seed summary averages and tables, each
#: with what its table is by (the static families: the distance and angle bands of the static scene alone).
_BAND_TITLES = {"by_theta": "incidence angle", "by_distance": "ground-truth distance",
                "by_motion": "motion (the recorded motion mask)",
                "static_by_distance": "ground-truth distance on the static scene (the recorded motion mask's complement)",
                "static_by_theta": "incidence angle on the static scene"}  # fmt: skip
BAND_KINDS = {kind: BAND_FAMILIES[kind] for kind in _BAND_TITLES}  # family: the key of its span


def _config_and_seed(name: str) -> tuple[str, int]:
    config, _, seed = name.rpartition("_seed")
    return config, int(seed)


def _band_abs_rel(run: dict[str, Any], kind: str) -> list[float | None] | None:
    bands = (run.get("bands") or {}).get(kind)
    return None if bands is None else [b["abs_rel"] for b in bands]


def summarise_seeds(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per configuration (run name without its ``_seedN``): mean, spread and 95% t interval over the seeds.

    {"full": {"seeds": [0, 1], "abs_rel": [..], "abs_rel_mean", "abs_rel_std", "abs_rel_ci95",
    "a1_mean", ..., "bands": {"by_theta": {"ranges": [...], "abs_rel_mean": [...]}, ...}}, ...};
    std is the sample standard deviation (0 with one seed), ci95 the half-width of the
    Student t interval of the mean (None with one seed: JSON has no NaN). A band's mean is None where a seed's
    band is empty or a run has no bands (records before bands were recorded).
    """
    groups: dict[str, dict[str, Any]] = {}
    for record in records:
        for name, run in record["runs"].items():
            config, seed = _config_and_seed(name)
            g = groups.setdefault(config, {"seeds": [], "abs_rel": [], "a1": [], "rmse": [], "scale": [], "steps": [],
                                           "_bands": {k: [] for k in BAND_KINDS}, "_ranges": {}})  # fmt: skip
            g["seeds"].append(seed)
            m = run["metrics"]["40"]
            g["abs_rel"].append(m["abs_rel"]), g["a1"].append(m["a1"]), g["rmse"].append(m["rmse"])
            g["scale"].append(run["scale_ratio"]), g["steps"].append(run["steps"])
            for kind, span in BAND_KINDS.items():
                values = _band_abs_rel(run, kind)
                g["_bands"][kind].append(values)
                if values is not None:
                    g["_ranges"][kind] = [b[span] for b in run["bands"][kind]]
    out: dict[str, Any] = {}
    for config, g in groups.items():
        entry: dict[str, Any] = {k: v for k, v in g.items() if not k.startswith("_")}
        for key in ("abs_rel", "a1", "rmse", "scale", "steps"):
            entry[f"{key}_mean"], entry[f"{key}_ci95"] = _interval(g[key])
            entry[f"{key}_std"] = statistics.stdev(g[key]) if len(g[key]) > 1 else 0.0
        entry["bands"] = {}
        for kind, per_seed in g["_bands"].items():
            if not per_seed or any(b is None for b in per_seed):
                continue
            columns = list(zip(*per_seed))
            entry["bands"][kind] = {"ranges": g["_ranges"][kind],
                                    "abs_rel_mean": [None if any(v is None for v in col) else statistics.fmean(col)
                                                     for col in columns]}  # fmt: skip
        out[config] = entry
    return out


def _interval(values: list[float]) -> tuple[float, float | None]:
    """benchmarks.common.t_interval with None for the half-width of one value (a record stays valid JSON)."""
    mean, half = t_interval(values)
    return mean, None if math.isnan(half) else half


def _verdict(mean: float, half: float | None) -> str:
    """The 95% interval of a difference (variant minus reference, lower is better) read as a word."""
    if half is None:  # _interval's one value
        return "one seed"
    if mean + half < 0:
        return "better"
    if mean - half > 0:
        return "worse"
    return "within noise"


def compare_seeds(records: list[dict[str, Any]], reference: str) -> dict[str, Any]:
    """Each configuration against ``reference``, paired by seed: Abs Rel (40 m) differences.

    Per configuration {"seeds": the seeds both have, "delta_mean", "delta_ci95" (variant minus
    reference, the Student t interval of the paired differences), "verdict": "better" |
    "worse" | "within noise" | "one seed", "seeds_worse" (how many seeds' differences are
    positive: with two seeds the t quantile is 12.7, so a lever that is worse in both by
    different amounts is still "within noise"), and per band family the same per band}. Pairing by
    seed removes the seed's share of the spread (the data order and the initial weights are
    the same for both runs of a seed).
    """
    by_config: dict[str, dict[int, dict[str, Any]]] = {}
    for record in records:
        for name, run in record["runs"].items():
            config, seed = _config_and_seed(name)
            by_config.setdefault(config, {})[seed] = run
    if reference not in by_config:
        raise ValueError(f"reference configuration {reference!r} not among {sorted(by_config)}")
    ref = by_config[reference]
    out: dict[str, Any] = {}
    for config, runs in by_config.items():
        if config == reference:
            continue
        seeds = sorted(set(runs) & set(ref))
        if not seeds:
            continue
        deltas = [runs[s]["metrics"]["40"]["abs_rel"] - ref[s]["metrics"]["40"]["abs_rel"] for s in seeds]
        mean, half = _interval(deltas)
        entry: dict[str, Any] = {"seeds": seeds, "delta_mean": mean, "delta_ci95": half, "verdict": _verdict(mean, half),
                                 "seeds_worse": sum(d > 0 for d in deltas), "bands": {}}  # fmt: skip
        for kind in BAND_KINDS:
            pairs = [(_band_abs_rel(runs[s], kind), _band_abs_rel(ref[s], kind)) for s in seeds]
            if any(a is None or b is None for a, b in pairs):
                continue
            bands = []
            for i in range(len(pairs[0][0])):
                d = [a[i] - b[i] for a, b in pairs if a[i] is not None and b[i] is not None]
                if len(d) != len(pairs):
                    bands.append(None)
                    continue
                m, h = _interval(d)
                bands.append({"delta_mean": m, "delta_ci95": h, "verdict": _verdict(m, h)})
            entry["bands"][kind] = bands
        out[config] = entry
    return out


def summary_markdown(summary: dict[str, Any], baselines: dict[str, Any],
                     comparison: dict[str, Any] | None = None, reference: str = "") -> str:  # fmt: skip
    """The seeds table: mean ± sd over seeds at 40 m, the prior's row below; with ``comparison``
    (:func:`compare_seeds`) the paired difference to ``reference`` and its verdict, then the
    Abs Rel per incidence-angle band (mean over seeds) beside the prior's."""
    head = "| configuration | seeds | Abs Rel | d<1.25 | RMSE | median(gt/pred) | steps |"
    rule = "|---|---|---|---|---|---|---|"
    if comparison is not None:
        head += f" Δ Abs Rel vs {reference} (95% t) | verdict | seeds worse |"
        rule += "---|---|---|"
    lines = [head, rule]
    for config, e in summary.items():
        row = (f"| {config} | {len(e['seeds'])} | {e['abs_rel_mean']:.3f} ± {e['abs_rel_std']:.3f} | "
               f"{e['a1_mean']:.3f} ± {e['a1_std']:.3f} | {e['rmse_mean']:.2f} ± {e['rmse_std']:.2f} | "
               f"{e['scale_mean']:.3f} | {e['steps_mean']:.0f} |")  # fmt: skip
        if comparison is not None:
            c = comparison.get(config)
            half = "" if c is None or c["delta_ci95"] is None else f" ± {c['delta_ci95']:.3f}"
            row += (" (reference) | | |" if c is None else
                    f" {c['delta_mean']:+.3f}{half} | {c['verdict']} | "
                    f"{c.get('seeds_worse', '')}/{len(c['seeds'])} |")  # fmt: skip
        lines.append(row)
    prior = baselines["prior"]["metrics"]["40"]
    lines.append(f"| per-pixel prior (image-blind) | | {prior['abs_rel']:.3f} | {prior['a1']:.3f} | {prior['rmse']:.2f} | "
                 f"{baselines['prior']['scale']['40']:.3f} | |" + (" | | |" if comparison is not None else ""))  # fmt: skip
    for kind, what in _BAND_TITLES.items():
        prior_bands = (baselines["prior"].get("bands") or {}).get(kind)
        banded = {k: e["bands"][kind] for k, e in summary.items() if kind in e.get("bands", {})}
        if not prior_bands or not banded:
            continue
        labels = [band_label(kind, b[BAND_KINDS[kind]]) for b in prior_bands]
        lines += ["", f"Abs Rel (40 m) by {what}, mean over seeds; * = beats the prior in that band", "",
                  "| configuration | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]  # fmt: skip
        for config, b in banded.items():
            cells = ["–" if v is None else f"{v:.3f}" + ("*" if p["abs_rel"] is not None and v < p["abs_rel"] else "")
                     for v, p in zip(b["abs_rel_mean"], prior_bands)]  # fmt: skip
            lines.append(f"| {config} | " + " | ".join(cells) + " |")
        lines.append("| per-pixel prior (image-blind) | "
                     + " | ".join("–" if p["abs_rel"] is None else f"{p['abs_rel']:.3f}" for p in prior_bands) + " |")
    return "\n".join(lines)


def breakdown_command(suffix: str, dataset: Path) -> int:
    """Where the recorded model's error is, beside the prior's: absrel<suffix>_breakdown.json.

    Abs Rel and d<1.25 pooled per ground-truth distance band, per image band (top, middle,
    bottom third), per incidence-angle band and for the static scene and the moving objects
    (the renders' motion masks) on the test split at 40 m (fdn.evaluation.bands.error_breakdown),
    for the recorded run's checkpoint (or, where this machine has not trained it, the published
    model when it was published from that record) and for the image-blind per-pixel prior.
    """
    from fdn.checkpoint import PUBLISHED, load_checkpoint, load_distance_net
    from fdn.config import load_config
    from fdn.evaluation.baselines import fit_baselines
    from fdn.evaluation.validation import HeldOutFrames

    record = json.loads((RESULTS / f"absrel{suffix}.json").read_text())
    run = record["runs"]["self"]
    cfg = load_config(record["preset"], [f"data.dataset={dataset}", *run["overrides"]])
    frames = HeldOutFrames(cfg, dataset, split="test")
    checkpoint = WORK / "runs" / f"absrel{suffix}_self" / "checkpoints" / "last.pt"
    if not checkpoint.is_file():
        provenance = load_checkpoint(PUBLISHED).get("published") or {}
        if provenance.get("benchmark") != f"benchmarks/results/absrel{suffix}.json" or provenance.get("commit") != record["commit"]:
            raise SystemExit(f"{checkpoint}: not found, and the published model was not published from "
                            f"absrel{suffix}.json at {record['commit'][:7]}: run `python -m benchmarks.absrel{' --tag ' + suffix if suffix else ''}` first")  # fmt: skip
        checkpoint = PUBLISHED
    net, _, _ = load_distance_net(checkpoint)
    out = {"commit": commit(), "machine": machine(), "record": f"absrel{suffix}.json", "record_commit": record["commit"],
           "checkpoint": "published" if checkpoint == PUBLISHED else str(checkpoint.relative_to(ROOT)),
           "split": "test", "cap": 40.0, "frames": len(frames),
           "model": frames.breakdown(net), "prior": frames.breakdown(fit_baselines(cfg, dataset).net("prior"))}  # fmt: skip
    lines = ["| band | share of pixels | Abs Rel model | Abs Rel prior | d<1.25 model | d<1.25 prior | pred/gt model | "
             "pred/gt prior |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for key, label in BAND_FAMILIES.items():
        for m, b in zip(out["model"].get(key, []), out["prior"].get(key, [])):
            name = band_label(key, m[label])
            cells = [f"{m['fraction']:.2f}"] + [("–" if v is None else f"{v:.3f}")
                                                for v in (m["abs_rel"], b["abs_rel"], m["a1"], b["a1"])]  # fmt: skip
            cells += ["–" if v is None else f"{v:.2f}" for v in (m.get("bias"), b.get("bias"))]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    out["table"] = "\n".join(lines)
    print(out["table"])
    print(f"wrote {write_json(RESULTS / f'absrel{suffix}_breakdown.json', out)}")
    return 0


def summarise_command(files: list[str], out_name: str, reference: str) -> int:
    """Merge records of the same configurations over seeds (e.g. one process per seed) into ``out_name``.json.

    Adds the per-configuration summary over seeds (:func:`summarise_seeds`), each
    configuration against ``reference`` paired by seed (:func:`compare_seeds`) and the table.
    """
    records = [read_record(f, "--summarise") for f in files]
    names = [name for r in records for name in r["runs"]]
    if len(set(names)) != len(names):
        raise SystemExit(f"--summarise: a run appears in two records: {sorted({n for n in names if names.count(n) > 1})}")
    merged = {**records[0], "runs": {k: v for r in records for k, v in r["runs"].items()},
              "seeds": sorted({_config_and_seed(n)[1] for n in names}),
              "commits": sorted({r["commit"] for r in records}), "merged_from": [Path(f).name for f in files],
              "notes": [r.get("note") for r in records]}  # fmt: skip
    datasets = {Path(f).name: r.get("dataset") for f, r in zip(files, records)}
    if len(set(datasets.values())) > 1:  # e.g. a lever on the renders against runs on the full set
        merged["datasets"] = datasets
        print("--summarise: the records were trained on different datasets (their 'dataset' is in 'datasets'); "
              f"the image-blind baselines are {Path(files[0]).name}'s")
    merged["summary"] = summarise_seeds(records)
    merged["reference"] = reference
    merged["comparison"] = compare_seeds(records, reference)
    merged["table_40"] = summary_markdown(merged["summary"], merged["baselines_test"], merged["comparison"], reference)
    print(merged["table_40"])
    print(f"wrote {write_json(RESULTS / f'{out_name}.json', merged)}")
    return 0


def fresh_command(files: list[str]) -> int:
    """Score the checkpoints of recorded runs, and the published model, on the fresh test scenes.

    For each record (default absrel.json): every run's checkpoint (benchmarks/work/runs/, as
    the record names it) on the fresh split beside its recorded test-split score, and the
    image-blind baselines at its network size fitted on the full set's training scenes;
    written to ``<record>_fresh.json``. Issue 17's target: Abs Rel on the fresh scenes within
    0.05 of the test split's.
    """
    from fdn.checkpoint import PUBLISHED, checkpoint_config, load_checkpoint
    from fdn.evaluation.baselines import evaluate_baselines
    from fdn.evaluation.evaluate import evaluate

    full, fresh = render("full"), render("fresh")
    baselines: dict[tuple[int, int], dict[str, Any]] = {}

    def score(checkpoint: Path, test_metrics: dict[str, Any] | None) -> dict[str, Any]:
        cfg = checkpoint_config(load_checkpoint(checkpoint), checkpoint)
        size = (cfg.data.width, cfg.data.height)
        if size not in baselines:
            cfg.data.dataset = str(full)
            baselines[size] = evaluate_baselines(cfg, fresh, "test", fit_data=full)
        if test_metrics is None:  # the published model: its test-split score measured here too
            test_metrics = evaluate(checkpoint, full, "test", None, pictures=0, baselines=False)["metrics"]["40"]
        res = evaluate(checkpoint, fresh, "test", None, pictures=0, baselines=False)
        now, prior = res["metrics"]["40"], baselines[size]["prior"]["metrics"]["40"]
        return {"network_size": list(size), "test": test_metrics, "fresh": now, "fresh_bands": res["bands"],
                "fresh_scale_ratio": res["scale_ratio"], "delta_abs_rel": now["abs_rel"] - test_metrics["abs_rel"],
                "within_0.05": abs(now["abs_rel"] - test_metrics["abs_rel"]) <= 0.05,
                "beats_prior_on_fresh": now["abs_rel"] < prior["abs_rel"]}  # fmt: skip

    for name in files or [str(RESULTS / "absrel.json")]:
        path = Path(name)
        record = read_record(path, "--fresh")
        out: dict[str, Any] = {"commit": commit(), "machine": machine(), "record": path.name,
                               "record_commits": sorted({record.get("commit", "")} | set(record.get("commits", []))),
                               "dataset": DATASETS["fresh"], "fresh_frames": count_frames(fresh, "test"),
                               "runs": {}}  # fmt: skip
        for run_name, run in record["runs"].items():
            checkpoint = ROOT / run["checkpoint"]
            if not checkpoint.is_file():
                print(f"{path.name}: {run_name}: no checkpoint at {run['checkpoint']} (trained elsewhere?): skipped")
                continue
            out["runs"][run_name] = score(checkpoint, run["metrics"]["40"])
        out["published"] = score(PUBLISHED, None)
        out["baselines_fresh"] = {f"{w}x{h}": b for (w, h), b in baselines.items()}
        lines = ["| model | test Abs Rel | fresh Abs Rel | difference | fresh d<1.25 | fresh prior Abs Rel |",
                 "|---|---|---|---|---|---|"]
        for run_name, r in [*out["runs"].items(), ("published", out["published"])]:
            prior = out["baselines_fresh"]["{}x{}".format(*r["network_size"])]["prior"]["metrics"]["40"]
            lines.append(f"| {run_name} | {r['test']['abs_rel']:.3f} | {r['fresh']['abs_rel']:.3f} | "
                         f"{r['delta_abs_rel']:+.3f} | {r['fresh']['a1']:.3f} | {prior['abs_rel']:.3f} |")  # fmt: skip
        out["table_40"] = "\n".join(lines)
        print(out["table_40"])
        print(f"wrote {write_json(RESULTS / f'{path.stem}_fresh.json', out)}")
    return 0


#: ``--rescore`` refuses a checkpoint whose Abs Rel (40 m) now differs from the record's by more than this: it is
#: not the checkpoint the record scored (retrained or overwritten since), so its new bands would not be the run's.
RESCORE_TOLERANCE = 1e-4


def rescore_record(record: dict[str, Any], evaluate_run: Any, baselines: Any) -> tuple[dict[str, Any], list[str]]:
    """``record`` with every run's test-split score re-measured by today's evaluation engine (new band families).

    ``evaluate_run(checkpoint) -> fdn.evaluation.evaluate's result`` and ``baselines() -> baseline_rows'`` (the
    record's test baselines, fitted as the record fitted them) are the measurements (injected: tests pass their
    own). A run's metrics must reproduce the record's (:data:`RESCORE_TOLERANCE`) or the record is refused,
    naming the run; a run whose checkpoint is not on this machine keeps its recorded score and is named in the
    returned list of skipped runs. A merged record (``--summarise``) gets its seed summary, comparison and
    table again from the new bands.
    """
    out = {**record, "runs": {}}
    skipped: list[str] = []
    for name, run in record["runs"].items():
        checkpoint = ROOT / run["checkpoint"]
        if not checkpoint.is_file():
            skipped.append(name)
            out["runs"][name] = run
            continue
        res = evaluate_run(checkpoint)
        was, now = run["metrics"]["40"]["abs_rel"], res["metrics"]["40"]["abs_rel"]
        if abs(now - was) > RESCORE_TOLERANCE:
            raise SystemExit(f"--rescore: run {name!r}: {run['checkpoint']} scores Abs Rel {now:.5f} at 40 m, the "
                             f"record {was:.5f}: not the checkpoint the record scored (retrained since?)")  # fmt: skip
        out["runs"][name] = {**run, "metrics": res["metrics"], "bands": res.get("bands"), "scale_ratio": res["scale_ratio"]}
    out["baselines_test"] = baselines()
    if "summary" in record:
        reference = record.get("reference") or next(iter(record["summary"]))
        out["summary"] = summarise_seeds([out])
        out["comparison"] = compare_seeds([out], reference) if reference in out["summary"] else None
        out["table_40"] = summary_markdown(out["summary"], out["baselines_test"], out["comparison"], reference)
    return out, skipped


def rescore_command(files: list[str]) -> int:
    """Re-score the checkpoints of recorded runs on their test split with today's evaluation engine.

    Writes ``<record>_rescored.json`` beside each record: the same record (training commit, curves, steps)
    with each run's metrics, bands and scale and the test baselines measured again, so band families added
    since (e.g. the static scene's distance and angle bands) are in it; ``rescored`` names this commit and
    machine. The metrics themselves must come out as recorded (:func:`rescore_record`).
    """
    from fdn.evaluation.evaluate import evaluate

    for name in files:
        path = Path(name)
        record = read_record(path, "--rescore")
        kind = next((k for k, text in DATASETS.items() if text == record.get("dataset")), None)
        if kind is None:
            raise SystemExit(f"{path}: field 'dataset' is none of benchmarks.absrel's sets ({', '.join(DATASETS)})")
        dataset = render(kind)
        overrides = list(record.get("overrides", []))  # the baselines were fitted with the record's common overrides
        out, skipped = rescore_record(
            record, lambda ckpt: evaluate(ckpt, dataset, "test", None, pictures=0, baselines=False),
            lambda: baseline_rows(record["preset"], dataset, overrides, "test"))  # fmt: skip
        for run_name in skipped:
            print(f"{path.name}: {run_name}: no checkpoint at {record['runs'][run_name]['checkpoint']}: its recorded score kept")
        now = commit()
        out["rescored"] = {"commit": now, "machine": machine(), "skipped": skipped}
        print(f"wrote {write_json(RESULTS / f'{path.stem}_rescored.json', out, made_at=now)}")
    return 0


def parse_variants(specs: list[str], parser: argparse.ArgumentParser) -> dict[str, list[str]]:
    """``["base:", "hi:data.width=256,data.height=128"]`` -> {"base": [], "hi": ["data.width=256", ...]}.

    Commas inside brackets belong to a list value: ``w:loss.max_offset_by_scale=[1,1,2,2],train.seed=0``.
    """
    variants: dict[str, list[str]] = {}
    for spec in specs:
        label, sep, rest = spec.partition(":")
        if not sep or not label or label in variants:
            parser.error(f"--variant {spec!r}: expected a new LABEL:key=value,key=value")
        flags = [f for f in re.split(r",(?![^\[]*\])", rest) if f]
        bad = [f for f in flags if "=" not in f]
        if bad:
            parser.error(f"--variant {spec!r}: {bad[0]!r} is not key=value")
        variants[label] = flags
    return variants



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--budget", type=float, default=1200.0, help="training seconds (default 20 min)")
    parser.add_argument("--preset", default="cpu", help="training preset (default: cpu)")
    parser.add_argument("--tiny", action="store_true", help="tiny render and network size: a quick pipeline check")
    parser.add_argument("--data", choices=("full", "paper_size", "scenes24", "exposure_1ev"), default="full",
                        help="the benchmark's scenes at 320x240 (full, default) or 640x480 (paper_size: "
                             "the crop is 512x256 native pixels), with 24 training scenes (scenes24) or one "
                             "stop brighter (exposure_1ev)")
    parser.add_argument("--ablation", action="store_true", help="also train once per ablation flag")
    parser.add_argument("--ablation-only", action="store_true", help="run the ablation without the main benchmark")
    parser.add_argument("--ablation-budget", type=float, default=None, help="seconds per ablation run (default budget/3)")
    parser.add_argument("--ablation-seeds", default="0,1", metavar="S,S", help="ablation: train.seed values (default 0,1)")
    parser.add_argument("--summarise", nargs="+", metavar="JSON", default=[],
                        help="merge records of other seeds (e.g. two processes) into ablation<tag>.json, or with "
                             "--sweep NAME into sweep_NAME.json")
    parser.add_argument("--rescore", nargs="+", metavar="JSON", default=None,
                        help="re-score the recorded runs' checkpoints with today's evaluation (new bands): <record>_rescored.json")
    parser.add_argument("--fresh", nargs="*", metavar="JSON", default=None,
                        help="score the runs of these records (default absrel.json) and the published model on "
                             "freshly rendered scenes of unused seeds: <record>_fresh.json")
    parser.add_argument("--reference", default="", metavar="CONFIG",
                        help="--summarise: the configuration the others are compared with, paired by seed "
                             "(default: base for a sweep, full for the ablation)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--override", action="append", default=[], metavar="key=value",
                        help="extra config override for every run (repeatable)")
    parser.add_argument("--ladder", action="store_true",
                        help="the oracle ladder: gt_distance, gt_pose, self (benchmarks/results/ladder.json)")
    parser.add_argument("--pose-ablation", action="store_true",
                        help="PoseNet order / initial translation, alone and together (pose_ablation.json)")
    parser.add_argument("--steps", type=int, default=0,
                        help="ladder / pose ablation: optimiser steps per run (0: --budget seconds instead)")
    parser.add_argument("--val-every", type=int, default=25, help="ladder / pose ablation: validation every N steps")
    parser.add_argument("--val-every-s", type=float, default=0.0,
                        help="validation every S training seconds as well (0: steps only)")
    parser.add_argument("--sweep", metavar="NAME", default="",
                        help="train each --variant with the same data and budget (benchmarks/results/sweep_NAME.json)")
    parser.add_argument("--variant", action="append", default=[], metavar="LABEL:key=value,key=value",
                        help="one sweep configuration: a label and its overrides (repeatable)")
    parser.add_argument("--check", action="store_true",
                        help="re-train absrel.json's configuration for its recorded steps and say pass or regress")
    parser.add_argument("--breakdown", action="store_true",
                        help="the recorded model's error per distance band and image band, beside the prior's")
    parser.add_argument("--note", default="", help="a sentence stored in the record (the machine's state, the purpose)")
    parser.add_argument("--only", default="", metavar="NAME,NAME",
                        help="ladder / pose ablation: train only these runs (e.g. gt_distance)")
    parser.add_argument("--tag", default="", help="suffix of the ladder / pose ablation record names (e.g. _600steps)")
    args = parser.parse_args(argv)
    kind = "tiny" if args.tiny else args.data
    suffix = ("_tiny" if args.tiny else "_paper_size" if kind == "paper_size" else "") + args.tag
    if args.summarise:  # merges records: nothing is rendered or trained
        out_name = f"sweep_{args.sweep}" if args.sweep else f"ablation{suffix}"
        return summarise_command(args.summarise, out_name, args.reference or ("base" if args.sweep else "full"))
    if args.rescore is not None:  # re-scores recorded checkpoints: nothing is trained
        return rescore_command(args.rescore)
    if args.fresh is not None:  # scores recorded checkpoints: nothing is trained
        return fresh_command(args.fresh)
    dataset = render(kind)
    overrides = list(args.override)
    if args.tiny:
        overrides += ["data.width=128", "data.height=64", "train.batch_size=2"]
    info = {"commit": commit(), "machine": machine(), "preset": args.preset, "tiny": args.tiny,
            "dataset": DATASETS[kind], "train_frames": count_frames(dataset, "train"),
            "test_frames": count_frames(dataset, "test")}  # fmt: skip
    if args.check:
        return check_against_record(args, dataset)
    if args.breakdown:
        return breakdown_command(suffix, dataset)
    if args.sweep:
        if not args.variant:
            parser.error("--sweep needs at least one --variant LABEL:key=value,...")
        run_set("sweep", parse_variants(args.variant, parser), args, dataset, overrides, info, f"_{args.sweep}")
        return 0
    if args.ladder or args.pose_ablation:
        only = set(filter(None, args.only.split(",")))
        unknown = only - set(LADDER) - set(POSE_ABLATION)
        if unknown:
            parser.error(f"--only: unknown run(s) {sorted(unknown)} (ladder: {list(LADDER)}, pose: {list(POSE_ABLATION)})")
        pick = (lambda spec: {k: v for k, v in spec.items() if not only or k in only})  # noqa: E731
        ladder = run_set("ladder", pick(LADDER), args, dataset, overrides, info, suffix) if args.ladder else None
        if args.pose_ablation:
            # "both" is the ladder's self run (the defaults, same data and steps): not trained twice
            reuse = {"both": ladder["runs"]["self"]} if ladder is not None and "self" in ladder["runs"] else None
            run_set("pose_ablation", pick(POSE_ABLATION), args, dataset, overrides, info, suffix, reuse)
        return 0
    if not args.ablation_only:
        # the method (the preset as it is) with its curve, the baselines and the table, as the ladder records
        record = run_set("absrel", {"self": []}, args, dataset, overrides, info, suffix)
        run = record["runs"]["self"]
        print(f"\nscale check median(gt/pred) = {run['scale_ratio']:.3f}; {run['steps']} steps in "
              f"{run['train_seconds']:.0f} s; wrote {RESULTS / f'absrel{suffix}.json'}")
    if args.ablation or args.ablation_only:
        # As the paper's ablation table: the full method (every component on, deformable
        # convolutions included, whatever the preset says), then each component switched
        # off, all with the same budget; every configuration once per seed.
        seeds = [int(x) for x in args.ablation_seeds.split(",") if x != ""]
        spec = {f"{name}_seed{seed}": ["model.deformable=true", *flags, f"train.seed={seed}"]
                for seed in seeds for name, flags in {"full": [], **ABLATIONS}.items()}  # fmt: skip
        args.budget, args.steps = args.ablation_budget or args.budget / 3, 0
        record = run_set("ablation", spec, args, dataset, overrides, info, suffix)
        record["seeds"] = seeds
        record["summary"] = summarise_seeds([record])
        record["comparison"] = compare_seeds([record], "full")
        record["table_40_seeds"] = summary_markdown(record["summary"], record["baselines_test"], record["comparison"],
                                                    "full")  # fmt: skip
        write_json(RESULTS / f"ablation{suffix}.json", record)
        print(record["table_40_seeds"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
