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

import os
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from fdn import viz
from fdn.atomic import atomic_write_text, write_json, write_npy
from fdn.data.preprocessing import resample_nearest
from fdn.data.snippets import FrameDataset, sequences_for_split
from fdn.errors import UserError
from fdn.evaluation.baselines import baselines_if_available
from fdn.evaluation.curve import draw_run_curve
from fdn.evaluation.bands import camera_view
from fdn.evaluation.engine import (EvalFrame, Protocol, caps_json, crop_view, network_predict,
                                   per_image_json, run)  # fmt: skip
from fdn.evaluation.metrics import eigen_crop_mask
from fdn.evaluation.report import PAPER_WOODSCAPE, metrics_markdown
from fdn.data.subsets import evenly_spaced
from fdn.inference import DistancePredictor
from fdn.nn.precision import resolve_precision

__all__ = ["evaluate"]


def _sequence_frames(frames: FrameDataset, order: Sequence[int], quantity: str, compare_at: str, eigen_crop: bool,
                     width: int, height: int) -> Iterator[EvalFrame]:  # fmt: skip
    """The frames of ``order`` with ground truth, as the protocol compares them (module docstring)."""
    fov: dict[tuple[int, str], tuple[np.ndarray, np.ndarray]] = {}  # (field of view, theta) per sequence
    for k, idx in enumerate(order):
        item = frames[idx]
        si, frame = frames.items[idx]
        seq = frames.sequences[si]
        if not item["has_distance"]:
            continue
        depth_full = seq.depth_full(frame) if quantity == "depth" else None
        if compare_at == "gt":
            gt = depth_full if depth_full is not None else item["distance_full"]
            if (si, "gt") not in fov:
                fov[si, "gt"] = crop_view(seq.folder.camera, seq.crop)
            valid, theta = fov[si, "gt"]
        else:
            gt = resample_nearest(depth_full, width, height) if depth_full is not None else item["distance"][0].numpy()
            if (si, "net") not in fov:
                fov[si, "net"] = camera_view(item["camera"])
            valid, theta = fov[si, "net"]
        if eigen_crop:
            valid = valid & eigen_crop_mask(*gt.shape)
        moving = seq.moving_full(frame)
        if moving is not None and compare_at != "gt":
            moving = resample_nearest(moving.astype(np.float32), width, height) > 0.5
        yield EvalFrame(f"{seq.path.name}/{frame:06d}", item["image"], item["camera"], gt, valid, theta=theta,
                        meta=(k, item, seq, frame), moving=moving)  # fmt: skip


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
    network's (fdn.inference.DistancePredictor: "float32", "bfloat16" or "auto");
    "bfloat16" measures what mixed precision costs the metrics.
    """
    if compare_at not in ("gt", "network"):
        raise UserError(f"--compare-at must be 'gt' or 'network', got {compare_at!r}")
    predictor = DistancePredictor.from_checkpoint(checkpoint, device, precision)
    try:
        dtype = resolve_precision(precision, predictor.device)
    except ValueError as err:  # unknown, or float16 on CPU: one line naming the value
        raise UserError(f"--precision: {str(err).split(': ', 1)[-1]}") from None
    cfg, state = predictor.cfg, predictor.state
    quantity = "depth" if cfg.model.output == "depth" else "distance"
    if median_scaling is None:
        median_scaling = quantity == "depth"
    if eigen_crop is None:
        eigen_crop = quantity == "depth"
    data_cfg = cfg.data
    data_cfg.dataset, data_cfg.sequences = str(data), []
    frames = FrameDataset(sequences_for_split(data_cfg, split), data_cfg)
    if len(frames) == 0:
        raise UserError(f"{data}: split '{split}' has no frames")
    order = evenly_spaced(len(frames), max_frames)
    out = Path(out_dir) if out_dir is not None else None
    picture_ids = set(evenly_spaced(len(order), min(pictures, len(order)))) if pictures else set()
    protocol = Protocol("fisheye " + quantity, quantity, "bilinear" if compare_at == "gt" else "none", tuple(caps),
                        median_scaling)  # fmt: skip
    vmax = min(float(max(caps)), cfg.model.max_distance)

    def on_frame(frame: EvalFrame, pred: Any, compared: np.ndarray) -> None:
        k, item, seq, index = frame.meta
        stem = f"{seq.path.name}_{index:06d}"
        if out is not None and save_predictions:
            write_npy(out / "predictions" / f"{stem}.npy", compared.astype(np.float32))
        if out is not None and k in picture_ids:
            if compare_at == "gt":  # the recorded crop, at the ground truth's resolution
                c = seq.crop
                rgb = seq.folder.rgb(index)[c.y0 : c.y0 + c.height, c.x0 : c.x0 + c.width]
            else:
                rgb = viz.to_uint8_rgb(item["image"])
            panel = viz.error_panel(rgb, compared, frame.gt, frame.valid, vmax, cap=protocol.band_cap or max(caps))
            viz.save_png(out / "pictures" / f"{stem}.png", panel)

    tally = run(network_predict(predictor, quantity),
                _sequence_frames(frames, order, quantity, compare_at, eigen_crop, cfg.data.width, cfg.data.height),
                protocol, on_frame=on_frame)  # fmt: skip
    if tally.frames == 0:
        raise UserError(f"{data}: split '{split}' has no frame with ground truth (distance/*.npy or proj_depth/groundtruth)")
    caps_entries = caps_json(tally.accumulator)
    result: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "step": state.get("step"),
        "data": str(data),
        "split": split,
        "frames": tally.frames,
        "compare_at": compare_at,
        "median_scaling": median_scaling,
        "precision": str(dtype).removeprefix("torch."),
        "quantity": quantity,
        "eigen_crop": eigen_crop,
        "network_size": [cfg.data.width, cfg.data.height],
        "metrics": {cap: entry["mean"] for cap, entry in caps_entries.items()},
        "caps": caps_entries,
        "scale_ratio": tally.scale_ratio,  # None without a value (strict JSON has no NaN)
        "bands": tally.bands.results() if tally.bands is not None else None,
        "per_image": per_image_json(tally.accumulator),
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
