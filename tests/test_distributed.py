"""Data-parallel training (fdn.training.distributed): 2 CPU processes with gloo on a tiny rendered sequence.

Checked: the weights are bit-identical on both ranks after every step; the
ranks' snippets are disjoint and together are the (seed, epoch) permutation; a
non-finite loss on one rank stops both at the same step (no hang), and so does
a SIGTERM that reaches one rank only (the checkpoint holds that step); a run
interrupted and resumed through ``torchrun ... -m fdn_cli train --resume``
ends with the weights of the uninterrupted run.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fdn.training.distributed import rank_batches

ROOT = Path(__file__).resolve().parents[1]


def test_rank_batches_are_disjoint_and_cover_whole_steps():
    order = torch.randperm(23, generator=torch.Generator().manual_seed(0)).tolist()
    for world in (1, 2, 3, 4):
        for bs in (1, 2, 3):
            shards = [rank_batches(order, bs, r, world) for r in range(world)]
            steps = 23 // (bs * world)
            assert all(len(s) == steps and all(len(b) == bs for b in s) for s in shards)
            for k in range(steps):  # step k of all ranks: the k-th block of world*bs snippets, in rank order
                assert [i for s in shards for i in s[k]] == order[k * world * bs : (k + 1) * world * bs]
            used = [i for s in shards for b in s for i in b]
            assert len(used) == len(set(used)) == steps * bs * world


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _overrides(seq: Path) -> list[str]:
    return [f"data.sequences={json.dumps([str(seq)])}", "data.static_speed_kmh=0.5", "model.deformable=false",
            "data.width=64", "data.height=32", "train.batch_size=1", "train.epochs=10", "train.progress=false",
            "train.num_workers=0", "train.threads=1", "train.max_steps=3"]  # fmt: skip


def _worker(rank: int, world: int, port: int, seq: str, out: str) -> None:
    """One rank: train 3 steps recording weights and snippets; then a poisoned run that must stop."""
    import torch.distributed as dist

    from fdn.config import load_config
    from fdn.training.distributed import DistributedTrainer, from_env
    from fdn.training.train import NonFiniteLossError, TrainingInterrupted

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))  # fmt: skip
    ctx = from_env("cpu", timeout_s=120)
    report: dict = {"steps": []}

    class Probe(DistributedTrainer):
        def train_step(self, batch):
            snippets = self.epoch_batches(self.epoch)[self.step_in_epoch]
            record = super().train_step(batch)
            flat = torch.cat([p.detach().flatten() for p in self.parameters])
            gathered = [torch.empty_like(flat) for _ in range(world)]
            dist.all_gather(gathered, flat)
            report["steps"].append({"epoch": self.epoch, "snippets": snippets, "loss": record["loss"],
                                    "identical": all(torch.equal(g, gathered[0]) for g in gathered),
                                    "changed": not torch.equal(flat, report.get("_last", flat * 0))})  # fmt: skip
            report["_last"] = flat
            return record

    cfg = load_config("smoke", _overrides(Path(seq)))
    trainer = Probe(cfg, Path(out) / "run", context=ctx)
    report["steps_per_epoch"] = trainer.steps_per_epoch
    report["summary"] = trainer.train()
    report.pop("_last")

    poisoned = DistributedTrainer(cfg, Path(out) / "poisoned", context=ctx)
    if rank == 1:  # only rank 1's loss becomes NaN, at its second step
        forward = poisoned.distance_net.module.forward

        def nan_at_step_1(image):
            scale = float("nan") if poisoned.step == 1 else 1.0
            return {s: d * scale for s, d in forward(image).items()}

        poisoned.distance_net.module.forward = nan_at_step_1
    try:
        poisoned.train()
        report["poisoned"] = "no error"
    except NonFiniteLossError as err:
        report["poisoned"] = {"step": poisoned.step, "message": str(err)}

    class SignalOnRank1(DistributedTrainer):
        def train_step(self, batch):
            record = super().train_step(batch)
            if rank == 1 and self.step == 0:  # SIGTERM to rank 1 alone, during its first step
                os.kill(os.getpid(), signal.SIGTERM)
            return record

    stopped = SignalOnRank1(cfg, Path(out) / "signal", context=ctx)
    try:
        stopped.train()
        report["signal"] = "no interrupt"
    except TrainingInterrupted as stop:
        report["signal"] = {"step": stopped.step, "signum": stop.signum}
    dist.destroy_process_group()
    (Path(out) / f"rank{rank}.json").write_text(json.dumps(report))


@pytest.fixture(scope="module")
def tiny_sequence(tmp_path_factory) -> Path:
    """6 rendered frames (albedo) -> 4 snippets of 3: 2 steps per epoch on 2 ranks x batch 1."""
    from synth.sequence import render_sequence

    out = tmp_path_factory.mktemp("dist_render") / "seq"
    render_sequence(out, "city", seed=3, frames=6, size=(128, 96), shading="albedo", spp=1, progress=False)
    return out


@pytest.mark.slow
def test_two_ranks_stay_identical_and_share_the_data(tiny_sequence, tmp_path):
    import torch.multiprocessing as mp

    ctx = mp.start_processes(_worker, args=(2, _free_port(), str(tiny_sequence), str(tmp_path)), nprocs=2,
                             join=False, start_method="spawn")  # fmt: skip
    while not ctx.join(timeout=300):
        pass
    reports = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    for rep in reports:
        assert rep["steps_per_epoch"] == 2 and rep["summary"]["step"] == 3 and len(rep["steps"]) == 3
        assert all(s["identical"] for s in rep["steps"]), "weights differ between the ranks"
        assert all(s["changed"] for s in rep["steps"])
    # disjoint snippets per step, together the (seed, epoch) permutation of the 4 snippets
    for k in range(3):
        a, b = reports[0]["steps"][k], reports[1]["steps"][k]
        assert a["epoch"] == b["epoch"] and not set(a["snippets"]) & set(b["snippets"])
    for epoch in (0,):
        seen = [i for rep in reports for s in rep["steps"] if s["epoch"] == epoch for i in s["snippets"]]
        g = torch.Generator().manual_seed(0 * 100003 + epoch)
        assert sorted(seen) == sorted(torch.randperm(4, generator=g).tolist())
    # the per-rank losses differ (different data), the weights do not
    assert reports[0]["steps"][0]["loss"] != reports[1]["steps"][0]["loss"]
    # rank 1's NaN stopped both ranks at the same step
    for rep in reports:
        assert isinstance(rep["poisoned"], dict) and rep["poisoned"]["step"] == 1, rep["poisoned"]
        assert "non-finite loss" in rep["poisoned"]["message"]
    assert not (tmp_path / "poisoned" / "checkpoints" / "last.pt").exists()
    # SIGTERM on rank 1 only: both ranks finish that step and stop, rank 0 checkpoints it
    for rep in reports:
        assert rep["signal"] == {"step": 1, "signum": int(signal.SIGTERM)}, rep["signal"]
    from fdn.checkpoint import load_checkpoint

    assert load_checkpoint(tmp_path / "signal" / "checkpoints" / "last.pt")["step"] == 1

    # resume through torchrun: 1 step, then --resume to 3 steps == the uninterrupted run above
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_"))}
    out = tmp_path / "cli"
    base = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
            str(_free_port()), "-m", "fdn_cli", "train"]  # fmt: skip
    overrides = [o for o in _overrides(tiny_sequence) if not o.startswith("train.max_steps")]
    for extra in (["--config", "smoke", *overrides, "train.max_steps=1"], ["--resume", "train.max_steps=3"]):
        proc = subprocess.run([*base, *extra, "--out", str(out)], cwd=ROOT, env=env, capture_output=True,
                              text=True, timeout=600)  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
    resumed = load_checkpoint(out / "checkpoints" / "last.pt")
    reference = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert resumed["step"] == reference["step"] == 3
    for name in ("distance_net", "pose_net"):
        assert resumed[name].keys() == reference[name].keys() and not any(k.startswith("module.") for k in resumed[name])
        for key, value in reference[name].items():
            assert torch.equal(resumed[name][key], value), f"{name}.{key} differs after resume"


def test_only_rank_0_writes_the_shared_config(tmp_path):
    """Every rank used to write OUT/config.toml: on --resume rank 0's clean-up of a killed save's
    temp files could delete rank 1's temp config.toml mid-write (rank 1 then died with exit 1)."""
    from types import SimpleNamespace

    from fdn.config import load_config
    from fdn.training.distributed import DistributedTrainer

    cfg = load_config("smoke", [])
    for is_main, written in ((False, False), (True, True)):
        out = tmp_path / f"main_{is_main}"
        out.mkdir()
        rank = DistributedTrainer.__new__(DistributedTrainer)  # no process group: only what _save_config reads
        rank.cfg, rank.out_dir, rank.ctx = cfg, out, SimpleNamespace(is_main=is_main)
        rank._save_config()
        assert (out / "config.toml").is_file() is written
        assert list(out.iterdir()) == ([out / "config.toml"] if written else [])
