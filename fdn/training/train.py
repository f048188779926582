"""Self-supervised, scale-aware training of FisheyeDistanceNet (paper Sec. II, Eq. 13).

One optimiser step on a batch of N-frame snippets S = (I_0, ..., I_{N-1}) with
the target c = N // 2 (for N = 3: t-1, t, t+1 = 0, 1, 2):

1. DistanceNet on the colour-jittered frames: D_f at 4 scales for every frame
   that is a target somewhere (c; and all frames with the backward sequence or
   CSDCL). Scale s is warped and compared at its own resolution H/2^s x W/2^s
   (images area-averaged, camera resized exactly; ``loss.scale_resolution =
   "own"``), so the coarse scales reach motion errors of 2^s input pixels, or,
   with ``"input"`` (monodepth2), every map is upsampled to the input size first
   (fdn.objective.objective's docstring says why "own" is the default). A depth network
   (``model.output = depth``, pinhole/KITTI) has its depth z converted to
   distance z / cos(theta) before warping and CSDCL.
2. PoseNet on each (centre, source) pair -> T_{s}_{c} (the paper's T_{t->t'}) for
   every source s != c. ``model.pose_order = "temporal"`` (default, monodepth2)
   feeds each pair in temporal order (earlier, later) and inverts the past pair's
   output, so the network never has to read the sign of the motion from the
   pixels; ``"target_first"`` feeds (I_c, I_s); ``"chain"`` feeds neighbouring
   frames only and composes the wider pairs from them. ``model.pose_init = "travel"``
   starts the translation output along the direction of travel in the camera
   frame (from the extrinsic: a rear camera travels backwards).
   The translation is made metric with fdn.geometry.pose.scale_translation(t, dx_{c,s})
   (Sec. "Solving Scale Factor Ambiguity") and the poses between other frames are
   composed, T_{j}_{i} = T_{j}_{c} T_{c}_{i} with T_{c}_{i} = T_{i}_{c}^-1: the whole
   convention lives in fdn.objective.poses (metric_snippet_poses).
3. Eq. (13) on those distances and poses: fdn.objective.objective.objective (forward and
   backward photometric terms, CSDCL over every pair both directions, smoothness,
   the multi-scale sum). The oracle tests call the same function with ground
   truth.

The loss compares un-augmented images; only the networks see the jittered ones.

Oracles (``train.supervision``, the rungs of the ladder in benchmarks/absrel.py):
``"gt_pose"`` uses the ground-truth relative poses (poses.json) in place of
PoseNet's, their translation still scaled to dx (fdn.objective.poses.
scaled_ground_truth_poses); ``"gt_distance"`` trains DistanceNet alone on the
ground-truth distance (L1 on log distance at every scale, upsampled to the input,
fdn.objective.objective.log_l1_to_ground_truth). ``"self"`` (default) is the paper's method.

Ground-truth validation (``train.val_every`` steps / ``train.val_every_s``
seconds): DistanceNet on a fixed subset of ``data.val_split`` (fdn.evaluation.validation,
the protocol of fdn eval) and the pose error against ground truth, written to
``<out>/curve.json`` (fdn.evaluation.curve) and TensorBoard (``val/...``). Only the
validation reads ground truth; its time is not counted as training time.

Command line: ``fdn train --config FILE|preset [key=value ...] [--out DIR] [--resume]`` (fdn_cli.train).
"""

from __future__ import annotations

import math
import os
import random
import signal
import sys
import threading
import time
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from fdn import viz
from fdn.checkpoint import (
    CHECKPOINT_VERSION,
    architecture_changes,
    build_networks,
    checkpoint_config,
    load_checkpoint,
    resolve_device,
    rng_state,
    save_checkpoint,
    save_model_checkpoint,
    set_rng_state,
)
from fdn.config import Config, config_to_dict, save_config
from fdn.data.snippets import SnippetDataset, collate_snippets
from fdn.errors import UserError
from fdn.evaluation.curve import LearningCurve
from fdn.evaluation.validation import HeldOutFrames, HeldOutSnippets
from fdn.geometry.camera_batch import depth_to_distance as _depth_to_distance  # tests/test_kitti.py imports it
from fdn.geometry.ground import ground_distances
from fdn.nn.networks import pose_pairs, travel_direction
from fdn.training.run_dir import RunLock, remove_stale_saves
from fdn.objective.poses import metric_snippet_poses, scaled_ground_truth_poses
from fdn.nn.precision import autocast, to_float32
from fdn.objective import losses, objective

# build_networks, load_checkpoint, save_model_checkpoint, resolve_device: fdn.checkpoint
# (imported here too, for callers of the old names)
__all__ = ["NonFiniteLossError", "StepDropSchedule", "Trainer", "TrainingInterrupted"]

class NonFiniteLossError(RuntimeError):
    """The loss or a gradient became NaN/inf; the message names epoch, step and snippets."""


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM stopped training after the step in progress; the checkpoint is written.

    A KeyboardInterrupt, so that callers (fdn demo, scripts) stop as they did on Ctrl-C.
    ``signum`` is the signal, ``summary`` what :meth:`Trainer.train` would have returned.
    """

    def __init__(self, signum: int, summary: dict[str, Any]):
        super().__init__(f"interrupted by {signal.Signals(signum).name}; checkpoint {summary['checkpoint']}")
        self.signum, self.summary = signum, summary


class StepDropSchedule:
    """Learning rate lr until ``drop_step``, then lr_final (paper: 1e-4 for 20 epochs, 1e-5 for 5).

    In epoch mode ``drop_step`` is fixed up front (the first step of the last
    ``final_fraction`` of the epochs); in time-budget mode the trainer sets it
    when the elapsed time passes (1 - final_fraction) of the budget.
    """

    def __init__(self, lr: float, lr_final: float, drop_step: int | None):
        self.lr, self.lr_final, self.drop_step = float(lr), float(lr_final), drop_step

    def lr_at(self, step: int) -> float:
        return self.lr_final if self.drop_step is not None and step >= self.drop_step else self.lr

    def apply(self, optimizer: torch.optim.Optimizer, step: int) -> float:
        lr = self.lr_at(step)
        for group in optimizer.param_groups:
            group["lr"] = lr
        return lr

    def state_dict(self) -> dict[str, Any]:
        return {"lr": self.lr, "lr_final": self.lr_final, "drop_step": self.drop_step}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.lr, self.lr_final, self.drop_step = float(state["lr"]), float(state["lr_final"]), state["drop_step"]


class Trainer:
    """Training state and loop. ``Trainer(config, out_dir).train()``.

    ``dataset`` (optional) replaces the configuration's training set (tests).
    ``resume=True`` continues from ``out_dir/checkpoints/last.pt``; the next step
    then is bit-identical on CPU to the step an uninterrupted run would take
    (model, optimiser, schedule, epoch/step position, RNG states are restored;
    the batch order and colour jitter depend only on (seed, epoch, index)).
    """

    def __init__(
        self,
        config: Config,
        out_dir: str | os.PathLike[str] | None = None,
        dataset: SnippetDataset | None = None,
        resume: bool | str | os.PathLike[str] = False,
    ):
        self.cfg = config
        t = config.train
        if t.threads > 0:
            torch.set_num_threads(t.threads)
        self.device = resolve_device(t.device)
        self.out_dir = Path(out_dir) if out_dir is not None else Path("runs") / "train"
        self.checkpoint_path = self.out_dir / "checkpoints" / "last.pt"
        torch.manual_seed(t.seed)
        np.random.seed(t.seed % 2**32)
        random.seed(t.seed)
        self.distance_net, self.pose_net = build_networks(config)
        self.distance_net.to(self.device)
        self.pose_net.to(self.device)
        self.parameters = list(self.distance_net.parameters()) + list(self.pose_net.parameters())
        o = config.optim
        # fused: one kernel over all parameters (several times faster on CPU, same maths)
        self.optimizer = torch.optim.Adam(
            self.parameters, lr=o.lr, betas=(o.beta1, o.beta2), weight_decay=o.weight_decay, fused=True
        )
        # Ground truth is never used by the paper's loss: not even read while training
        # (the oracles of train.supervision read the one they substitute).
        sup = t.supervision
        self.dataset = (dataset if dataset is not None
                        else SnippetDataset.from_config(config, augment=True,
                                                        load_distance=sup == "gt_distance"
                                                        or config.loss.automask_limit_oracle_m > 0,
                                                        load_pose=sup == "gt_pose",
                                                        load_moving=config.loss.motion_mask))  # fmt: skip
        if config.model.pose_init == "travel" and not resume:
            direction = _mean_travel_direction(self.dataset.cameras)
            if direction is not None:
                # temporal order: PoseNet predicts T_later_earlier, whose translation is -d * direction;
                # target first: T_s_c, right for the future source (the past one is the opposite)
                self.pose_net.set_initial_translation(-direction)
        self.objective_options = objective.ObjectiveOptions.from_config(config.loss)
        n = len(self.dataset)
        self.steps_per_epoch = n // t.batch_size if n >= t.batch_size else 1
        if t.time_budget_s > 0:
            drop_step = None  # set at (1 - final_fraction) of the budget
        else:
            drop_epoch = t.epochs - int(round(o.final_fraction * t.epochs))
            drop_step = drop_epoch * self.steps_per_epoch if o.final_fraction > 0 else None
        self.schedule = StepDropSchedule(o.lr, o.lr_final, drop_step)
        self.epoch = 0
        self.step = 0  # optimiser steps done
        self.step_in_epoch = 0
        self.elapsed_s = 0.0  # training seconds before this process (resume)
        self.history: list[dict[str, float]] = []
        self.last_outputs: dict[str, torch.Tensor] = {}
        self._writer = None
        self._interrupted: int | None = None  # signal number of a SIGINT/SIGTERM received while training
        self._validation: tuple[HeldOutFrames, HeldOutSnippets | None] | None = None
        self.curve: LearningCurve | None = None
        self._last_val_s = -math.inf
        self._val_off = False
        self._resumed = bool(resume)
        if resume:
            path = self.checkpoint_path if resume is True else Path(resume)
            self.load(path)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "version": CHECKPOINT_VERSION,
            "config": config_to_dict(self.cfg),
            "distance_net": self.distance_net.state_dict(),
            "pose_net": self.pose_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.schedule.state_dict(),
            "epoch": self.epoch,
            "step": self.step,
            "step_in_epoch": self.step_in_epoch,
            "elapsed_s": self.elapsed_s,
            "rng": rng_state(),
            "network_size": [self.cfg.data.width, self.cfg.data.height],
            "history_tail": self.history[-100:],
        }

    def save(self, path: str | os.PathLike[str] | None = None) -> Path:
        path = Path(path) if path is not None else self.checkpoint_path
        save_checkpoint(self.state_dict(), path)
        return path

    def load(self, path: str | os.PathLike[str]) -> None:
        """Restore a training checkpoint; its architecture options must equal this configuration's."""
        state = load_checkpoint(path, map_location=self.device)
        changed = architecture_changes(checkpoint_config(state, path), self.cfg)
        if changed:
            raise UserError(f"{path}: cannot resume with a different architecture: {', '.join(changed)}")
        missing = [k for k in ("pose_net", "optimizer", "scheduler", "epoch", "step", "step_in_epoch", "elapsed_s", "rng")
                   if k not in state]  # fmt: skip
        if missing:
            raise UserError(f"{path}: not a training checkpoint (no {', '.join(repr(k) for k in missing)})")
        try:
            self.distance_net.load_state_dict(state["distance_net"])
            self.pose_net.load_state_dict(state["pose_net"])
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[0]
            raise UserError(f"{path}: the weights do not fit the configuration ({first})") from exc
        self.optimizer.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["scheduler"])
        self.epoch, self.step = int(state["epoch"]), int(state["step"])
        self.step_in_epoch = int(state["step_in_epoch"])
        self.elapsed_s = float(state["elapsed_s"])
        set_rng_state(state["rng"])

    # ------------------------------------------------------------------ data order
    def epoch_batches(self, epoch: int) -> list[list[int]]:
        """The batches (lists of snippet indices) of ``epoch``: a permutation seeded by (seed, epoch)."""
        n, bs = len(self.dataset), self.cfg.train.batch_size
        g = torch.Generator().manual_seed(self.cfg.train.seed * 100003 + epoch)
        order = torch.randperm(n, generator=g).tolist()
        if n < bs:
            return [order]
        return [order[i * bs : (i + 1) * bs] for i in range(n // bs)]  # drop_last (monodepth2)

    # ------------------------------------------------------------------ the objective
    def compute_losses(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Eq. (13) for one batch (fdn.objective.objective on the networks' outputs). Returns (total loss, detached logs).

        Reads only images, images_aug, dx and camera (and, under loss.motion_mask, the recorded motion
        masks): never the ground truth, but for the oracles (train.supervision, loss.automask_limit_oracle_m).
        """
        dev = self.device
        images = batch["images"].to(dev)  # [B, N, 3, H, W], un-augmented (loss)
        net_in = batch["images_aug"].to(dev)  # network input
        dx = batch["dx"].to(dev)  # [B, N, N]
        camera = batch["camera"]
        b, n, _, h, w = images.shape
        c = n // 2
        sources = [s for s in range(n) if s != c]
        lc = self.cfg.loss
        frames = list(range(n)) if (lc.backward_sequence or lc.csdcl) else [c]

        # 1. distances at every scale for the needed frames, one batched pass (networks under
        #    the configured precision; their outputs float32 for the warp and the losses)
        with autocast(dev, self.cfg.train.precision):
            out = self.distance_net(net_in[:, frames].reshape(b * len(frames), 3, h, w))
        out = to_float32(out)
        dist = {s: {f: out[s].reshape(b, len(frames), 1, *out[s].shape[-2:])[:, k] for k, f in enumerate(frames)}
                for s in sorted(out)}  # fmt: skip
        s0 = min(dist)  # the finest scale

        if self.cfg.train.supervision == "gt_distance":  # oracle: no poses, no photometric loss
            total = objective.log_l1_to_ground_truth(dist, batch["distance"].to(dev), frames, (h, w))
            self.last_outputs = {}
            return total, {"loss": total.detach(), "distance_mean": dist[s0][c].detach().mean()}

        # 2. poses T_{s}_{c} for every source, one batched pass, metric translation; then every pair
        if self.cfg.train.supervision == "gt_pose":
            poses, trans = self.ground_truth_poses(batch, dx), None
        else:
            poses, trans = self.predict_poses(net_in, dx)

        # 3. Eq. (13), without the recorded moving objects' target pixels under loss.motion_mask
        keep = None
        if lc.motion_mask:
            if "moving" not in batch or not bool(torch.as_tensor(batch["has_moving"]).all()):
                raise UserError(f"loss.motion_mask needs the sequences' dynamic/ masks: {self._describe_batch(batch)}")
            moving = batch["moving"].to(dev)
            keep = {f: ~moving[:, f] for f in range(n)}
        limit_where = None
        if lc.automask_limit_oracle_m > 0:  # the oracle: the true distance says where the limit applies
            if "distance" not in batch or not bool(torch.as_tensor(batch["has_distance"]).all()):
                raise UserError("loss.automask_limit_oracle_m needs the ground-truth distance: "
                                f"{self._describe_batch(batch)}")  # fmt: skip
            truth = batch["distance"].to(dev)
            limit_where = {f: truth[:, f] > lc.automask_limit_oracle_m for f in range(n)}
        elif lc.automask_limit_predicted_m > 0:  # the same selection by the network's own distance
            predicted = objective.upsample_distances({f: dist[s0][f].detach() for f in frames}, (h, w), camera,
                                                     self.cfg.model.output)  # fmt: skip
            limit_where = {f: d > lc.automask_limit_predicted_m for f, d in predicted.items()}
        result = objective.objective(images, dist, poses, camera, self.objective_options.at_step(self.step),
                                     output=self.cfg.model.output, keep=keep, limit_where=limit_where)  # fmt: skip
        total, logs = result.total, dict(result.logs)
        if lc.ground_bound > 0:  # not the paper's: nothing lies under the road (fdn.geometry.ground)
            bound = self.ground_bound(dist, camera, frames)
            total = total + lc.ground_bound * bound
            logs["ground_bound"] = bound.detach()
        if trans is not None:
            logs["translation_norm"] = trans.detach().norm(dim=-1).mean()
        if limit_where is not None:  # how much of the target frame the identity limit may lift
            logs["automask_limit_where"] = limit_where[c].float().mean()
        logs["distance_mean"] = dist[s0][c].detach().mean()
        self.last_outputs = {"image": images[:, c].detach(), "distance": dist[s0][c].detach(), **result.info}
        return total, logs

    def ground_bound(self, dist: dict[int, dict[int, torch.Tensor]], camera: Any, frames: list[int]) -> torch.Tensor:
        """loss.ground_bound's term: fdn.objective.losses.ground_bound of every predicted frame, averaged over the
        frames and the scales, each scale at its own resolution with the camera resized to it."""
        margin = self.cfg.loss.ground_margin_m
        terms = []
        for maps in dist.values():
            d0 = next(iter(maps.values()))
            size = tuple(d0.shape[-2:])
            cam = objective.camera_at(camera, size)
            try:
                limit = ground_distances(cam, d0.shape[0], d0.device, plane_height_m=-margin)
            except ValueError as e:
                raise UserError(f"loss.ground_bound needs calibrated cameras (an extrinsic): {e}") from None
            for f in frames:
                d = maps[f] if self.cfg.model.output == "distance" else _depth_to_distance(maps[f], cam)
                terms.append(losses.ground_bound(d, limit))
        return torch.stack(terms).mean()

    def predict_poses(self, net_in: torch.Tensor, dx: torch.Tensor) -> tuple[dict[tuple[int, int], torch.Tensor], torch.Tensor]:
        """PoseNet's metric poses of every pair of the snippets (model.pose_order).

        net_in [B, N, 3, H, W], dx [B, N, N]. Returns ({(a, b): T_a_b [B, 4, 4]}, raw translation [B, S, 3]).
        """
        n = net_in.shape[1]
        c = n // 2
        sources = [s for s in range(n) if s != c]
        order = self.cfg.model.pose_order
        first, second = pose_pairs(net_in, c, sources, order)
        with autocast(net_in.device, self.cfg.train.precision):  # PoseNet under the configured precision
            # the module's forward (not a method): a DDP-wrapped PoseNet (fdn.training.distributed) works the same
            euler, trans = to_float32(self.pose_net(first, second))
        b = net_in.shape[0]
        euler, trans = euler.reshape(b, len(sources), 3), trans.reshape(b, len(sources), 3)
        return metric_snippet_poses(euler, trans, dx, c, sources, order), trans

    def ground_truth_poses(self, batch: dict[str, Any], dx: torch.Tensor) -> dict[tuple[int, int], torch.Tensor]:
        """The gt_pose oracle: ground-truth T_s_c with the translation scaled to dx (as PoseNet's), composed."""
        if not bool(torch.as_tensor(batch["has_pose"]).all()):
            raise UserError(f"train.supervision = 'gt_pose' needs poses.json: {self._describe_batch(batch)}")
        return scaled_ground_truth_poses(batch["T_world_camera"].to(self.device), dx, batch["images"].shape[1] // 2)

    # ------------------------------------------------------------------ ground-truth validation
    def _validation_sets(self) -> tuple[HeldOutFrames, HeldOutSnippets | None]:
        if self._validation is None:
            t, d = self.cfg.train, self.cfg.data
            frames = HeldOutFrames(self.cfg, split=d.val_split, max_frames=t.val_frames)
            snippets = None
            if t.val_snippets > 0 and t.supervision != "gt_distance":
                try:
                    snippets = HeldOutSnippets(self.cfg, split=d.val_split, max_snippets=t.val_snippets)
                except UserError:  # no poses.json (e.g. real recordings): distance only
                    snippets = None
            self._validation = (frames, snippets)
        return self._validation

    def validation_due(self, train_s: float) -> bool:
        t = self.cfg.train
        return bool((t.val_every and self.step % t.val_every == 0)
                    or (t.val_every_s and train_s - self._last_val_s >= t.val_every_s))  # fmt: skip

    @torch.no_grad()
    def validate(self, train_s: float) -> dict[str, Any]:
        """Evaluate on the held-out subset; append to curve.json and TensorBoard. Returns the point."""
        frames, snippets = self._validation_sets()
        res = frames.evaluate(self.distance_net)
        pose: dict[str, float] = {}
        if snippets is not None:
            was = self.pose_net.training
            self.pose_net.eval()

            def pose_fn(batch: dict[str, Any]) -> dict[tuple[int, int], torch.Tensor]:
                images, dx = batch["images"].to(self.device), batch["dx"].to(self.device)
                poses, _ = self.predict_poses(images, dx)
                c = images.shape[1] // 2
                return {(s, c): poses[(s, c)] for s in range(images.shape[1]) if s != c}

            pose = snippets.evaluate(pose_fn)
            self.pose_net.train(was)
        if self.curve is None:
            meta = {"supervision": self.cfg.train.supervision, "split": self.cfg.data.val_split, "frames": len(frames),
                    "network_size": [self.cfg.data.width, self.cfg.data.height]}  # fmt: skip
            self.curve = LearningCurve(self.out_dir / "curve.json", meta=meta,
                                       resume_step=self.step if self._resumed else None)  # fmt: skip
        point = self.curve.add(self.step, train_s, metrics=res["metrics"], scale=res["scale"], pose=pose,
                               bands=res["bands"])  # fmt: skip
        writer = self._tb()
        for cap, m in res["metrics"].items():
            if m is not None:
                for key in ("abs_rel", "rmse", "a1"):
                    writer.add_scalar(f"val/{key}_{cap}m", m[key], self.step)
                writer.add_scalar(f"val/scale_ratio_{cap}m", res["scale"][cap], self.step)
        for key in ("rotation_deg", "translation_deg", "translation_ratio"):
            if key in pose and math.isfinite(pose[key]):
                writer.add_scalar(f"val/pose_{key}", pose[key], self.step)
        self._last_val_s = train_s
        return point

    def _describe_batch(self, batch: dict[str, Any]) -> str:
        seqs = batch.get("sequence", [])
        frames = batch.get("frames")
        parts = []
        for k, seq in enumerate(seqs):
            fr = frames[k].tolist() if frames is not None else "?"
            parts.append(f"{seq} frames {fr}")
        return "; ".join(parts) or "(unknown snippets)"

    def train_step(self, batch: dict[str, Any]) -> dict[str, float]:
        """One optimiser step; raises NonFiniteLossError instead of stepping on NaN/inf."""
        self.distance_net.train()
        self.pose_net.train()
        lr = self.schedule.apply(self.optimizer, self.step)
        self.optimizer.zero_grad(set_to_none=True)
        total, logs = self.compute_losses(batch)
        where = (f"epoch {self.epoch}, step {self.step_in_epoch} of the epoch (global step {self.step}); "
                 f"snippet(s): {self._describe_batch(batch)}")  # fmt: skip
        if not torch.isfinite(total):
            terms = ", ".join(f"{k}={float(v):.4g}" for k, v in logs.items())
            raise NonFiniteLossError(f"non-finite loss ({float(total.detach())}) at {where}; terms: {terms}")
        total.backward()
        grads = [p.grad for p in self.parameters if p.grad is not None]
        grad_norm = torch.nn.utils.get_total_norm(grads) if grads else torch.zeros(())
        if not torch.isfinite(grad_norm):
            raise NonFiniteLossError(f"non-finite gradient (norm {float(grad_norm)}) at {where}")
        if self.cfg.optim.grad_clip > 0 and grads:  # the norm above, not computed a second time
            torch.nn.utils.clip_grads_with_norm_(self.parameters, self.cfg.optim.grad_clip, grad_norm)
        self.optimizer.step()
        record = {k: float(v) for k, v in logs.items()}
        record.update(grad_norm=float(grad_norm), lr=lr, epoch=self.epoch, step=self.step)
        return record

    # ------------------------------------------------------------------ logging
    def _tb(self):
        if self._writer is None:
            # measured 0.6 s on this 2-core CPU (on top of torch): only when the first scalar is logged
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(self.out_dir / "tensorboard"))
        return self._writer

    def _log(self, record: dict[str, float]) -> None:
        t = self.cfg.train
        if self.step % t.log_every == 0:
            writer = self._tb()
            for key, value in record.items():
                if key not in ("epoch", "step") and math.isfinite(value):
                    writer.add_scalar(f"train/{key}", value, self.step)
        if t.image_log_every and self.step % t.image_log_every == 0 and self.last_outputs:
            out = self.last_outputs
            img = (out["image"][0].permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)
            dist = viz.colorize_distance(out["distance"][0, 0].cpu().numpy(), self.cfg.model.max_distance)
            mask = (out["mask"][0, 0].cpu().numpy() * 255).astype(np.uint8)
            panel = viz.side_by_side([img, dist, np.repeat(mask[..., None], 3, -1)],
                                     ["target", "distance", "loss mask"])  # fmt: skip
            self._tb().add_image("train/target_distance_mask", panel, self.step, dataformats="HWC")

    # ------------------------------------------------------------------ loop
    def _stop_reason(self, t0: float) -> str | None:
        t = self.cfg.train
        if t.max_steps and self.step >= t.max_steps:
            return f"reached train.max_steps = {t.max_steps}"
        if t.time_budget_s > 0 and self.elapsed_s + (time.monotonic() - t0) >= t.time_budget_s:
            return f"time budget of {t.time_budget_s:g} s used"
        return None

    def _maybe_validate(self, t0: float, force: bool = False) -> float:
        """Validate when due (or ``force``); returns t0 moved forward by the time it took (not training time).

        A dataset without the validation split (or without ground truth in it) turns
        validation off with one message instead of stopping the training.
        """
        t = self.cfg.train
        if not (t.val_every or t.val_every_s) or self._val_off:
            return t0
        if self._validation is None:
            try:
                self._validation_sets()
            except UserError as err:
                print(f"fdn train: ground-truth validation off: {err}", file=sys.stderr)
                self._val_off = True
                return t0
        train_s = self.elapsed_s + time.monotonic() - t0
        if not (force or self.validation_due(train_s)):
            return t0
        if self.curve is not None and self.curve.points and self.curve.points[-1]["step"] == self.step and not force:
            return t0
        v0 = time.monotonic()
        self.validate(train_s)
        return t0 + (time.monotonic() - v0)

    def train(self) -> dict[str, Any]:
        """Run to the end (epochs, time budget or max_steps); returns a summary dict.

        SIGINT/SIGTERM: the step in progress completes, the checkpoint is written, then
        :class:`TrainingInterrupted` is raised (``--resume`` continues bit-identically).
        """
        self.out_dir.mkdir(parents=True, exist_ok=True)
        with self._run_lock() as lock:  # no second trainer writes this folder's checkpoints meanwhile
            if self._resumed and lock is not None:  # the lock's holder (rank 0 under torchrun) cleans up
                self._remove_stale_saves()
            return self._train()

    def _remove_stale_saves(self) -> None:
        """Delete the temp files a save killed mid-write left (a checkpoint's is as large as the
        checkpoint); one line on stderr says which."""
        removed = remove_stale_saves(self.out_dir)
        if removed:
            names = ", ".join(f"{p.relative_to(self.out_dir)} ({size / 1e6:.1f} MB)" for p, size in removed)
            print(f"fdn train: resume: removed {len(removed)} temp file(s) of a killed save: {names}", file=sys.stderr)

    def _run_lock(self) -> AbstractContextManager[Any]:
        """The folder's exclusive training lock (fdn.training.run_dir.RunLock), held while training."""
        return RunLock(self.out_dir)

    def _save_config(self) -> None:
        save_config(self.cfg, self.out_dir / "config.toml")

    def _train(self) -> dict[str, Any]:
        t = self.cfg.train
        self._save_config()
        t0 = time.monotonic()
        reason = self._stop_reason(t0)
        max_epochs = t.epochs if t.epochs > 0 else sys.maxsize
        if t.time_budget_s > 0 and t.epochs <= 0:
            max_epochs = sys.maxsize
        start_step = self.step
        previous = self._install_signal_handlers()
        try:
            reason = self._run_epochs(t0, reason, max_epochs)
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            if self._writer is not None:
                self._writer.flush()
                self._writer.close()
                self._writer = None
        summary = {
            "reason": reason,
            "epoch": self.epoch,
            "step": self.step,
            "steps_this_run": self.step - start_step,
            "elapsed_s": self.elapsed_s,
            "checkpoint": str(self.checkpoint_path),
            "final_loss": self.history[-1]["loss"] if self.history else float("nan"),
            "snippets": len(self.dataset),
            "curve": str(self.curve.path) if self.curve is not None else None,
        }
        if self._interrupted is not None:
            raise TrainingInterrupted(self._interrupted, summary)
        return summary

    def _install_signal_handlers(self) -> dict[int, Any]:
        """SIGINT/SIGTERM: finish the current step, checkpoint, stop (a second signal acts as usual)."""
        if threading.current_thread() is not threading.main_thread():
            return {}  # signal handlers can only be set from the main thread
        self._interrupted = None
        previous: dict[int, Any] = {}

        def handler(signum: int, frame: Any) -> None:
            self._interrupted = signum
            for sig, old in previous.items():  # the next Ctrl-C is not swallowed
                signal.signal(sig, old)

        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, handler)
        return previous

    def _run_epochs(self, t0: float, reason: str | None, max_epochs: int) -> str:
        t = self.cfg.train
        last_save = time.monotonic()
        while reason is None and self.epoch < max_epochs:
            self.dataset.set_epoch(self.epoch)
            batches = self.epoch_batches(self.epoch)[self.step_in_epoch :]
            if t.num_workers > 0:  # a worker's UserError comes back as a value, re-raised here as itself
                loader = DataLoader(_CarryUserErrors(self.dataset), batch_sampler=batches,
                                    collate_fn=_collate_or_failure, num_workers=t.num_workers)  # fmt: skip
            else:
                loader = DataLoader(self.dataset, batch_sampler=batches, collate_fn=collate_snippets)
            bar = tqdm(total=self.steps_per_epoch, initial=self.step_in_epoch, desc=f"epoch {self.epoch}",
                       disable=not t.progress, leave=False, dynamic_ncols=True)  # fmt: skip
            batch_iter = iter(loader)
            try:
                while True:
                    try:
                        batch = next(batch_iter)
                    except StopIteration:
                        break
                    except RuntimeError:
                        # Ctrl-C reaches the loader's worker processes too: they exit, and the
                        # next fetch fails; the signal, not the loader, is the reason to stop
                        if self._interrupted is None:
                            raise
                        reason = f"interrupted by {signal.Signals(self._interrupted).name}"
                        break
                    if isinstance(batch, _WorkerUserError):
                        batch.reraise()
                    t0 = self._maybe_validate(t0)
                    if (t.time_budget_s > 0 and self.schedule.drop_step is None and self.cfg.optim.final_fraction > 0
                            and self.elapsed_s + time.monotonic() - t0 >= (1 - self.cfg.optim.final_fraction) * t.time_budget_s):
                        self.schedule.drop_step = self.step  # fmt: skip
                    record = self.train_step(batch)
                    self.step += 1
                    self.step_in_epoch += 1
                    self.history.append(record)
                    self._log(record)
                    bar.update(1)
                    bar.set_postfix({k: f"{record[k]:.4f}" for k in ("loss", *losses.TERM_NAMES) if k in record})
                    reason = self._stop_reason(t0)
                    if self._interrupted is not None:
                        reason = f"interrupted by {signal.Signals(self._interrupted).name}"
                    if reason is not None:
                        break
                    every = t.checkpoint_every_s
                    if every > 0 and time.monotonic() - last_save >= every:
                        # mid-epoch checkpoint: the position (epoch, step_in_epoch) resumes bit-identically
                        now = time.monotonic()
                        self.elapsed_s += now - t0
                        t0 = last_save = now
                        self.save()
            finally:
                bar.close()
            if reason is None:
                self.epoch += 1
                self.step_in_epoch = 0
            if reason is not None and (t.val_every or t.val_every_s):
                t0 = self._maybe_validate(t0, force=True)  # the final point
            self.elapsed_s += time.monotonic() - t0
            t0 = last_save = time.monotonic()
            self.save()
            if reason is None and self.epoch >= max_epochs:
                reason = f"finished {max_epochs} epochs"
        return reason if reason is not None else f"finished {max_epochs} epochs"


class _WorkerUserError:
    """A UserError raised in a data-loader worker, carried to the main process as a value.

    torch re-raises a worker's exception with the worker's whole traceback in its message
    ("Caught FormatError in DataLoader worker process 0. Original Traceback ..."); carried
    as (class, message), the main process raises the reader's own one-line error.
    """

    def __init__(self, exc: UserError) -> None:
        self.cls, self.message = type(exc), str(exc)

    def reraise(self) -> None:
        try:
            exc = self.cls(self.message)
        except TypeError:  # a subclass with another constructor: the message is what matters
            exc = UserError(self.message)
        raise exc


class _CarryUserErrors(torch.utils.data.Dataset):
    """``dataset`` whose items are a :class:`_WorkerUserError` instead of raising one (workers only)."""

    def __init__(self, dataset: SnippetDataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Any:
        try:
            return self.dataset[index]
        except UserError as exc:
            return _WorkerUserError(exc)


def _collate_or_failure(samples: list[Any]) -> Any:
    """collate_snippets, or the first carried error of the batch (checked by the training loop)."""
    for sample in samples:
        if isinstance(sample, _WorkerUserError):
            return sample
    return collate_snippets(samples)


def _mean_travel_direction(cameras: Sequence[Any]) -> np.ndarray | None:
    """The direction of travel (unit, camera frame) shared by the training cameras, or None.

    None when no camera has an extrinsic (a pinhole KITTI camera) or when they disagree
    (front and rear cameras mixed: no single initial direction fits them).
    """
    dirs = [travel_direction(cam.T_vehicle_camera) for cam in cameras if getattr(cam, "T_vehicle_camera", None) is not None]
    if not dirs:
        return None
    mean = np.mean(dirs, axis=0)
    norm = float(np.linalg.norm(mean))
    return mean / norm if norm > 0.9 else None
