"""Data-parallel training on several processes: ``torchrun --nproc_per_node N -m fdn_cli train ...``.

torchrun sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT;
:func:`from_env` joins the process group (NCCL on CUDA, one GPU per local rank;
gloo on the CPU) and :class:`DistributedTrainer` runs the ordinary
:class:`fdn.training.train.Trainer` step on every rank with these differences:

* both networks are wrapped in DistributedDataParallel: gradients are averaged
  over the ranks in ``backward``, so every rank applies the same Adam update and
  the weights stay identical (DDP also broadcasts rank 0's initial weights);
* data: the epoch's permutation depends on (seed, epoch) only, as in one
  process; step k of rank r takes snippets
  ``order[(k*N + r)*B : (k*N + r + 1)*B]`` (B = train.batch_size per rank, N
  ranks), so the shards are disjoint and deterministic and one step consumes
  N*B snippets (``steps_per_epoch = len // (N*B)``);
* a non-finite loss on any rank is shared before ``backward`` (an all-reduce),
  so every rank raises NonFiniteLossError at the same step instead of the
  others waiting forever in the gradient all-reduce; the stop decision (time
  budget, max_steps) and the time-budget learning-rate drop are agreed the same
  way (any rank stops -> all stop; the earliest drop step wins);
* SIGINT/SIGTERM (torchrun forwards SIGTERM to every rank) is agreed the same
  way at the next step boundary: every rank finishes that step and stops, rank 0
  writes the checkpoint. (Ctrl-C in a terminal also reaches the data-loader
  workers when train.num_workers > 0; their loaders then fail before the step
  boundary and the ranks stop without that last checkpoint: stop torchrun with
  SIGTERM for a clean stop);
* rank 0 alone logs (TensorBoard, progress bar) and writes checkpoints
  (periodic ones by its own clock); every rank reads the same checkpoint on
  ``--resume``. Checkpoints hold the plain networks (no DDP prefix): eval,
  predict and export read them unchanged.
"""

from __future__ import annotations

import copy
import datetime
import os
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from fdn.config import Config
from fdn.errors import UserError
from fdn.training.train import Trainer

__all__ = ["Context", "DistributedTrainer", "from_env", "rank_batches"]


@dataclass
class Context:
    """This process's place in the group: rank, world size, local rank, device, backend."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is true on any rank (a collective: call it on all ranks)."""
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def min_int(self, value: int) -> int:
        """The minimum of ``value`` over the ranks (a collective)."""
        t = torch.tensor([value], dtype=torch.int64, device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MIN)
        return int(t.item())


def from_env(device: str = "auto", timeout_s: float = 600.0) -> Context:
    """Join the process group torchrun described in the environment (RANK, WORLD_SIZE, LOCAL_RANK).

    device: the configuration's train.device. "auto" or "cuda" -> cuda:LOCAL_RANK with
    NCCL when CUDA is available, else the CPU with gloo; "cpu" -> gloo.
    """
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    use_cuda = device != "cpu" and torch.cuda.is_available()
    if use_cuda:
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
        backend = "nccl"
    else:
        dev, backend = torch.device("cpu"), "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend, rank=rank, world_size=world, timeout=datetime.timedelta(seconds=timeout_s))
    return Context(rank, world, local, dev, backend)


def rank_batches(order: list[int], batch_size: int, rank: int, world_size: int) -> list[list[int]]:
    """Rank ``rank``'s batches of one epoch: step k takes order[(k*N + r)*B : (k*N + r + 1)*B].

    Drops the tail that does not fill a step on every rank (as one process drops
    its last short batch), so every rank takes the same number of steps.
    """
    steps = len(order) // (batch_size * world_size)
    return [order[(k * world_size + rank) * batch_size : (k * world_size + rank + 1) * batch_size]
            for k in range(steps)]  # fmt: skip


class _DDP(DistributedDataParallel):
    """DDP whose state dict is the wrapped module's: checkpoints stay plain (no 'module.' prefix)."""

    def state_dict(self, *args: Any, **kwargs: Any) -> dict[str, Any]:  # type: ignore[override]
        return self.module.state_dict(*args, **kwargs)

    def load_state_dict(self, *args: Any, **kwargs: Any) -> Any:  # type: ignore[override]
        return self.module.load_state_dict(*args, **kwargs)


class DistributedTrainer(Trainer):
    """:class:`fdn.training.train.Trainer` on one rank of a data-parallel group (see the module docstring).

    ``context`` defaults to :func:`from_env` (the process group torchrun set up).
    The other arguments are the Trainer's.
    """

    def __init__(self, config: Config, out_dir: Any = None, dataset: Any = None, resume: Any = False,
                 context: Context | None = None) -> None:
        ctx = context if context is not None else from_env(config.train.device)
        cfg = copy.deepcopy(config)
        cfg.train.device = str(ctx.device)
        if not ctx.is_main:
            cfg.train.progress = False
        self.ctx = ctx
        super().__init__(cfg, out_dir, dataset=dataset, resume=resume)
        self.cfg.train.device = config.train.device  # the checkpoint keeps the user's choice
        n, bs = len(self.dataset), cfg.train.batch_size
        if n < bs * ctx.world_size:
            raise UserError(f"{n} training snippets cannot fill one step of {ctx.world_size} ranks x "
                            f"train.batch_size = {bs}; lower train.batch_size or use fewer processes")
        self.steps_per_epoch = n // (bs * ctx.world_size)
        t, o = cfg.train, cfg.optim
        if t.time_budget_s <= 0 and o.final_fraction > 0:  # the epoch-mode drop, in this group's steps
            drop_epoch = t.epochs - int(round(o.final_fraction * t.epochs))
            self.schedule.drop_step = drop_epoch * self.steps_per_epoch
        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        self.distance_net = _DDP(self.distance_net, device_ids=ids)
        self.pose_net = _DDP(self.pose_net, device_ids=ids)

    def epoch_batches(self, epoch: int) -> list[list[int]]:
        """This rank's share of the epoch's (seed, epoch) permutation; see :func:`rank_batches`."""
        g = torch.Generator().manual_seed(self.cfg.train.seed * 100003 + epoch)
        order = torch.randperm(len(self.dataset), generator=g).tolist()
        return rank_batches(order, self.cfg.train.batch_size, self.ctx.rank, self.ctx.world_size)

    def compute_losses(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        total, logs = super().compute_losses(batch)
        # agreed before backward: every rank raises at this step, none waits in the all-reduce
        if self.ctx.any(not bool(torch.isfinite(total.detach()))) and torch.isfinite(total.detach()):
            total = total * float("nan")  # another rank's loss is not finite
        return total, logs

    def train_step(self, batch: dict[str, Any]) -> dict[str, float]:
        if self.cfg.train.time_budget_s > 0:  # the time-based lr drop: the earliest rank's step
            none = 2**62
            drop = self.ctx.min_int(none if self.schedule.drop_step is None else self.schedule.drop_step)
            self.schedule.drop_step = None if drop == none else drop
        return super().train_step(batch)

    def _stop_reason(self, t0: float) -> str | None:
        """The stop decision and any SIGINT/SIGTERM, agreed by all ranks at this step boundary."""
        reason = super()._stop_reason(t0)
        pending = self.__dict__.get("_pending_signal") or 0
        t = torch.tensor([1 if reason is not None else 0, pending], dtype=torch.int64, device=self.ctx.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        if int(t[1]) > 0:  # a signal on any rank stops every rank after this same step
            self.__dict__["_agreed_signal"] = int(t[1])
        if int(t[0]) and reason is None:
            reason = "another rank stopped (time budget)"
        return reason

    # The trainer's signal handler sets ``_interrupted``; every rank must stop after the same
    # step, so the handler's value stays pending until _stop_reason has agreed on it.
    @property
    def _interrupted(self) -> int | None:  # type: ignore[override]
        return self.__dict__.get("_agreed_signal")

    @_interrupted.setter
    def _interrupted(self, value: int | None) -> None:
        if value is None:  # (re)start: nothing pending
            self.__dict__["_agreed_signal"] = self.__dict__["_pending_signal"] = None
        else:
            self.__dict__["_pending_signal"] = value

    def _log(self, record: dict[str, float]) -> None:
        if self.ctx.is_main:
            super()._log(record)

    def _run_lock(self) -> AbstractContextManager[Any]:
        # one lock per run, not per process: rank 0 holds it for the group (the ranks share --out)
        return super()._run_lock() if self.ctx.is_main else nullcontext()

    def _save_config(self) -> None:
        # rank 0 alone writes the shared folder's config.toml: a second writer's temp file could
        # be taken for a killed save's by rank 0's resume clean-up and deleted under it
        if self.ctx.is_main:
            super()._save_config()

    def save(self, path: Any = None) -> Any:
        # rank 0 writes (atomically), the others do nothing: no collective here, because the
        # trainer's mid-epoch checkpoints follow each rank's own clock
        return super().save(path) if self.ctx.is_main else Path(path or self.checkpoint_path)
