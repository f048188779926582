"""Distance / depth evaluation metrics (Eigen et al. 2014), as fixed in CONVENTIONS.md.

Pixels evaluated: ground truth finite and in (min_distance, cap] (0 = no
surface is excluded), and an optional ``valid`` mask true. Predictions are
clamped to [min_distance, cap]. Fisheye distance is metric: no median scaling
(``median_scale`` reports gt/pred as a scale check). The pinhole/KITTI
protocol scales each image by its median ratio first (``median_scaled``) and
uses ``eigen_crop_mask``.

Inputs may be numpy arrays or torch tensors of any (equal) shape; everything
is computed in float64 numpy. An empty pixel selection raises ``ValueError``
(``EmptySelectionError``); ``MetricAccumulator`` catches it and counts the
image as skipped for that cap.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "METRIC_NAMES",
    "MIN_DISTANCE",
    "check_caps",
    "EmptySelectionError",
    "MetricAccumulator",
    "distance_metrics",
    "eigen_crop_mask",
    "evaluation_mask",
    "median_scale",
    "median_scaled",
]

#: Ground truth at or below this (metres) is never evaluated (0 = no surface, e.g. sky).
MIN_DISTANCE = 1e-3


def check_caps(caps: Sequence[float]) -> list[float]:
    """The caps as floats, or ValueError naming the first bad one: finite and > MIN_DISTANCE.

    A cap at or below the minimum distance selects no pixel, and NaN selects none either
    (every comparison is false): both would evaluate for minutes and report nothing.
    """
    out = []
    for cap in caps:
        value = float(cap)
        if not (math.isfinite(value) and value > MIN_DISTANCE):
            raise ValueError(f"{cap!r} m: a cap must be a finite distance > {MIN_DISTANCE:g} m "
                             "(the minimum distance evaluated)")  # fmt: skip
        out.append(value)
    if not out:
        raise ValueError("no cap given")
    return out

#: Metric keys in the paper's column order.
METRIC_NAMES: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


class EmptySelectionError(ValueError):
    """No pixel satisfies the evaluation selection."""


def _to_numpy(name: str, x: Any) -> np.ndarray:
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # torch tensor, without importing torch
        x = x.detach().cpu().double().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"fdn.evaluation.metrics: {name} is not numeric ({type(x).__name__})") from exc


def _to_bool(name: str, x: Any) -> np.ndarray:
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    return np.asarray(x) != 0


def _match(name: str, x: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    if x.shape == shape:
        return x
    if x.size == math.prod(shape) and np.squeeze(x).shape == tuple(d for d in shape if d != 1):
        return x.reshape(shape)  # e.g. [1, 1, H, W] against [H, W]
    raise ValueError(f"fdn.evaluation.metrics: {name} has shape {x.shape}, ground truth has {shape}")


def evaluation_mask(gt: Any, cap: float, min_distance: float = MIN_DISTANCE, valid: Any = None) -> np.ndarray:
    """Bool mask of the evaluated pixels: gt finite, min_distance < gt <= cap, valid."""
    gt_np = _to_numpy("gt", gt)
    if not (cap > min_distance > 0):
        raise ValueError(f"fdn.evaluation.metrics: need cap > min_distance > 0, got cap={cap}, min_distance={min_distance}")
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt_np) & (gt_np > min_distance) & (gt_np <= cap)
    if valid is not None:
        mask &= _match("valid", _to_bool("valid", valid), gt_np.shape)
    return mask


def _select(pred: Any, gt: Any, cap: float, min_distance: float, valid: Any) -> tuple[np.ndarray, np.ndarray]:
    gt_np = _to_numpy("gt", gt)
    pred_np = _match("pred", _to_numpy("pred", pred), gt_np.shape)
    mask = evaluation_mask(gt_np, cap, min_distance, valid)
    if not mask.any():
        raise EmptySelectionError(
            f"fdn.evaluation.metrics: no ground-truth pixel in ({min_distance}, {cap}] "
            f"(of {gt_np.size}; valid mask {'given' if valid is not None else 'none'})"
        )
    p, g = pred_np[mask], gt_np[mask]
    if np.isnan(p).any():
        raise ValueError(f"fdn.evaluation.metrics: pred has {int(np.isnan(p).sum())} NaN values at evaluated pixels")
    return p, g


def _sums(p: np.ndarray, g: np.ndarray) -> dict[str, float]:
    """Per-pixel sums from which both per-image and pooled metrics follow."""
    diff = g - p
    ratio = np.maximum(g / p, p / g)
    log_diff = np.log(g) - np.log(p)
    return {
        "abs_rel": float(np.sum(np.abs(diff) / g)),
        "sq_rel": float(np.sum(diff * diff / g)),
        "sq_err": float(np.sum(diff * diff)),
        "sq_log_err": float(np.sum(log_diff * log_diff)),
        "a1": float(np.sum(ratio < 1.25)),
        "a2": float(np.sum(ratio < 1.25**2)),
        "a3": float(np.sum(ratio < 1.25**3)),
        "count": float(g.size),
    }


def _from_sums(s: dict[str, float]) -> dict[str, float]:
    n = s["count"]
    return {
        "abs_rel": s["abs_rel"] / n,
        "sq_rel": s["sq_rel"] / n,
        "rmse": math.sqrt(s["sq_err"] / n),
        "rmse_log": math.sqrt(s["sq_log_err"] / n),
        "a1": s["a1"] / n,
        "a2": s["a2"] / n,
        "a3": s["a3"] / n,
        "count": int(n),
    }


def distance_metrics(
    pred: Any,
    gt: Any,
    cap: float,
    min_distance: float = MIN_DISTANCE,
    valid: Any = None,
) -> dict[str, float]:
    """Eigen metrics of one prediction against ground truth (metres).

    Over pixels with gt finite in (min_distance, cap] and ``valid`` true, with
    pred clamped to [min_distance, cap], no median scaling:
    abs_rel = mean |g - p| / g, sq_rel = mean (g - p)^2 / g,
    rmse = sqrt(mean (g - p)^2), rmse_log = sqrt(mean (log g - log p)^2),
    a_k = fraction with max(g/p, p/g) < 1.25^k; ``count`` = number of pixels.
    Raises ``EmptySelectionError`` (a ValueError) when no pixel is selected
    and ValueError for NaN predictions at selected pixels.
    """
    p, g = _select(pred, gt, cap, min_distance, valid)
    p = np.clip(p, min_distance, cap)
    return _from_sums(_sums(p, g))


def median_scale(pred: Any, gt: Any, cap: float = 80.0, min_distance: float = MIN_DISTANCE, valid: Any = None) -> float:
    """median(gt / pred) over the evaluated pixels (raw, unclamped predictions).

    1 for a metrically correct prediction; k for pred = gt / k. Raises
    ValueError for non-positive or non-finite predictions at those pixels.
    """
    p, g = _select(pred, gt, cap, min_distance, valid)
    if not (np.isfinite(p).all() and (p > 0).all()):
        raise ValueError("fdn.evaluation.metrics.median_scale: pred must be finite and > 0 at evaluated pixels")
    return float(np.median(g / p))


def median_scaled(pred: Any, gt: Any, cap: float = 80.0, min_distance: float = MIN_DISTANCE, valid: Any = None) -> Any:
    """``pred * median_scale(pred, gt, ...)``, same type (numpy / torch) as ``pred``.

    The per-image median scaling of the pinhole/KITTI protocol (monodepth2),
    applied before ``distance_metrics`` clamps the prediction.
    """
    return pred * median_scale(pred, gt, cap, min_distance, valid)


def eigen_crop_mask(height: int, width: int) -> np.ndarray:
    """Bool ``[H, W]`` crop of Garg/Eigen used on KITTI (as monodepth2).

    Rows [0.40810811 H, 0.99189189 H), columns [0.03594771 W, 0.96405229 W).
    """
    mask = np.zeros((height, width), dtype=bool)
    r0, r1 = int(0.40810811 * height), int(0.99189189 * height)
    c0, c1 = int(0.03594771 * width), int(0.96405229 * width)
    mask[r0:r1, c0:c1] = True
    return mask


class MetricAccumulator:
    """Per-image metrics and their aggregates for several caps at once.

    For each cap: ``mean`` = mean over images of the per-image metrics (the
    Eigen protocol, as reported in the paper) and ``pooled`` = metrics over all
    evaluated pixels of all images together. Images without any evaluated pixel
    for a cap are skipped for that cap and counted. ``median_scaling=True``
    applies per-image median scaling (KITTI protocol, ratio computed on each
    cap's own pixels); in every case the per-image ratio median(gt/pred) is
    recorded (``scale_median``, ``scale_std`` in ``results()``).
    """

    def __init__(
        self,
        caps: Sequence[float] = (80.0, 40.0, 30.0),
        min_distance: float = MIN_DISTANCE,
        median_scaling: bool = False,
    ) -> None:
        if len(caps) == 0:
            raise ValueError("fdn.evaluation.metrics.MetricAccumulator: caps is empty")
        for cap in caps:
            if not cap > min_distance > 0:
                raise ValueError(f"fdn.evaluation.metrics.MetricAccumulator: need cap > min_distance > 0, got {cap}")
        self.caps = tuple(float(c) for c in caps)
        self.min_distance = float(min_distance)
        self.median_scaling = bool(median_scaling)
        self.per_image: list[dict[str, Any]] = []
        self._sums = {cap: dict.fromkeys(("abs_rel", "sq_rel", "sq_err", "sq_log_err", "a1", "a2", "a3", "count"), 0.0)
                      for cap in self.caps}
        self._images: dict[float, list[dict[str, float]]] = {cap: [] for cap in self.caps}
        self._ratios: dict[float, list[float]] = {cap: [] for cap in self.caps}
        self._skipped = dict.fromkeys(self.caps, 0)

    def add(self, pred: Any, gt: Any, valid: Any = None, name: str | None = None) -> dict[float, dict[str, float] | None]:
        """Evaluate one image; returns {cap: metrics, or None if skipped}."""
        record: dict[float, dict[str, float] | None] = {}
        for cap in self.caps:
            try:
                p, g = _select(pred, gt, cap, self.min_distance, valid)
            except EmptySelectionError:
                self._skipped[cap] += 1
                record[cap] = None
                continue
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = float(np.median(g / p)) if (p > 0).all() and np.isfinite(p).all() else float("nan")
            if self.median_scaling:
                if not math.isfinite(ratio):
                    raise ValueError("fdn.evaluation.metrics: median scaling needs finite pred > 0 at evaluated pixels")
                p = p * ratio
            p = np.clip(p, self.min_distance, cap)
            sums = _sums(p, g)
            for key, value in sums.items():
                self._sums[cap][key] += value
            metrics = _from_sums(sums)
            metrics["scale"] = ratio
            self._images[cap].append(metrics)
            self._ratios[cap].append(ratio)
            record[cap] = metrics
        self.per_image.append({"name": name, "metrics": record})
        return record

    def __len__(self) -> int:
        return len(self.per_image)

    def results(self) -> dict[float, dict[str, Any]]:
        """{cap: {"mean": {...}, "pooled": {...}, "images", "skipped", "scale_median", "scale_std"}}.

        ``mean``/``pooled`` are None for a cap with no evaluated image.
        """
        out: dict[float, dict[str, Any]] = {}
        for cap in self.caps:
            images = self._images[cap]
            entry: dict[str, Any] = {"images": len(images), "skipped": self._skipped[cap]}
            if images:
                entry["mean"] = {k: float(np.mean([m[k] for m in images])) for k in METRIC_NAMES}
                entry["mean"]["count"] = int(self._sums[cap]["count"])
                entry["pooled"] = _from_sums(self._sums[cap])
                ratios = np.asarray(self._ratios[cap])
                entry["scale_median"] = float(np.median(ratios))
                entry["scale_std"] = float(np.std(ratios / np.median(ratios)))
            else:
                entry["mean"] = entry["pooled"] = None
                entry["scale_median"] = entry["scale_std"] = None  # no value (strict JSON has no NaN)
            out[cap] = entry
        return out
