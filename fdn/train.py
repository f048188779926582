"""Self-supervised, scale-aware training of FisheyeDistanceNet (paper Sec. II, Eq. 13).

One optimiser step on a batch of N-frame snippets S = (I_0, ..., I_{N-1}) with
the target c = N // 2 (for N = 3: t-1, t, t+1 = 0, 1, 2):

1. DistanceNet on the colour-jittered frames: D_f at 4 scales for every frame
   that is a target somewhere (c; and all frames with the backward sequence or
   CSDCL). Each scale's map is upsampled bilinearly to the input resolution
   before warping (monodepth2), so every photometric and consistency term is
   computed at full resolution; the smoothness term uses each scale's own map
   against the image area-averaged to that scale. A depth network
   (``model.output = depth``, pinhole/KITTI) has its upsampled depth z
   converted to distance z / cos(theta) before warping and CSDCL.
2. PoseNet(I_c, I_s) -> T_{s}_{c} (the paper's T_{t->t'}) for every source s != c;
   the translation is made metric with fdn.pose.scale_translation(t, dx_{c,s})
   (Sec. "Solving Scale Factor Ambiguity"). Poses between other frames are
   composed: T_{j}_{i} = T_{j}_{c} T_{c}_{i} with T_{c}_{i} = T_{i}_{c}^-1. The
   backward sequence (targets t-1 and t+1, source t) uses these inverses rather
   than a second pose prediction: the pose of a pair is then one consistent
   rigid motion, and the backward warps supervise the same pose output.
3. Forward sequence ^nL_p^f: fdn.losses.reprojection_loss on I_c from all
   sources (ego mask, per-pixel minimum, automask Eq. 10, 95th-percentile
   clipping). Backward sequence ^nL_p^b: the same for each target s != c from
   the single source c, averaged over those targets.
4. CSDCL ^nL_dc (Eq. 12): for every pair i < j of the snippet, both directions,
   fdn.warp.warp_distance + fdn.losses.distance_consistency; summed over pairs
   and directions as Eq. 12 sums them (each term a mean over valid pixels).
5. Smoothness ^nL_s (Eq. 11) on every target frame's map, averaged.
6. fdn.losses.multiscale_total: L = sum_n L_n / 2^(n-1), averaged over scales.

The loss compares un-augmented images; only the networks see the jittered ones.

Command line: ``fdn train --config FILE|preset [key=value ...] [--out DIR] [--resume]``.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from fdn import losses
from fdn.atomic import torch_save
from fdn.config import Config, ConfigError, apply_overrides, config_from_dict, config_to_dict, load_config, save_config
from fdn.data import SnippetDataset, collate_snippets
from fdn.errors import UserError
from fdn.nn import DistanceNet, PoseNet
from fdn.pose import invert_transform, pose_to_transform, scale_translation
from fdn.warp import inverse_warp, warp_distance

__all__ = [
    "NonFiniteLossError",
    "StepDropSchedule",
    "Trainer",
    "build_networks",
    "resolve_device",
    "load_checkpoint",
    "load_distance_net",
    "save_checkpoint",
    "save_model_checkpoint",
    "main",
]

CHECKPOINT_VERSION = 1


class NonFiniteLossError(RuntimeError):
    """The loss or a gradient became NaN/inf; the message names epoch, step and snippets."""


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; otherwise torch.device(name)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"train.device = {name!r} but CUDA is not available")
    return device


def build_networks(cfg: Config) -> tuple[DistanceNet, PoseNet]:
    """The distance and pose networks of a configuration (untrained)."""
    m = cfg.model
    distance_net = DistanceNet(
        num_layers=m.num_layers, norm=m.norm, deformable=m.deformable, upsample=m.upsample,
        output=m.output, min_value=m.min_distance, max_value=m.max_distance,
        scales=tuple(range(cfg.loss.num_scales)),
        init_value=m.init_distance if m.init_distance > 0 else None,
    )  # fmt: skip
    pose_net = PoseNet(num_layers=m.num_layers, norm=m.norm, deformable=m.deformable)
    return distance_net, pose_net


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


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Write a checkpoint atomically (temp file in the same folder, then os.replace)."""
    torch_save(state, path)


def save_model_checkpoint(
    path: str | os.PathLike[str], cfg: Config, distance_net: torch.nn.Module, pose_net: torch.nn.Module | None = None
) -> None:
    """A weights-only checkpoint (no optimiser state) that eval/predict read like a training one."""
    state: dict[str, Any] = {"version": CHECKPOINT_VERSION, "config": config_to_dict(cfg),
                             "distance_net": distance_net.state_dict(), "step": 0, "epoch": 0,
                             "network_size": [cfg.data.width, cfg.data.height]}  # fmt: skip
    if pose_net is not None:
        state["pose_net"] = pose_net.state_dict()
    save_checkpoint(state, path)


def load_checkpoint(path: str | os.PathLike[str], map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by the trainer; clear errors for missing/foreign files."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise UserError(f"checkpoint {path}: cannot be read ({exc})") from exc
    for key in ("config", "distance_net"):
        if not isinstance(state, dict) or key not in state:
            raise UserError(f"checkpoint {path}: not an fdn checkpoint (no '{key}')")
    return state


def load_distance_net(
    path: str | os.PathLike[str], device: torch.device | str = "cpu"
) -> tuple[DistanceNet, Config, dict[str, Any]]:
    """DistanceNet (eval mode, on ``device``) and the configuration of a checkpoint."""
    state = load_checkpoint(path, map_location="cpu")
    cfg = config_from_dict(state["config"], origin=f"checkpoint {path}: config")
    distance_net, _ = build_networks(cfg)
    distance_net.load_state_dict(state["distance_net"])
    return distance_net.to(device).eval(), cfg, state


def _rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _camera_valid(camera: Any, batch: int, device: torch.device) -> torch.Tensor:
    """Field-of-view mask of the target pixels, [B, 1, H, W] bool."""
    if isinstance(camera, (list, tuple)):
        return torch.stack([c.pixel_rays(device)[1] for c in camera]).unsqueeze(1)
    return camera.pixel_rays(device)[1].expand(batch, 1, -1, -1)


def _depth_to_distance(depth: torch.Tensor, camera: Any) -> torch.Tensor:
    """depth z [B, 1, H, W] -> Euclidean distance [B, 1, H, W] for one camera or a list of B cameras."""
    from fdn.camera import depth_to_distance

    if isinstance(camera, (list, tuple)):
        return torch.stack([depth_to_distance(depth[k], cam) for k, cam in enumerate(camera)])
    return depth_to_distance(depth, camera)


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
        # Ground truth is never used by the loss: not even read while training.
        self.dataset = (dataset if dataset is not None
                        else SnippetDataset.from_config(config, augment=True, load_distance=False))  # fmt: skip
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
            "rng": _rng_state(),
            "network_size": [self.cfg.data.width, self.cfg.data.height],
            "history_tail": self.history[-100:],
        }

    def save(self, path: str | os.PathLike[str] | None = None) -> Path:
        path = Path(path) if path is not None else self.checkpoint_path
        save_checkpoint(self.state_dict(), path)
        return path

    def load(self, path: str | os.PathLike[str]) -> None:
        state = load_checkpoint(path, map_location=self.device)
        self.distance_net.load_state_dict(state["distance_net"])
        self.pose_net.load_state_dict(state["pose_net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["scheduler"])
        self.epoch, self.step = int(state["epoch"]), int(state["step"])
        self.step_in_epoch = int(state["step_in_epoch"])
        self.elapsed_s = float(state["elapsed_s"])
        _set_rng_state(state["rng"])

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
        """Eq. (13) for one batch. Returns (total loss, detached logs)."""
        cfg, lc = self.cfg, self.cfg.loss
        dev = self.device
        images = batch["images"].to(dev)  # [B, N, 3, H, W], un-augmented (loss)
        net_in = batch["images_aug"].to(dev)  # network input
        dx = batch["dx"].to(dev)  # [B, N, N]
        camera = batch["camera"]
        b, n, _, h, w = images.shape
        c = n // 2
        sources = [s for s in range(n) if s != c]
        need_all = lc.backward_sequence or lc.csdcl
        frames = list(range(n)) if need_all else [c]

        # 1. distances at every scale for the needed frames, one batched pass
        x = net_in[:, frames].reshape(b * len(frames), 3, h, w)
        out = self.distance_net(x)
        scales = sorted(out)
        dist = {s: {f: out[s].reshape(b, len(frames), 1, *out[s].shape[-2:])[:, k] for k, f in enumerate(frames)}
                for s in scales}  # fmt: skip

        # 2. poses T_{s}_{c} for every source, one batched pass, metric translation
        tgt = net_in[:, c : c + 1].expand(b, len(sources), 3, h, w).reshape(-1, 3, h, w)
        src = net_in[:, sources].reshape(-1, 3, h, w)
        euler, trans = self.pose_net(tgt, src)
        euler = euler.reshape(b, len(sources), 3)
        trans = trans.reshape(b, len(sources), 3)
        T: dict[tuple[int, int], torch.Tensor] = {}  # T[(a, b)] = T_{a}_{b}: camera b -> camera a
        for k, s in enumerate(sources):
            t_bar = scale_translation(trans[:, k], dx[:, c, s])
            T[(s, c)] = pose_to_transform(euler[:, k], t_bar)
            T[(c, s)] = invert_transform(T[(s, c)])
        for i in sources:
            for j in sources:
                if i != j:
                    T[(j, i)] = T[(j, c)] @ T[(c, i)]

        valid_full = _camera_valid(camera, b, dev)
        per_scale: dict[int, dict[str, torch.Tensor]] = {}
        info0: dict[str, torch.Tensor] = {}
        targets = [c] + (sources if lc.backward_sequence else [])
        for s in scales:
            full = {f: (d if s == 0 else F.interpolate(d, size=(h, w), mode="bilinear", align_corners=False))
                    for f, d in dist[s].items()}  # fmt: skip
            if cfg.model.output == "depth":
                # fdn.warp backprojects along unit rays: a pinhole depth z becomes distance z / cos(theta)
                full = {f: _depth_to_distance(d, camera) for f, d in full.items()}
            terms: dict[str, torch.Tensor] = {}
            # forward sequence: target c from every source
            warped, valids = [], []
            for src_f in sources:
                wimg, valid = inverse_warp(images[:, src_f], full[c], T[(src_f, c)], camera)
                warped.append(wimg)
                valids.append(valid if lc.ego_mask else None)
            loss_f, info = losses.reprojection_loss(
                images[:, c], warped, valids,
                sources=[images[:, k] for k in sources] if lc.automask else None,
                alpha=lc.alpha, clip_percentile=lc.percentile,
            )  # fmt: skip
            terms["photometric_forward"] = loss_f
            if s == 0:
                info0 = {"error": info["error"], "mask": info["mask"], "automask": info["automask"],
                         "warped": warped[0].detach()}  # fmt: skip
            # backward sequence: each other frame as target, the centre frame as source
            if lc.backward_sequence:
                back = []
                for tgt_f in sources:
                    wimg, valid = inverse_warp(images[:, c], full[tgt_f], T[(c, tgt_f)], camera)
                    loss_b, _ = losses.reprojection_loss(
                        images[:, tgt_f], [wimg], [valid if lc.ego_mask else None],
                        sources=[images[:, c]] if lc.automask else None,
                        alpha=lc.alpha, clip_percentile=lc.percentile,
                    )  # fmt: skip
                    back.append(loss_b)
                terms["photometric_backward"] = torch.stack(back).mean()
            # cross-sequence distance consistency over every pair, both directions (Eq. 12)
            if lc.csdcl and lc.gamma > 0:
                dc = []
                for i in range(n):
                    for j in range(i + 1, n):
                        for a, bb in ((i, j), (j, i)):
                            sampled, transformed, valid = warp_distance(full[bb], full[a], T[(bb, a)], camera)
                            dc.append(losses.distance_consistency(sampled, transformed, valid))
                terms["distance_consistency"] = torch.stack(dc).sum()
            # edge-aware smoothness at the scale's own resolution (Eq. 11)
            if lc.beta > 0:
                factor = 2**s
                sm = []
                for f in targets:
                    d = dist[s][f]
                    img = images[:, f] if s == 0 else F.avg_pool2d(images[:, f], factor)
                    if img.shape[-2:] != d.shape[-2:]:
                        img = F.interpolate(images[:, f], size=d.shape[-2:], mode="area")
                    vmask = valid_full if s == 0 else (F.avg_pool2d(valid_full.float(), factor) > 0.5)
                    if vmask.shape[-2:] != d.shape[-2:]:
                        vmask = F.interpolate(valid_full.float(), size=d.shape[-2:], mode="nearest") > 0.5
                    sm.append(losses.smoothness_loss(d, img, vmask))
                terms["smoothness"] = torch.stack(sm).mean()
            per_scale[s] = terms
        total, logs = losses.multiscale_total(per_scale, beta=lc.beta, gamma=lc.gamma, mean_over_scales=True)
        logs = dict(logs)
        logs["translation_norm"] = trans.detach().norm(dim=-1).mean()
        logs["distance_mean"] = dist[scales[0]][c].detach().mean()
        self.last_outputs = {"image": images[:, c].detach(), "distance": dist[scales[0]][c].detach(), **info0}
        return total, logs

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
        if self.cfg.optim.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.parameters, self.cfg.optim.grad_clip)
        self.optimizer.step()
        record = {k: float(v) for k, v in logs.items()}
        record.update(grad_norm=float(grad_norm), lr=lr, epoch=self.epoch, step=self.step)
        return record

    # ------------------------------------------------------------------ logging
    def _tb(self):
        if self._writer is None:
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
            from fdn import viz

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

    def train(self) -> dict[str, Any]:
        """Run to the end (epochs, time budget or max_steps); returns a summary dict."""
        t = self.cfg.train
        self.out_dir.mkdir(parents=True, exist_ok=True)
        save_config(self.cfg, self.out_dir / "config.toml")
        t0 = time.monotonic()
        reason = self._stop_reason(t0)
        max_epochs = t.epochs if t.epochs > 0 else sys.maxsize
        if t.time_budget_s > 0 and t.epochs <= 0:
            max_epochs = sys.maxsize
        start_step = self.step
        try:
            reason = self._run_epochs(t0, reason, max_epochs)
        finally:
            if self._writer is not None:
                self._writer.flush()
                self._writer.close()
                self._writer = None
        return {
            "reason": reason,
            "epoch": self.epoch,
            "step": self.step,
            "steps_this_run": self.step - start_step,
            "elapsed_s": self.elapsed_s,
            "checkpoint": str(self.checkpoint_path),
            "final_loss": self.history[-1]["loss"] if self.history else float("nan"),
            "snippets": len(self.dataset),
        }

    def _run_epochs(self, t0: float, reason: str | None, max_epochs: int) -> str:
        from tqdm import tqdm

        t = self.cfg.train
        while reason is None and self.epoch < max_epochs:
            self.dataset.set_epoch(self.epoch)
            batches = self.epoch_batches(self.epoch)[self.step_in_epoch :]
            loader = DataLoader(self.dataset, batch_sampler=batches, collate_fn=collate_snippets,
                                num_workers=t.num_workers)  # fmt: skip
            bar = tqdm(total=self.steps_per_epoch, initial=self.step_in_epoch, desc=f"epoch {self.epoch}",
                       disable=not t.progress, leave=False, dynamic_ncols=True)  # fmt: skip
            try:
                for batch in loader:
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
                    if reason is not None:
                        break
            finally:
                bar.close()
            if reason is None:
                self.epoch += 1
                self.step_in_epoch = 0
            self.elapsed_s += time.monotonic() - t0
            t0 = time.monotonic()
            self.save()
            if reason is None and self.epoch >= max_epochs:
                reason = f"finished {max_epochs} epochs"
        return reason if reason is not None else f"finished {max_epochs} epochs"


def main(argv: Sequence[str] | None = None, prog: str = "fdn train") -> int:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Train FisheyeDistanceNet (self-supervised, scale-aware) on WoodScape-schema sequences.",
    )
    parser.add_argument("--config", default="paper", help="preset (paper, cpu, smoke, kitti) or a TOML file")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. data.dataset=DIR train.batch_size=4 loss.csdcl=false")
    parser.add_argument("--data", help="shorthand for data.dataset=DIR")
    parser.add_argument("--out", default="runs/train", help="output folder (checkpoints, TensorBoard, config)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/checkpoints/last.pt (its configuration, plus any overrides)")
    args = parser.parse_args(list(argv) if argv is not None else None)
    overrides = list(args.overrides)
    if args.data:
        overrides.append(f"data.dataset={args.data}")
    out = Path(args.out)
    if args.resume:
        ckpt = out / "checkpoints" / "last.pt"
        state = load_checkpoint(ckpt)
        cfg = config_from_dict(state["config"], origin=f"{ckpt}: config")
        cfg = apply_overrides(cfg, overrides, origin=f"{ckpt}: config")
        trainer = Trainer(cfg, out, resume=ckpt)
    else:
        cfg = load_config(args.config, overrides)
        trainer = Trainer(cfg, out)
    print(f"{prog}: {len(trainer.dataset)} snippets ({trainer.dataset.num_static_dropped} static dropped), "
          f"{trainer.steps_per_epoch} steps/epoch, device {trainer.device}, out {out}")  # fmt: skip
    try:
        summary = trainer.train()
    except NonFiniteLossError as err:
        print(f"{prog}: stopped: {err}", file=sys.stderr)
        return 1
    print(f"{prog}: {summary['reason']}: epoch {summary['epoch']}, step {summary['step']}, "
          f"loss {summary['final_loss']:.4f}, {summary['elapsed_s']:.0f} s; checkpoint {summary['checkpoint']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
