"""The learning gate through every camera model: does a short run beat its image-blind prior whatever the lens?

    python -m benchmarks.camera_models     # at a clean commit: benchmarks/results/camera_models.json

For each model, the rig's front camera with that lens (Kannala-Brandt: the fit of the
WoodScape front camera; unified, EUCM and double sphere: on the front camera's image and
extrinsic with the farthest corner at 100 degrees, fdn.geometry.central.on_image_of), the
learning gate's set (benchmarks/gate.py LEARNING_GATE_SET: three training scenes and a
held-out one, path traced at 320x240) is rendered through it and the cpu preset trains
LEARNING_GATE_STEPS steps at 128x64, exactly as tests/test_learning_gate.py does for the
polynomial; recorded: Abs Rel at 40 m on the held-out scene, the scale check and the
image-blind prior's and the constant's Abs Rel on the same frames, per incidence band.
Steps, not seconds, bound the runs, so the record does not depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, commit, machine, write_json
from benchmarks.gate import LEARNING_GATE_SET, LEARNING_GATE_STEPS
from fdn.checkpoint import load_distance_net
from fdn.config import load_config
from fdn.evaluation.baselines import fit_baselines
from fdn.evaluation.validation import HeldOutFrames
from fdn.geometry.camera import FisheyeCamera
from fdn.geometry.central import DoubleSphereCamera, ExtendedUnifiedCamera, UnifiedCamera, fit_kannala_brandt, on_image_of
from fdn.paths import default_calibration
from fdn.training.train import Trainer
from synth.dataset import render_dataset

WORK = Path(__file__).resolve().parent / "work" / "camera_models"
SIZE = (128, 64)


def cameras() -> dict[str, Any]:
    """The front camera of the rig with each lens model (module docstring)."""
    front = FisheyeCamera.from_woodscape(default_calibration())
    return {
        "radial_poly": front,
        "kannala_brandt": fit_kannala_brandt(front)[0],
        "unified": on_image_of(UnifiedCamera, {"xi": 0.9}, front),
        "eucm": on_image_of(ExtendedUnifiedCamera, (0.6, 1.1), front),
        "double_sphere": on_image_of(DoubleSphereCamera, (-0.1, 0.55), front),
    }


def gate(model: str, camera: Any, work: Path) -> dict[str, Any]:
    """Render the learning gate's set through ``camera``, train, score against the baselines."""
    folder = work / model
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "calib.json").write_text(json.dumps(camera.to_woodscape()))
    config = folder / "set.toml"
    config.write_text(LEARNING_GATE_SET.replace('shading = "path"', 'shading = "path"\ncalib = "calib.json"'))
    data = folder / "data"
    render_dataset(config, data, progress=False)
    cfg = load_config("cpu", [f"data.dataset={data}", f"data.width={SIZE[0]}", f"data.height={SIZE[1]}",
                              f"train.max_steps={LEARNING_GATE_STEPS}", "train.time_budget_s=0", "train.epochs=100000",
                              "train.val_every=0", "train.progress=false", "train.device=cpu", "train.seed=0",
                              "train.checkpoint_every_s=100000"])  # fmt: skip
    run = folder / "run"
    summary = Trainer(cfg, run).train() if not (run / "checkpoints" / "last.pt").is_file() else {
        "checkpoint": str(run / "checkpoints" / "last.pt"), "step": LEARNING_GATE_STEPS}  # fmt: skip
    net, _, _ = load_distance_net(summary["checkpoint"])
    frames = HeldOutFrames(cfg, data, split="test")
    fitted = fit_baselines(cfg, data)
    ours, prior, constant = frames.evaluate(net), frames.evaluate(fitted.net("prior")), frames.evaluate(fitted.net("constant"))
    return {"steps": summary["step"], "network_size": list(SIZE), "abs_rel": ours["metrics"]["40"]["abs_rel"],
            "a1": ours["metrics"]["40"]["a1"], "scale": ours["scale"]["40"],
            "prior": prior["metrics"]["40"]["abs_rel"], "constant": constant["metrics"]["40"]["abs_rel"],
            "beats_the_prior": ours["metrics"]["40"]["abs_rel"] < prior["metrics"]["40"]["abs_rel"],
            "theta_image_deg": math.degrees(camera.theta_image),
            "bands_theta": {"model": [b["abs_rel"] for b in ours["bands"]["by_theta"]],
                            "prior": [b["abs_rel"] for b in prior["bands"]["by_theta"]],
                            "pixels": [b["pixels"] for b in ours["bands"]["by_theta"]]}}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.camera_models", description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=list(cameras()), help="models to run (default: all)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    cams = cameras()
    results = {}
    for model in args.models:
        results[model] = gate(model, cams[model], WORK)
        r = results[model]
        print(f"{model}: Abs Rel {r['abs_rel']:.3f} (prior {r['prior']:.3f}, constant {r['constant']:.3f}), scale {r['scale']:.3f}")
    out = write_json(Path(args.out) if args.out else RESULTS / "camera_models.json",
                     {"commit": commit(), "machine": machine(), "results": results})  # fmt: skip
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
