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
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from fdn.atomic import atomic_write_text, write_json
from fdn.checkpoint import load_distance_net, resolve_device
from fdn.data.preprocessing import network_camera, preprocess_image, scaled_crop
from fdn.errors import UserError
from fdn.evaluation.report import PAPER_WOODSCAPE, metrics_markdown
from fdn.inference import predict_frame
from fdn.evaluation.metrics import MetricAccumulator
from fdn.sources.woodscape_release import WoodScapeRelease

__all__ = ["evaluate_release"]


def _caps_json(acc: MetricAccumulator) -> dict[str, dict[str, Any]]:
    keys = ("mean", "pooled", "images", "skipped", "scale_median", "scale_std")
    return {f"{cap:g}": {k: entry.get(k) for k in keys} for cap, entry in acc.results().items()}


@torch.no_grad()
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
    net, cfg, state = load_distance_net(checkpoint, resolve_device(device))
    if cfg.model.output != "distance":
        raise UserError(f"{checkpoint}: a depth network; the WoodScape release is evaluated on fisheye distance")
    release = WoodScapeRelease(root, split, cameras=tuple(cfg.data.cameras))
    if not release.has_ground_truth:
        raise UserError(f"{root}: no synthetic/ground_truth: the real WoodScape release has no distance ground truth")
    samples = release.samples
    if max_frames and len(samples) > max_frames:
        samples = [samples[int(i)] for i in np.linspace(0, len(samples) - 1, max_frames).round()]
    acc = MetricAccumulator(caps=caps)
    per_camera: dict[str, MetricAccumulator] = {}
    ratios = []
    for s in samples:
        cam = release.camera(s)
        crop = scaled_crop(cfg.data, cam.width, cam.height, where=f"{release.calibration_path(s)}: data.crop")
        image = preprocess_image(release.rgb(s), crop, cfg.data.width, cfg.data.height)
        pred = predict_frame(net, image, network_camera(cam, crop, cfg.data.width, cfg.data.height), cfg, "distance")
        gt = release.distance(s)[crop.y0 : crop.y0 + crop.height, crop.x0 : crop.x0 + crop.width]
        gt = np.where(np.isfinite(gt) & (gt > 0), gt, 0.0)
        recorded = network_camera(cam, crop, crop.width, crop.height)  # the crop at the recorded resolution
        valid = recorded.pixel_rays("cpu")[1].numpy()
        p = F.interpolate(pred[None, None], size=gt.shape, mode="bilinear", align_corners=False)[0, 0].numpy()
        record = acc.add(p, gt, valid=valid, name=s.id)
        per_camera.setdefault(s.camera, MetricAccumulator(caps=caps)).add(p, gt, valid=valid, name=s.id)
        top = record.get(max(acc.caps))
        if top is not None and np.isfinite(top["scale"]):
            ratios.append(top["scale"])
    caps_json = _caps_json(acc)
    result: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "step": state.get("step"),
        "data": str(root),
        "layout": "woodscape-release",
        "split": split,
        "frames": len(samples),
        "compare_at": "gt",
        "median_scaling": False,
        "quantity": "distance",
        "eigen_crop": False,
        "network_size": [cfg.data.width, cfg.data.height],
        "metrics": {cap: entry["mean"] for cap, entry in caps_json.items()},
        "caps": caps_json,
        "per_camera": {name: {cap: e["mean"] for cap, e in _caps_json(a).items()} for name, a in sorted(per_camera.items())},
        "scale_ratio": float(np.median(ratios)) if ratios else float("nan"),
        "per_image": [{"name": r["name"], "metrics": {f"{c:g}": m for c, m in r["metrics"].items()}}
                      for r in acc.per_image],  # fmt: skip
        "paper_woodscape": PAPER_WOODSCAPE,
    }
    if out_dir is not None:
        write_json(Path(out_dir) / "metrics.json", result)
        atomic_write_text(Path(out_dir) / "metrics.md", metrics_markdown(result))
    return result
