"""Ground-truth validation while training: a fixed held-out subset, evaluated every K steps.

The loss never reads ground truth; this module does, for the learning curve only
(``fdn.evaluation.curve``). Two held-out sets, loaded once:

* :class:`HeldOutFrames`: evenly spaced frames of a split, preprocessed exactly as
  ``fdn.evaluation.evaluate`` does (crop, resize; the prediction at full network resolution
  upsampled bilinearly to the cropped ground truth, pixels with ground truth inside
  the camera's field of view, Eigen metrics with predictions clamped to [1e-3, cap],
  no median scaling). ``evaluate(net)`` gives the same numbers ``fdn eval`` gives on
  those frames (tests/test_metrics.py checks it).
* :class:`HeldOutSnippets`: snippets of a split with ground-truth relative poses;
  ``pose_errors(T_pred, T_gt)`` compares a pose estimate with them.

Pose errors (:func:`rotation_error_deg`, :func:`translation_angle_deg`): the angle
of R_pred^T R_gt, and the angle between the predicted and true translation
directions, both in degrees; ``translation_ratio`` = |t_pred| / |t_gt| checks the
speed-based scale.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from fdn.config import Config
from fdn.data.snippets import FrameDataset, SnippetDataset, collate_snippets, sequences_for_split
from fdn.data.subsets import evenly_spaced
from fdn.errors import UserError
from fdn.evaluation.bands import error_breakdown
from fdn.evaluation.engine import EvalFrame, Protocol, crop_view, network_predict, run
from fdn.inference import DistancePredictor, upsample

__all__ = [
    "HeldOutFrames",
    "HeldOutSnippets",
    "rotation_error_deg",
    "translation_angle_deg",
    "pose_errors",
]


def rotation_error_deg(R_pred: Tensor, R_gt: Tensor) -> Tensor:
    """Angle of R_pred^T R_gt in degrees: [..., 3, 3] x2 -> [...].

    atan2(|axis part|, cos part) rather than arccos((trace - 1) / 2): frame-to-frame
    rotations are ~0.1 degree, and in float32 matrices the cosine of such angles
    rounds to 1, while the skew-symmetric part still holds them.
    """
    rel = R_pred.transpose(-1, -2) @ R_gt
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    skew = torch.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0],
                        rel[..., 1, 0] - rel[..., 0, 1]], -1)  # fmt: skip
    return torch.rad2deg(torch.atan2(skew.norm(dim=-1) / 2.0, cos))


def translation_angle_deg(t_pred: Tensor, t_gt: Tensor, eps: float = 1e-12) -> Tensor:
    """Angle between two translation directions in degrees: [..., 3] x2 -> [...] (0 for either zero)."""
    cos = (t_pred * t_gt).sum(-1) / (t_pred.norm(dim=-1) * t_gt.norm(dim=-1)).clamp_min(eps)
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


def pose_errors(T_pred: Tensor, T_gt: Tensor) -> dict[str, float]:
    """Mean errors of [..., 4, 4] predicted vs true rigid transforms.

    Returns {"rotation_deg", "translation_deg" (direction), "translation_ratio"
    (median |t_pred| / |t_gt|), "pairs"}.
    """
    T_pred, T_gt = T_pred.detach().double().reshape(-1, 4, 4), T_gt.detach().double().reshape(-1, 4, 4)
    rot = rotation_error_deg(T_pred[:, :3, :3], T_gt[:, :3, :3])
    tp, tg = T_pred[:, :3, 3], T_gt[:, :3, 3]
    ang = translation_angle_deg(tp, tg)
    ratio = tp.norm(dim=-1) / tg.norm(dim=-1).clamp_min(1e-12)
    return {"rotation_deg": float(rot.mean()), "translation_deg": float(ang.mean()),
            "translation_ratio": float(ratio.median()), "pairs": int(rot.numel())}  # fmt: skip


def _data_cfg(cfg: Config, data: str | Path | None) -> Any:
    data_cfg = copy.deepcopy(cfg.data)
    if data is not None:
        data_cfg.dataset, data_cfg.sequences = str(data), []
    return data_cfg


class HeldOutFrames:
    """A fixed subset of a split's frames with ground truth, in memory, evaluated as ``fdn eval`` does.

    Args:
        cfg: the training configuration (crop, network size, output kind).
        data: dataset folder (default: cfg.data.dataset).
        split: which split (the training split is refused: it would not be held out).
        max_frames: evenly spaced subset of the split's frames (0 = all).
        caps: distance caps in metres (the JSON records all; 40 m is the headline).
    """

    def __init__(self, cfg: Config, data: str | Path | None = None, split: str = "val", max_frames: int = 0,
                 caps: Sequence[float] = (80.0, 40.0, 30.0)) -> None:  # fmt: skip
        data_cfg = _data_cfg(cfg, data)
        if split == data_cfg.split:
            raise UserError(f"validation split '{split}' is the training split (data.split): not held out")
        self.cfg, self.split, self.caps = cfg, split, tuple(float(c) for c in caps)
        frames = FrameDataset(sequences_for_split(data_cfg, split), data_cfg)
        order = evenly_spaced(len(frames), max_frames)
        images, self.gt, self.valid, self.theta, self.names, self.cameras = [], [], [], [], [], []
        self.moving: list[np.ndarray | None] = []
        fov: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for idx in order:
            si, frame = frames.items[idx]
            seq = frames.sequences[si]
            gt = seq.distance_full(frame)
            if gt is None:
                continue
            if si not in fov:  # field of view of the cropped recording's camera (as fdn.evaluation.evaluate)
                fov[si] = crop_view(seq.folder.camera, seq.crop)
            images.append(seq.image(frame, data_cfg.width, data_cfg.height))
            self.gt.append(gt)
            self.valid.append(fov[si][0])
            self.theta.append(fov[si][1])
            self.moving.append(seq.moving_full(frame))
            self.names.append(f"{seq.path.name}/{frame:06d}")
            self.cameras.append(seq.camera)
        if not images:
            raise UserError(f"{data_cfg.dataset}: split '{split}' has no frame with ground-truth distance to validate on")
        self.images = torch.stack(images)  # [F, 3, h, w]

    def __len__(self) -> int:
        return len(self.gt)

    def _frames(self) -> list[EvalFrame]:
        return [EvalFrame(name, image, camera, gt, valid, theta=theta, moving=moving)
                for name, image, camera, gt, valid, theta, moving
                in zip(self.names, self.images, self.cameras, self.gt, self.valid, self.theta, self.moving)]  # fmt: skip

    def _predictor(self, net: torch.nn.Module) -> DistancePredictor:
        return DistancePredictor(net, self.cfg.model.output)

    def predict(self, net: torch.nn.Module, batch_size: int = 8) -> list[np.ndarray]:
        """Distance [h, w] at network resolution for every frame (float32 numpy; depth nets converted)."""
        predictor, out = self._predictor(net), []
        for i in range(0, len(self.images), batch_size):
            out += [p[0].cpu().numpy() for p in predictor.predict(self.images[i : i + batch_size],
                                                                  self.cameras[i : i + batch_size], "distance")]  # fmt: skip
        return out

    def predict_upsampled(self, net: torch.nn.Module, batch_size: int = 8) -> list[np.ndarray]:
        """:meth:`predict` upsampled bilinearly to each frame's ground truth [H, W] (as fdn.evaluation.evaluate compares)."""
        return [upsample(p, gt.shape) for p, gt in zip(self.predict(net, batch_size), self.gt)]

    def evaluate(self, net: torch.nn.Module, batch_size: int = 8) -> dict[str, Any]:
        """{"metrics": {cap: mean-over-images metrics}, "scale": {cap: median of per-image median(gt/pred)},
        "bands" (fdn.evaluation.bands at 40 m), "frames"}.

        The loop of fdn.evaluation.engine with ``fdn eval``'s fisheye protocol.
        """
        tally = run(network_predict(self._predictor(net), "distance"), self._frames(),
                    Protocol("held-out frames", caps=self.caps), batch_size=batch_size)  # fmt: skip
        res = tally.accumulator.results()
        return {"metrics": {f"{c:g}": res[c]["mean"] for c in self.caps},
                "scale": {f"{c:g}": res[c]["scale_median"] for c in self.caps},
                "bands": tally.bands.results() if tally.bands is not None else None, "frames": len(self)}  # fmt: skip

    def breakdown(self, net: torch.nn.Module, cap: float = 40.0, batch_size: int = 8, **bands: Any) -> dict[str, Any]:
        """fdn.evaluation.bands.error_breakdown of ``net`` on these frames: Abs Rel per distance, image and theta band."""
        return error_breakdown(self.predict_upsampled(net, batch_size), self.gt, self.valid, cap, thetas=self.theta,
                               movings=self.moving, **bands)  # fmt: skip


class HeldOutSnippets:
    """A fixed subset of a split's snippets with ground-truth poses, for the pose error.

    ``batches`` are collated once; ``evaluate(pose_fn)`` calls ``pose_fn(batch)`` which
    must return {(a, b): T_{a}_{b} [B, 4, 4]} for the pairs it predicts (the trainer's
    composition, camera b -> camera a) and compares every pair with ``batch["T_gt"]``.
    """

    def __init__(self, cfg: Config, data: str | Path | None = None, split: str = "val", max_snippets: int = 8,
                 batch_size: int = 4) -> None:  # fmt: skip
        data_cfg = _data_cfg(cfg, data)
        ds = SnippetDataset(sequences_for_split(data_cfg, split), data_cfg, augment=False, load_distance=False)
        keep = [i for i in evenly_spaced(len(ds), max_snippets)]
        samples = [ds[i] for i in keep]
        samples = [s for s in samples if s["has_pose"]]
        if not samples:
            raise UserError(f"{data_cfg.dataset}: split '{split}' has no snippet with ground-truth poses (poses.json)")
        self.batches = [collate_snippets(samples[i : i + batch_size]) for i in range(0, len(samples), batch_size)]

    @torch.no_grad()
    def evaluate(self, pose_fn: Callable[[dict[str, Any]], dict[tuple[int, int], Tensor]]) -> dict[str, float]:
        preds, gts = [], []
        for batch in self.batches:
            for (a, b), T in pose_fn(batch).items():
                preds.append(T.detach().cpu())
                gts.append(batch["T_gt"][:, a, b])
        if not preds:
            return {"rotation_deg": math.nan, "translation_deg": math.nan, "translation_ratio": math.nan, "pairs": 0}
        return pose_errors(torch.cat(preds), torch.cat(gts))
