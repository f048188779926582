"""``fdn train``: the command line of fdn.training (one process, or one rank under torchrun).

``fdn train --config FILE|preset [key=value ...] [--data DIR] [--out DIR] [--resume | --overwrite]``
(fdn.training.run_dir: a new run needs an empty folder, one trainer per folder);
under ``torchrun`` (WORLD_SIZE > 1) every rank runs
:class:`fdn.training.distributed.DistributedTrainer` instead of
:class:`fdn.training.train.Trainer`. Here, above both, so that neither of them has to
import the other to choose.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
from contextlib import nullcontext
from pathlib import Path
from typing import Sequence

import torch

from fdn.checkpoint import architecture_changes, check_output_dir, checkpoint_config, load_checkpoint
from fdn.config import apply_overrides, load_config
from fdn.errors import UserError
from fdn.training.distributed import DistributedTrainer
from fdn.training.run_dir import RunLock, check_run_dir, clear_run
from fdn.training.train import NonFiniteLossError, Trainer, TrainingInterrupted

__all__ = ["main"]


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
    run = parser.add_mutually_exclusive_group()
    run.add_argument("--resume", action="store_true",
                     help="continue from OUT/checkpoints/last.pt (its configuration, plus any overrides)")
    run.add_argument("--overwrite", action="store_true",
                     help="replace the run in OUT (its checkpoints, TensorBoard, curve and config) with a new one")
    args = parser.parse_args(list(argv) if argv is not None else None)
    overrides = list(args.overrides)
    if args.data:
        overrides.append(f"data.dataset={args.data}")
    out = check_output_dir(args.out)
    rank = int(os.environ.get("RANK", "0"))
    # rank 0 holds the lock for the whole group (torchrun's ranks share --out); taken before the
    # folder is checked, so a second `fdn train` is told who is training there, not what is there
    with RunLock(out) if rank == 0 else nullcontext():
        check_run_dir(out, resume=args.resume, overwrite=args.overwrite)
        return _train(args, overrides, out, rank, prog)


def _train(args: argparse.Namespace, overrides: list[str], out: Path, rank: int, prog: str) -> int:
    if args.resume:
        ckpt = out / "checkpoints" / "last.pt"
        saved = checkpoint_config(load_checkpoint(ckpt), ckpt)
        cfg = apply_overrides(copy.deepcopy(saved), overrides, origin=f"{ckpt}: config")
        changed = architecture_changes(saved, cfg)
        if changed:  # before building anything: the weights could not be loaded
            raise UserError(f"--resume {ckpt}: cannot change the architecture of a run: {', '.join(changed)}")
        trainer = _trainer_class()(cfg, out, resume=ckpt)
    else:
        cfg = load_config(args.config, overrides)
        trainer = _trainer_class()(cfg, out)
    if rank == 0:  # under torchrun only rank 0 reports progress
        print(f"{prog}: {len(trainer.dataset)} snippets ({trainer.dataset.num_static_dropped} static dropped), "
              f"{trainer.steps_per_epoch} steps/epoch, device {trainer.device}, out {out}")  # fmt: skip
    if args.overwrite and rank == 0:  # only once the new run's configuration and data have loaded
        removed = clear_run(out)
        if removed:
            print(f"{prog}: --overwrite: removed the previous run's {', '.join(removed)} from {out}")
    try:
        summary = trainer.train()
    except NonFiniteLossError as err:
        print(f"{prog}: stopped{f' (rank {rank})' if _distributed() else ''}: {err}", file=sys.stderr)
        return 1
    except TrainingInterrupted as stop:
        if rank == 0:
            print(f"{prog}: {stop}; continue with: {prog} --resume --out {out}", file=sys.stderr)
        return 128 + stop.signum  # the shell's convention for a signal
    finally:
        if _distributed() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    if rank == 0:
        print(f"{prog}: {summary['reason']}: epoch {summary['epoch']}, step {summary['step']}, "
              f"loss {summary['final_loss']:.4f}, {summary['elapsed_s']:.0f} s; checkpoint {summary['checkpoint']}")
    return 0


def _distributed() -> bool:
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def _trainer_class() -> type[Trainer]:
    """Trainer, or under torchrun (WORLD_SIZE > 1) DistributedTrainer."""
    if _distributed():
        return DistributedTrainer
    return Trainer
