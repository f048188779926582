"""``fdn eval`` on a WoodScape release rendered by ``fdn synth dataset --layout woodscape-release``.

The real release has no distance ground truth; a rendered one has the exact
distance of every image (``synthetic/ground_truth``). Each sample's current image
goes through the network with its own calibration (cropped and resized exactly as
in training), the prediction is upsampled to the recorded resolution and compared
with the distance inside that camera's field of view: the fisheye protocol of
fdn.evaluation.evaluate (caps, no median scaling, means over images, the paper's WoodScape
rows beside it), per camera as well as overall.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from fdn.atomic import atomic_write_text, write_json
from fdn.config import Config
from fdn.data.preprocessing import scaled_crop
from fdn.data.subsets import evenly_spaced_items
from fdn.errors import UserError
from fdn.evaluation.engine import (EvalFrame, Protocol, caps_json, crop_view, network_predict,
                                   per_image_json, run)  # fmt: skip
from fdn.evaluation.report import PAPER_WOODSCAPE, metrics_markdown
from fdn.inference import DistancePredictor, prepare
from fdn.sources.woodscape_release import ReleaseSample, WoodScapeRelease

__all__ = ["evaluate_release"]


def _release_frames(release: WoodScapeRelease, samples: Sequence[ReleaseSample], cfg: Config) -> Iterator[EvalFrame]:
    """Each sample's current image with its own calibration, grouped by camera (module docstring)."""
    for s in samples:
        cam = release.camera(s)
        crop = scaled_crop(cfg.data, cam.width, cam.height, where=f"{release.calibration_path(s)}: data.crop")
        image, net_camera = prepare(release.rgb(s), cam, crop, cfg.data.width, cfg.data.height)
        gt = release.distance(s)[crop.y0 : crop.y0 + crop.height, crop.x0 : crop.x0 + crop.width]
        gt = np.where(np.isfinite(gt) & (gt > 0), gt, 0.0)
        valid, theta = crop_view(cam, crop)
        yield EvalFrame(s.id, image, net_camera, gt, valid, group=s.camera, theta=theta)


def evaluate_release(
    checkpoint: str | os.PathLike[str],
    root: str | os.PathLike[str],
    split: str = "test",
    out_dir: str | os.PathLike[str] | None = None,
    caps: Sequence[float] = (80.0, 40.0, 30.0),
    device: str = "auto",
    max_frames: int = 0,
) -> dict[str, Any]:
    """Evaluate a distance checkpoint on the current images of a rendered release's ``split``.

    ``split``: a split file, a name (ROOT/<name>.txt) or "all". Returns fdn.evaluation.evaluate's
    result dict (``caps``, ``metrics``, ``per_image``, ...) plus ``per_camera``.
    """
    predictor = DistancePredictor.from_checkpoint(checkpoint, device)
    cfg = predictor.cfg
    if cfg.model.output != "distance":
        raise UserError(f"{checkpoint}: a depth network; the WoodScape release is evaluated on fisheye distance")
    release = WoodScapeRelease(root, split, cameras=tuple(cfg.data.cameras))
    if not release.has_ground_truth:
        raise UserError(f"{root}: no synthetic/ground_truth: the real WoodScape release has no distance ground truth")
    samples = evenly_spaced_items(release.samples, max_frames)
    tally = run(network_predict(predictor, "distance"), _release_frames(release, samples, cfg),
                Protocol("woodscape release", caps=tuple(caps)))  # fmt: skip
    caps_entries = caps_json(tally.accumulator)
    result: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "step": predictor.state.get("step"),
        "data": str(root),
        "layout": "woodscape-release",
        "split": split,
        "frames": len(samples),
        "compare_at": "gt",
        "median_scaling": False,
        "quantity": "distance",
        "eigen_crop": False,
        "network_size": [cfg.data.width, cfg.data.height],
        "metrics": {cap: entry["mean"] for cap, entry in caps_entries.items()},
        "caps": caps_entries,
        "per_camera": {name: {cap: e["mean"] for cap, e in caps_json(a).items()} for name, a in sorted(tally.groups.items())},
        "scale_ratio": tally.scale_ratio if tally.ratios else float("nan"),
        "bands": tally.bands.results() if tally.bands is not None else None,
        "per_image": per_image_json(tally.accumulator),
        "paper_woodscape": PAPER_WOODSCAPE,
    }
    if out_dir is not None:
        write_json(Path(out_dir) / "metrics.json", result)
        atomic_write_text(Path(out_dir) / "metrics.md", metrics_markdown(result))
    return result
