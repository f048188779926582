"""The one evaluation loop: predict, bring to the ground truth, select the pixels, accumulate.

Every protocol of fdn is this loop over frames of its own source:

* ``fdn eval`` on a dataset, sequence folder or KITTI drive (fdn.evaluation.evaluate),
* the rendered WoodScape release, per camera (fdn.evaluation.release),
* held-out validation while training and the image-blind baselines
  (fdn.evaluation.validation),
* the KITTI test splits as released, monodepth2's protocol (fdn.evaluation.kitti_eigen).

A source yields :class:`EvalFrame` items (the network input and camera, the
ground truth at its own resolution, the pixels to score); :func:`run` predicts
them in batches through one ``predict`` function (:func:`network_predict` wraps a
fdn.inference.DistancePredictor), resamples each prediction as the
:class:`Protocol` says and adds it to an accumulator (fdn.evaluation.metrics.
MetricAccumulator, or the protocol's own, e.g. KITTI's per-image scorer), to the error
bands (fdn.evaluation.bands: distance, image rows, incidence angle) and to the
accumulator of the frame's group (the release's cameras). ``on_frame`` sees each
frame with its prediction (pictures, saved predictions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Protocol as _Interface, Sequence

import cv2
import numpy as np
import torch

from fdn.data.preprocessing import CropBox, network_camera
from fdn.evaluation.bands import BandAccumulator, camera_view
from fdn.evaluation.metrics import MetricAccumulator
from fdn.inference import DistancePredictor, upsample

__all__ = ["Accumulator", "EvalFrame", "EvaluationRun", "Protocol", "caps_json", "crop_view",
           "network_predict", "per_image_json", "run"]


@dataclass
class EvalFrame:
    """One frame to score.

    image: [3, h, w] network input in [0, 1] (None where ``predict`` reads the
    source's item itself); camera: its network camera (converts a depth network's
    output); gt: [H, W] ground truth (distance or depth, as the
    protocol compares; 0 or non-finite = none) at its own resolution; valid: [H, W]
    bool pixels that may be scored (field of view, Eigen crop; None = all); group:
    the per-group table it also counts in (None = none); theta: [H, W] angle of
    incidence in degrees (fdn.evaluation.bands; None: no incidence bands for this
    frame); moving: [H, W] bool, the pixels of moving objects (the sequence's motion
    mask; None: none recorded, no motion bands for this frame); meta: what the caller's
    hooks need (the source's item).
    """

    name: str
    image: torch.Tensor | None
    camera: Any
    gt: np.ndarray
    valid: np.ndarray | None = None
    group: str | None = None
    theta: np.ndarray | None = None
    meta: Any = None
    moving: np.ndarray | None = None


@dataclass(frozen=True)
class Protocol:
    """How predictions are compared with the ground truth.

    quantity: "distance" (fisheye) or "depth" (pinhole / KITTI): what the network's
    output is converted to. resample: "bilinear" (the prediction upsampled on pixel
    centres to the ground truth's size, fdn.inference.upsample), "inverse" (its
    inverse resized with OpenCV and inverted back, as monodepth2 resizes
    disparities) or "none" (the ground truth is already at the network size).
    caps, median_scaling: fdn.evaluation.metrics.MetricAccumulator's. band_cap: the cap
    of the error bands (fdn.evaluation.bands; None: no bands). Bands are of the metric
    (unscaled) prediction, so a median-scaled protocol has none.
    """

    name: str
    quantity: str = "distance"
    resample: str = "bilinear"
    caps: tuple[float, ...] = (80.0, 40.0, 30.0)
    median_scaling: bool = False
    band_cap: float | None = 40.0

    def __post_init__(self) -> None:
        if self.quantity not in ("distance", "depth"):
            raise ValueError(f"Protocol {self.name}: quantity must be 'distance' or 'depth', got {self.quantity!r}")
        if self.resample not in ("bilinear", "inverse", "none"):
            raise ValueError(f"Protocol {self.name}: resample must be 'bilinear', 'inverse' or 'none', got {self.resample!r}")

    @property
    def has_bands(self) -> bool:
        return self.band_cap is not None and not self.median_scaling

    def compared(self, pred: torch.Tensor | np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """A prediction [h, w] at the resolution it is scored at, ``shape`` = the ground truth's."""
        if self.resample == "bilinear":
            return upsample(pred, shape)
        p = np.asarray(pred.cpu() if isinstance(pred, torch.Tensor) else pred, dtype=np.float32)
        if self.resample == "none":
            if p.shape != tuple(shape):
                raise ValueError(f"Protocol {self.name}: prediction {p.shape} is not at the ground truth's size {shape}")
            return p
        if not (np.isfinite(p).all() and (p > 0).all()):
            raise ValueError("the prediction has non-positive or non-finite depths")
        return 1.0 / cv2.resize(1.0 / p, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


class Accumulator(_Interface):
    """What :func:`run` adds frames to: fdn.evaluation.metrics.MetricAccumulator's interface."""

    def add(self, pred: Any, gt: Any, valid: Any = None, name: str | None = None) -> dict[float, Any]: ...


@dataclass
class EvaluationRun:
    """What :func:`run` returns: the accumulator, one per group, the error bands, the scale ratios, the frames."""

    accumulator: Any
    bands: BandAccumulator | None = None
    groups: dict[str, Any] = field(default_factory=dict)
    ratios: list[float] = field(default_factory=list)
    frames: int = 0

    @property
    def scale_ratio(self) -> float | None:
        """Median over frames of median(gt / pred) at the largest cap (None without a finite one)."""
        return float(np.median(self.ratios)) if self.ratios else None


def network_predict(predictor: DistancePredictor, quantity: str) -> Callable[[Sequence[EvalFrame]], list[torch.Tensor]]:
    """The ``predict`` of :func:`run` for a network: one batched call of ``predictor`` per batch of frames."""

    def predict(frames: Sequence[EvalFrame]) -> list[torch.Tensor]:
        pred = predictor.predict(torch.stack([f.image for f in frames]), [f.camera for f in frames], quantity)
        return [p[0].cpu() for p in pred]

    return predict


def run(
    predict: Callable[[Sequence[EvalFrame]], Sequence[Any]],
    frames: Iterable[EvalFrame],
    protocol: Protocol,
    batch_size: int = 1,
    accumulator: Callable[[], Any] | None = None,
    on_frame: Callable[[EvalFrame, Any, np.ndarray], None] | None = None,
) -> EvaluationRun:
    """Score every frame: ``predict(batch)`` -> one [h, w] prediction per frame, compared as ``protocol`` says.

    Frames are predicted ``batch_size`` at a time (consecutive frames of one image
    size); ``accumulator()`` makes the accumulators (default: MetricAccumulator of
    the protocol's caps and median scaling); ``on_frame(frame, prediction,
    compared)`` is called after each frame is scored.
    """
    make = accumulator or (lambda: MetricAccumulator(caps=protocol.caps, median_scaling=protocol.median_scaling))
    result = EvaluationRun(make(), BandAccumulator(protocol.band_cap) if protocol.has_bands else None)
    top = max(protocol.caps)

    def score(batch: list[EvalFrame]) -> None:
        for frame, pred in zip(batch, predict(batch)):
            try:
                compared = protocol.compared(pred, frame.gt.shape)
            except ValueError as err:
                raise ValueError(f"{frame.name}: {err}") from None
            record = result.accumulator.add(compared, frame.gt, valid=frame.valid, name=frame.name)
            if result.bands is not None:
                try:
                    result.bands.add(compared, frame.gt, frame.valid, frame.theta, frame.moving)
                except ValueError as err:  # e.g. a motion mask of another size than the ground truth
                    raise ValueError(f"{frame.name}: {err}") from None
            if frame.group is not None:
                result.groups.setdefault(frame.group, make()).add(compared, frame.gt, valid=frame.valid, name=frame.name)
            entry = record.get(top) if isinstance(record, dict) else None
            if entry is not None and math.isfinite(entry["scale"]):
                result.ratios.append(entry["scale"])
            result.frames += 1
            if on_frame is not None:
                on_frame(frame, pred, compared)

    batch: list[EvalFrame] = []
    for frame in frames:
        if batch and (len(batch) >= batch_size or _shape(batch[0]) != _shape(frame)):
            score(batch)
            batch = []
        batch.append(frame)
    if batch:
        score(batch)
    return result


def _shape(frame: EvalFrame) -> tuple[int, ...] | None:
    return None if frame.image is None else tuple(frame.image.shape)


def crop_view(camera: Any, crop: CropBox) -> tuple[np.ndarray, np.ndarray]:
    """The crop's pixels (at the recorded resolution) inside the field of view, [crop.height, crop.width] bool,
    and their angle of incidence in degrees (NaN outside): fdn.evaluation.bands.camera_view of the cropped camera."""
    return camera_view(network_camera(camera, crop, crop.width, crop.height))


def caps_json(acc: MetricAccumulator) -> dict[str, dict[str, Any]]:
    """{"80": {"mean", "pooled", "images", "skipped", "scale_median", "scale_std"}, ...} of an accumulator."""
    keys = ("mean", "pooled", "images", "skipped", "scale_median", "scale_std")
    return {f"{cap:g}": {k: entry.get(k) for k in keys} for cap, entry in acc.results().items()}


def per_image_json(acc: MetricAccumulator) -> list[dict[str, Any]]:
    """[{"name", "metrics": {"80": ..., ...}}] of an accumulator's images."""
    return [{"name": r["name"], "metrics": {f"{c:g}": m for c, m in r["metrics"].items()}} for r in acc.per_image]
