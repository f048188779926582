"""The frozen suite's results table: the published model and the image-blind baselines, scored by ``fdn score``.

    python -m benchmarks.suite     # at a clean commit: render suite v1 (resumable) into benchmarks/work/suite_v1,
                                   # predict with the published model, score, record benchmarks/results/suite_v1.json

Every row goes through the same path a model from outside the project takes: a folder
of ``.npy`` predictions, one per test frame, scored by fdn.evaluation.score. The
published model's predictions are ``fdn predict``'s (fdn.inference.Predictor, full frames,
float32); the image-blind baselines are fitted on the suite's fit scenes (its train split)
and written as prediction folders too. Per model the record holds the metrics at every
cap, the error bands, and Abs Rel at 40 m per test scene with the mean, the standard
deviation and a 95% interval over scenes (the scene-to-scene spread the suite's size
allows). The reproducibility check renders one test sequence again into a temporary
folder and compares its ground truth with suite.json's hashes.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS, commit, machine, t_interval, write_json
from fdn.atomic import file_sha256
from fdn.evaluation.report import comparison_markdown
from fdn.evaluation.score import fit_region_baselines, score
from fdn.inference import Predictor, iter_inputs
from fdn.sources.base import load_calibration
from synth.dataset import load_config
from synth.sequence import render_sequence
from synth.suite import render_suite, suite

WORK = Path(__file__).resolve().parent / "work"
#: Student's t quantile (two-sided 95%) for n - 1 degrees of freedom, n = 2 .. 10 scenes.
def _test_sequences(root: Path) -> list[Path]:
    return [root / s for s in json.loads((root / "manifest.json").read_text())["splits"]["test"]]


def predict_published(root: Path, out: Path) -> Path:
    """``fdn predict --checkpoint published`` over every test sequence's rgb/ -> out/<scene>/<frame>.npy."""
    for seq in _test_sequences(root):
        predictor = Predictor("published", load_calibration(seq / "calibration.json"), device="cpu")
        (out / seq.name).mkdir(parents=True, exist_ok=True)
        for stem, rgb in iter_inputs(seq / "rgb"):
            np.save(out / seq.name / f"{stem}.npy", predictor.predict(rgb, where=f"{seq.name}/{stem}"))
    return out


def write_baselines(root: Path, out: Path) -> dict[str, Path]:
    """The baselines fdn score fits on the suite's fit scenes (fdn.evaluation.score.fit_region_baselines), as
    prediction folders at the scored region's size."""
    constant, prior, _ = fit_region_baselines(root)
    folders = {}
    for name, region in (("constant", np.full(prior.shape, constant, np.float32)), ("prior", prior)):
        for seq in _test_sequences(root):
            (out / name / seq.name).mkdir(parents=True, exist_ok=True)
            for image in sorted((seq / "rgb").glob("*.png")):
                np.save(out / name / seq.name / f"{image.stem}.npy", region)
        folders[name] = out / name
    return folders


def spread(per_image: list[dict[str, Any]], cap: str = "40") -> dict[str, Any]:
    """Abs Rel per scene (mean over its frames) and, over scenes, the mean, std and a 95% t interval."""
    scenes: dict[str, list[float]] = {}
    for r in per_image:
        m = r["metrics"].get(cap)
        if m is not None:
            scenes.setdefault(r["name"].split("/")[0], []).append(m["abs_rel"])
    values = [float(np.mean(v)) for v in scenes.values()]
    mean, half = t_interval(values)
    std = statistics.stdev(values) if len(values) > 1 else math.nan
    return {"per_scene": {k: float(np.mean(v)) for k, v in scenes.items()}, "scenes": len(values), "mean": mean,
            "std": std, "ci95": [mean - half, mean + half]}  # fmt: skip


def rerender_check(root: Path, record: dict[str, Any]) -> dict[str, Any]:
    """Render the first test sequence again into a temporary folder; its ground truth must hash as suite.json says."""
    s = suite(record["version"])
    cfg = load_config(s.definition)
    seq = _test_sequences(root)[0]
    meta = next(m for m in json.loads((root / "manifest.json").read_text())["sequences"] if m["dir"].endswith(seq.name))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / seq.name
        render_sequence(out, meta["preset"], meta["seed"], frames=cfg["frames"], size=tuple(cfg["size"]), fps=cfg["fps"],
                        spp=cfg["spp"], shading=cfg["shading"], calib=cfg["calib"], start_time=cfg["start_time"],
                        progress=False, max_depth=cfg["max_depth"], denoise=cfg["denoise"])  # fmt: skip
        again = {f"test/{seq.name}/distance/{p.name}": file_sha256(p) for p in sorted((out / "distance").glob("*.npy"))}
    same = {k: record["ground_truth"].get(k) == v for k, v in again.items()}
    return {"sequence": f"test/{seq.name}", "files": len(same), "identical": sum(same.values())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.suite", description=__doc__.splitlines()[0])
    parser.add_argument("--version", type=int, default=1)
    parser.add_argument("--out", default=None, help="record path (default benchmarks/results/suite_v<N>.json)")
    parser.add_argument("--no-rerender-check", action="store_true")
    args = parser.parse_args(argv)
    root = WORK / f"suite_v{args.version}"
    record = render_suite(args.version, root, progress=True)
    if record is None:
        print(f"{root}: incomplete (other shards)", file=sys.stderr)
        return 1
    preds = WORK / f"suite_v{args.version}_predictions"
    folders = {"published": predict_published(root, preds / "published"), **write_baselines(root, preds)}
    results: dict[str, Any] = {}
    for name, folder in folders.items():
        res = score(root, folder, baselines=False)
        results[name] = {"metrics": res["metrics"], "bands": res["bands"], "scale_ratio": res["scale_ratio"],
                         "median_scaled": res["median_scaled"], "frames": res["frames"],
                         "matched": res["region"]["matched"], "spread_40": spread(res["per_image"])}  # fmt: skip
    payload = {
        "commit": commit(),
        "machine": machine(),
        "suite": {"version": record["version"], "definition_sha256": record["definition_sha256"], "crop": record["crop"],
                  "size": record["size"], "test_frames": results["published"]["frames"]},  # fmt: skip
        "results": results,
        "rerender": None if args.no_rerender_check else rerender_check(root, record),
        "not_included": "no model from outside this project could be run here (no network access, no such weights "
                        "in the installed packages); scripts/adapters/predictions_from_model.py writes the folder "
                        "from any predict(rgb) function",
    }
    out = write_json(Path(args.out) if args.out else RESULTS / f"suite_v{args.version}.json", payload)
    titles = {"published": "Published model (fdn, synthetic_cpu)", "prior": "Per-pixel prior (image-blind)",
              "constant": "Constant (fit median)"}  # fmt: skip
    extra = {titles[k]: {"Abs Rel per scene (mean ± 95%)": f"{v['spread_40']['mean']:.3f} ± "
                         f"{(v['spread_40']['ci95'][1] - v['spread_40']['mean']):.3f}",
                         "Scale": f"{v['scale_ratio']:.3f}"} for k, v in results.items()}  # fmt: skip
    print(comparison_markdown({titles[k]: v["metrics"]["40"] for k, v in results.items()},
                              reference=titles["prior"], extra=extra))  # fmt: skip
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
