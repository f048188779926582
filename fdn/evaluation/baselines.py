"""Image-blind baselines: what a distance network must beat to show it reads the image.

Two predictors that never look at the test image, fitted on the ground truth of
the *training* split with exactly the preprocessing of training and evaluation
(``data.crop`` scaled to the recording, then the nearest-neighbour resample of
the ground truth to the network size, ``fdn.data.snippets.FrameDataset``):

* **constant**: the median of every valid ground-truth distance of every
  training frame (one number, metres);
* **prior**: the per-pixel median over the training frames, ``[h, w]`` at the
  network resolution (for each pixel, the median of that pixel's valid ground
  truth; pixels that never have one, e.g. the sky, get the constant).

A baseline is evaluated like a network: :class:`BaselineNet` returns its map for
every input image in DistanceNet's output format (``{0: [B, 1, h, w]}``), so the
evaluation upsamples it to the ground truth's resolution and selects the pixels
exactly as it does for a trained model. On a fixed camera rig and similar
streets the prior is strong (road below, buildings to the sides): a model that
does not beat it has not learnt to read distance from the image.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from fdn.config import Config
from fdn.data.snippets import FrameDataset, sequences_for_split
from fdn.errors import UserError
from fdn.evaluation.validation import HeldOutFrames

__all__ = ["Baselines", "BaselineNet", "median_maps", "fit_baselines", "evaluate_baselines", "describe", "BASELINE_NAMES",
           "baselines_if_available"]

#: Row titles of the baselines in metrics tables.
BASELINE_NAMES: dict[str, str] = {
    "constant": "Constant (training median)",
    "prior": "Per-pixel prior (image-blind)",
}


def median_maps(distances: np.ndarray, max_distance: float = np.inf) -> tuple[float, np.ndarray]:
    """The constant median and the per-pixel median map of a stack of ground-truth maps.

    distances: float [F, h, w] metres, 0 / non-finite = no ground truth (values above
    ``max_distance`` are ignored too). Returns (median of every valid value, float32
    [h, w] per-pixel median over the frames where that pixel is valid; the constant
    where it never is). Raises ValueError when no value is valid.
    """
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 3:
        raise ValueError(f"fdn.evaluation.baselines.median_maps: expected [F, h, w], got shape {d.shape}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0) & (d <= max_distance)
    if not valid.any():
        raise ValueError("fdn.evaluation.baselines.median_maps: no valid ground-truth value")
    constant = float(np.median(d[valid]))
    masked = np.where(valid, d, np.nan)
    seen = valid.any(axis=0)
    prior = np.full(d.shape[1:], constant, dtype=np.float64)
    # nanmedian over frames, only where a pixel has at least one value (no all-NaN warning)
    prior[seen] = np.nanmedian(masked[:, seen], axis=0)
    return constant, prior.astype(np.float32)


@dataclass
class Baselines:
    """The fitted image-blind predictors (see the module docstring)."""

    constant: float  # metres
    prior: np.ndarray  # float32 [h, w] metres, network resolution
    frames: int  # training frames with ground truth they were fitted on
    split: str = "train"

    def map(self, name: str) -> np.ndarray:
        """float32 [h, w]: the prediction of baseline ``name`` ("constant" or "prior")."""
        if name == "constant":
            return np.full(self.prior.shape, self.constant, dtype=np.float32)
        if name == "prior":
            return self.prior
        raise ValueError(f"fdn.evaluation.baselines: unknown baseline {name!r} (have {sorted(BASELINE_NAMES)})")

    def net(self, name: str) -> "BaselineNet":
        return BaselineNet(self.map(name))


class BaselineNet(nn.Module):
    """A fixed map in DistanceNet's output format: forward(image [B, 3, h, w]) -> {0: [B, 1, h, w]}.

    The image is only used for its batch size, device and (checked) size.
    """

    def __init__(self, distance_map: np.ndarray) -> None:
        super().__init__()
        m = torch.as_tensor(np.asarray(distance_map, dtype=np.float32))
        if m.dim() != 2:
            raise ValueError(f"fdn.evaluation.baselines.BaselineNet: expected an [h, w] map, got shape {tuple(m.shape)}")
        self.register_buffer("distance_map", m)

    def forward(self, image: Tensor) -> dict[int, Tensor]:
        if image.shape[-2:] != self.distance_map.shape:
            raise ValueError(f"fdn.evaluation.baselines.BaselineNet: image is {tuple(image.shape[-2:])}, "
                             f"the map {tuple(self.distance_map.shape)}")  # fmt: skip
        return {0: self.distance_map.to(image.device).expand(image.shape[0], 1, *self.distance_map.shape)}


def fit_baselines(cfg: Config, data: str | Path | None = None, split: str | None = None) -> Baselines:
    """Fit both baselines on the ground truth of ``split`` (default data.split) of ``data`` (default data.dataset).

    Uses the configuration's crop and network size, so the maps match what
    DistanceNet predicts for the same configuration. Ground truth beyond
    ``model.max_distance`` (what the network cannot output) is ignored.
    """
    import copy

    data_cfg = copy.deepcopy(cfg.data)
    if data is not None:
        data_cfg.dataset, data_cfg.sequences = str(data), []
    split = split or data_cfg.split
    frames = FrameDataset(sequences_for_split(data_cfg, split), data_cfg)
    maps = []
    for si, frame in frames.items:
        d = frames.sequences[si].distance(frame, data_cfg.width, data_cfg.height)
        if d is not None:
            maps.append(d[0].numpy())
    if not maps:
        raise UserError(f"{data_cfg.dataset or data_cfg.sequences}: split '{split}' has no ground-truth distance "
                        "to fit the baselines on")  # fmt: skip
    constant, prior = median_maps(np.stack(maps), cfg.model.max_distance)
    return Baselines(constant=constant, prior=prior, frames=len(maps), split=split)


def describe(b: Baselines) -> dict[str, Any]:
    """JSON-able summary (no maps): constant, prior statistics, frames."""
    return {"constant_m": b.constant, "prior_median_m": float(np.median(b.prior)), "frames": b.frames,
            "split": b.split, "size": [int(b.prior.shape[1]), int(b.prior.shape[0])]}  # fmt: skip


def evaluate_baselines(cfg: Config, data: str | Path | None = None, split: str = "test",
                       caps: tuple[float, ...] = (80.0, 40.0, 30.0), train_split: str | None = None,
                       max_frames: int = 0, fit_data: str | Path | None = None) -> dict[str, Any]:  # fmt: skip
    """Fit the baselines on ``train_split`` and score them on ``split`` as ``fdn eval`` scores a model.

    ``fit_data``: fit on ``train_split`` of this dataset instead of ``data``'s (a test set of
    fresh scenes has no training split: its baselines are the training set's).

    Returns {"constant": {"metrics": {cap: ...}, "scale": {...}, "bands": {...}}, "prior": {...}, "fit": describe(...)}.
    The comparison is fdn.evaluation.validation.HeldOutFrames (same crop, upsampling, pixel
    selection and metrics as fdn.evaluation.evaluate; tests/test_validation.py checks it).
    """

    fitted = fit_baselines(cfg, data if fit_data is None else fit_data, train_split)
    frames = HeldOutFrames(cfg, data, split=split, max_frames=max_frames, caps=caps)
    out: dict[str, Any] = {"fit": describe(fitted)}
    for name in BASELINE_NAMES:
        res = frames.evaluate(fitted.net(name))
        out[name] = {"metrics": res["metrics"], "scale": res["scale"], "bands": res["bands"], "frames": res["frames"]}
    return out


def baselines_if_available(cfg: Config, data: str | Path, split: str, caps: tuple[float, ...] = (80.0, 40.0, 30.0),
                           max_frames: int = 0) -> dict[str, Any] | None:  # fmt: skip
    """:func:`evaluate_baselines`, or None when ``data`` has no training split with ground truth to fit them on."""
    try:
        return evaluate_baselines(cfg, data, split, tuple(caps), max_frames=max_frames)
    except (UserError, ValueError):
        return None
