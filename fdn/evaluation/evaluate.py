"""Evaluation of a checkpoint against ground-truth distance (paper Table 1, WoodScape rows).

``fdn eval --checkpoint CKPT --data DIR [--split test] [--out DIR]``

Every frame of the split (static frames included) goes through the training
preprocessing: the crop of ``data.crop`` (scaled to the recording) and the resize
to the network size; the camera goes through exactly the same steps. The
distance network's full-resolution output is compared with the ground truth
in one of two ways (``--compare-at``):

* ``gt`` (default): the prediction is upsampled bilinearly (pixel centres,
  align_corners=False) to the cropped ground truth's own resolution, so the
  ground truth is never resampled; the evaluated pixels are those of the crop
  with ground truth and inside the recorded camera's field of view.
* ``network``: the ground truth is resampled nearest-neighbour to the network
  size (fdn.data.preprocessing.resample_nearest) and compared there.

Metrics (fdn.evaluation.metrics, Eigen et al.) for caps 80, 40 and 30 m, predictions
clamped to [1e-3, cap], no median scaling (fisheye distance is metric; the
check is ``scale_ratio`` = median over images of median(gt / pred)). Per-image
metrics and two aggregates: ``mean`` over images (the paper's protocol) and
``pooled`` over all pixels. ``--median-scaling`` applies the pinhole/KITTI
protocol (per-image median scaling).

A depth network (``model.output = depth``, the pinhole/KITTI variant) is
evaluated on DEPTH (z), as the KITTI Eigen protocol does: its prediction is
compared with the folder's depth ground truth (a KITTI drive's
proj_depth/groundtruth PNGs as stored; a WoodScape-schema folder's distance
converted with z = distance cos(theta)), inside the Eigen crop
(fdn.evaluation.metrics.eigen_crop_mask of the compared image) and with per-image median
scaling, both on by default for depth (``median_scaling`` / ``eigen_crop`` =
None) and switchable (``--[no-]median-scaling``, ``--[no-]eigen-crop``).

Beside the checkpoint's rows the report has the image-blind baselines of
fdn.evaluation.baselines (the training split's median and per-pixel median distance, scored
on the same frames with the same protocol) and says whether the checkpoint beats
the prior; a checkpoint of a run with ground-truth validation (``<run>/curve.json``)
gets its learning curve drawn (``curve.png``).

Writes ``metrics.json``, ``metrics.md`` (a table next to the paper's WoodScape
rows) and ``pictures/`` (input, prediction, ground truth, relative error).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch.nn.functional as F

from fdn import viz
from fdn.atomic import atomic_write_text, write_json, write_npy
from fdn.checkpoint import load_distance_net, resolve_device
from fdn.data.preprocessing import resample_nearest
from fdn.data.snippets import FrameDataset, sequences_for_split
from fdn.errors import UserError
from fdn.evaluation.baselines import baselines_if_available
from fdn.evaluation.curve import draw_run_curve
from fdn.evaluation.metrics import MetricAccumulator, eigen_crop_mask
from fdn.evaluation.report import PAPER_WOODSCAPE, metrics_markdown
from fdn.inference import predict_frame
from fdn.nn.precision import resolve_precision

__all__ = ["evaluate"]

def _cap_key(cap: float) -> str:
    return f"{cap:g}"


def evaluate(
    checkpoint: str | os.PathLike[str],
    data: str | os.PathLike[str],
    split: str = "test",
    out_dir: str | os.PathLike[str] | None = None,
    caps: Sequence[float] = (80.0, 40.0, 30.0),
    compare_at: str = "gt",
    median_scaling: bool | None = None,
    pictures: int = 8,
    device: str = "auto",
    save_predictions: bool = False,
    max_frames: int = 0,
    eigen_crop: bool | None = None,
    baselines: bool = True,
    precision: str = "float32",
) -> dict[str, Any]:
    """Evaluate ``checkpoint`` on the ``split`` of the dataset (or sequence folder / KITTI drive) ``data``.

    A distance network is compared on distance, a depth network on depth z
    (module docstring). ``median_scaling`` and ``eigen_crop`` default (None) to
    on for a depth network and off for a distance network.
    Returns the dict written to ``out_dir/metrics.json`` (when ``out_dir`` is given).
    ``save_predictions`` also writes ``predictions/<sequence>_<frame>.npy`` (the
    prediction at the comparison resolution, float32 metres). ``precision``: the
    network's (predict_frame: "float32", "bfloat16" or "auto"); "bfloat16" measures
    what mixed precision costs the metrics.
    """
    if compare_at not in ("gt", "network"):
        raise UserError(f"--compare-at must be 'gt' or 'network', got {compare_at!r}")
    dev = resolve_device(device)
    try:
        resolve_precision(precision, dev)
    except ValueError as err:  # unknown, or float16 on CPU: one line naming the value
        raise UserError(f"--precision: {str(err).split(': ', 1)[-1]}") from None
    net, cfg, state = load_distance_net(checkpoint, dev)
    quantity = "depth" if cfg.model.output == "depth" else "distance"
    if median_scaling is None:
        median_scaling = quantity == "depth"
    if eigen_crop is None:
        eigen_crop = quantity == "depth"
    data_cfg = cfg.data
    data_cfg.dataset, data_cfg.sequences = str(data), []
    seqs = sequences_for_split(data_cfg, split)
    frames = FrameDataset(seqs, data_cfg)
    if len(frames) == 0:
        raise UserError(f"{data}: split '{split}' has no frames")
    order = list(range(len(frames)))
    if max_frames and len(order) > max_frames:
        order = [int(i) for i in np.linspace(0, len(order) - 1, max_frames).round()]
    out = Path(out_dir) if out_dir is not None else None
    picture_ids = set(int(i) for i in np.linspace(0, len(order) - 1, min(pictures, len(order))).round()) if pictures else set()
    acc = MetricAccumulator(caps=caps, median_scaling=median_scaling)
    valid_cache: dict[tuple[int, str], np.ndarray] = {}
    ratios: list[float] = []
    evaluated = 0
    for k, idx in enumerate(order):
        item = frames[idx]
        si, frame = frames.items[idx]
        seq = frames.sequences[si]
        name = f"{seq.path.name}/{frame:06d}"
        pred = predict_frame(net, item["image"], item["camera"], cfg, quantity, precision)
        if not item["has_distance"]:
            continue
        depth_full = seq.depth_full(frame) if quantity == "depth" else None
        if compare_at == "gt":
            gt = depth_full if depth_full is not None else item["distance_full"]
            key = (si, "gt")
            if key not in valid_cache:
                c = seq.crop
                cam = seq.folder.camera.cropped(c.x0, c.y0, c.width, c.height) if (c.width, c.height) != (
                    seq.folder.camera.width, seq.folder.camera.height) else seq.folder.camera  # fmt: skip
                valid_cache[key] = cam.pixel_rays("cpu")[1].numpy()
            p = F.interpolate(pred[None, None], size=gt.shape, mode="bilinear", align_corners=False)[0, 0].numpy()
        else:
            gt = (resample_nearest(depth_full, cfg.data.width, cfg.data.height) if depth_full is not None
                  else item["distance"][0].numpy())  # fmt: skip
            key = (si, "net")
            if key not in valid_cache:
                valid_cache[key] = item["camera"].pixel_rays("cpu")[1].numpy()
            p = pred.numpy()
        valid = valid_cache[key]
        if eigen_crop:
            valid = valid & eigen_crop_mask(*gt.shape)
        record = acc.add(p, gt, valid=valid, name=name)
        evaluated += 1
        cap0 = max(acc.caps)
        if record.get(cap0) is not None and math.isfinite(record[cap0]["scale"]):
            ratios.append(record[cap0]["scale"])
        if out is not None and save_predictions:
            (out / "predictions").mkdir(parents=True, exist_ok=True)
            write_npy(out / "predictions" / f"{seq.path.name}_{frame:06d}.npy", p.astype(np.float32))
        if out is not None and k in picture_ids:
            img = viz.to_uint8_rgb(item["image"])
            vmax = min(float(max(caps)), cfg.model.max_distance)
            gt_net = (resample_nearest(depth_full, cfg.data.width, cfg.data.height) if depth_full is not None
                      else item["distance"][0].numpy())  # fmt: skip
            pred_net = pred.numpy()
            panel = viz.side_by_side(
                [img, viz.colorize_distance(pred_net, vmax, 0.5), viz.colorize_distance(gt_net, vmax, 0.5),
                 viz.colorize_error(np.where(gt_net > 0, pred_net, 0), gt_net)],
                ["input", "prediction", "ground truth", "rel. error"],
            )  # fmt: skip
            # the distance panels' scale in metres (log, 0.5 m .. vmax)
            viz.save_png(out / "pictures" / f"{seq.path.name}_{frame:06d}.png", viz.with_colorbar(panel, 0.5, vmax))
    if evaluated == 0:
        raise UserError(f"{data}: split '{split}' has no frame with ground truth (distance/*.npy or proj_depth/groundtruth)")
    res = acc.results()
    caps_json = {
        _cap_key(cap): {
            "mean": entry["mean"], "pooled": entry["pooled"], "images": entry["images"],
            "skipped": entry["skipped"], "scale_median": entry["scale_median"], "scale_std": entry["scale_std"],
        }  # fmt: skip
        for cap, entry in res.items()
    }
    result: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "step": state.get("step"),
        "data": str(data),
        "split": split,
        "frames": evaluated,
        "compare_at": compare_at,
        "median_scaling": median_scaling,
        "precision": str(resolve_precision(precision, dev)).removeprefix("torch."),
        "quantity": quantity,
        "eigen_crop": eigen_crop,
        "network_size": [cfg.data.width, cfg.data.height],
        "metrics": {cap: entry["mean"] for cap, entry in caps_json.items()},
        "caps": caps_json,
        "scale_ratio": float(np.median(ratios)) if ratios else None,  # no value (strict JSON has no NaN)
        "per_image": [
            {"name": r["name"], "metrics": {_cap_key(c): m for c, m in r["metrics"].items()}} for r in acc.per_image
        ],
        "paper_woodscape": PAPER_WOODSCAPE,
    }
    if baselines and quantity == "distance" and not median_scaling and compare_at == "gt":
        result["baselines"] = baselines_if_available(cfg, data, split, tuple(caps), max_frames=max_frames)
    curve = Path(checkpoint).resolve().parent.parent / "curve.json"  # <run>/checkpoints/last.pt -> <run>/curve.json
    if out is not None and curve.is_file():
        result["curve_png"] = draw_run_curve(curve, out / "curve.png", cfg, data).name
    if out is not None:
        write_json(out / "metrics.json", result)
        atomic_write_text(out / "metrics.md", metrics_markdown(result))
    return result
