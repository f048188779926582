"""fdn.config and fdn.training.train: configuration errors, the training loop on a tiny rendered
sequence (the loss goes down), exact resume, finite losses at zero speed, a clear stop on NaN."""

from __future__ import annotations

import json
import os
import signal
import threading
from pathlib import Path

import pytest
import torch

from fdn.checkpoint import load_checkpoint
from fdn.config import ConfigError, available_presets, config_from_dict, config_to_dict, load_config, save_config
from fdn.data.snippets import SnippetDataset, collate_snippets
from fdn.training.train import NonFiniteLossError, Trainer, TrainingInterrupted
from fdn_cli.train import main


# ----------------------------------------------------------------------------- configuration


def test_presets_load_and_have_the_paper_settings():
    assert {"paper", "cpu", "smoke"} <= set(available_presets())
    paper = load_config("paper")
    assert (paper.data.width, paper.data.height) == (512, 256)
    assert paper.data.crop == [128, 64, 1024, 512] and paper.data.snippet_length == 3
    assert (paper.loss.alpha, paper.loss.beta, paper.loss.gamma, paper.loss.percentile) == (0.85, 0.001, 0.001, 95.0)
    assert (paper.optim.lr, paper.optim.lr_final, paper.train.epochs, paper.train.batch_size) == (1e-4, 1e-5, 25, 20)
    assert paper.model.num_layers == 18 and paper.model.norm == "group" and paper.model.deformable
    assert paper.model.upsample == "pixelshuffle" and paper.data.static_speed_kmh == 2.0
    for name in ("cpu", "smoke"):
        load_config(name)


def test_config_errors_name_file_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[loss]\nbackward_sequense = false\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*loss\.backward_sequense"):
        load_config(bad)
    bad.write_text("[train]\nbatch_size = 'four'\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*train\.batch_size.*integer"):
        load_config(bad)
    bad.write_text("[modle]\nnorm = 'group'\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: modle: unknown section"):
        load_config(bad)
    with pytest.raises(ConfigError, match=r"model\.upsample.*bilinear"):
        load_config("smoke", ["model.upsample=bilinear"])
    with pytest.raises(ConfigError, match=r"unknown preset 'nope'"):
        load_config("nope")
    with pytest.raises(ConfigError, match=r"data\.width: .*multiple of 32"):
        load_config("smoke", ["data.width=100"])


def test_ablation_overrides_and_round_trip(tmp_path):
    cfg = load_config("paper", ["loss.backward_sequence=false", "model.upsample=nearest",
                                "loss.csdcl=false", "model.deformable=false", "train.time_budget_s=60"])  # fmt: skip
    assert not cfg.loss.backward_sequence and cfg.model.upsample == "nearest"
    assert not cfg.loss.csdcl and not cfg.model.deformable and cfg.train.time_budget_s == 60.0
    assert config_from_dict(config_to_dict(cfg)) == cfg
    save_config(cfg, tmp_path / "c.toml")
    again = load_config(tmp_path / "c.toml")
    again.source = cfg.source
    assert again == cfg


# ----------------------------------------------------------------------------- training


@pytest.fixture(scope="session")
def tiny_sequence(tmp_path_factory) -> Path:
    """A tiny rendered sequence (albedo shading), 5 frames at 128x96."""
    from synth.sequence import render_sequence

    out = tmp_path_factory.mktemp("tiny_render") / "seq"
    render_sequence(out, "city", seed=3, frames=5, size=(128, 96), shading="albedo", spp=1)
    return out


def _cfg(seq: Path, *overrides: str):
    return load_config(
        "smoke",
        [f"data.sequences={json.dumps([str(seq)])}", "data.static_speed_kmh=0.5", *overrides],
    )


@pytest.mark.slow
def test_training_lowers_the_loss(tiny_sequence, tmp_path):
    # one fixed batch (2 snippets, no jitter) so that the loss values are comparable
    cfg = _cfg(tiny_sequence, "data.max_snippets=2", "data.color_augmentation=false", "model.deformable=false",
               "optim.lr=5e-4", "train.max_steps=6", "train.epochs=100")  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "run")
    summary = trainer.train()
    losses = [h["loss"] for h in trainer.history]
    assert summary["step"] == 6 and len(losses) == 6
    assert all(torch.isfinite(torch.tensor(losses)))
    assert sum(losses[-2:]) / 2 < 0.97 * sum(losses[:2]) / 2, losses
    # every term of Eq. (13) was computed
    for key in ("photometric_forward", "photometric_backward", "distance_consistency", "smoothness"):
        assert key in trainer.history[0]
    assert (tmp_path / "run" / "checkpoints" / "last.pt").is_file()
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))


@pytest.mark.slow
def test_resume_gives_the_identical_next_step(tiny_sequence, tmp_path):
    overrides = [f"data.sequences={json.dumps([str(tiny_sequence)])}", "data.static_speed_kmh=0.5",
                 "train.epochs=5", "train.progress=false", "model.deformable=false",
                 "data.width=64", "data.height=32", "train.batch_size=1"]  # 3 snippets: 3 steps/epoch
    out = tmp_path / "cli"
    # interrupted run through the command line: 1 step (mid-epoch), then resume for 3 more (into epoch 1)
    assert main(["--config", "smoke", *overrides, "train.max_steps=1", "--out", str(out)]) == 0
    first = load_checkpoint(out / "checkpoints" / "last.pt")
    assert first["step"] == 1 and first["step_in_epoch"] == 1 and first["epoch"] == 0
    assert main(["--resume", "--out", str(out), "train.max_steps=4"]) == 0
    resumed = load_checkpoint(out / "checkpoints" / "last.pt")
    assert resumed["step"] == 4 and resumed["epoch"] == 1 and resumed["step_in_epoch"] == 1
    # uninterrupted reference
    ref = Trainer(load_config("smoke", [*overrides, "train.max_steps=4"]), tmp_path / "ref")
    ref.train()
    assert [h["loss"] for h in resumed["history_tail"]] == [h["loss"] for h in ref.history[1:]]
    for name in ("distance_net", "pose_net"):
        ref_state = getattr(ref, name).state_dict()
        for key, value in resumed[name].items():
            assert torch.equal(value, ref_state[key]), f"{name}.{key} differs after resume"


@pytest.mark.slow
def test_zero_speed_snippet_gives_finite_loss_and_gradients(tiny_sequence, tmp_path):
    cfg = _cfg(tiny_sequence)
    trainer = Trainer(cfg, tmp_path / "run")
    batch = collate_snippets([trainer.dataset[0], trainer.dataset[1]])
    batch["dx"] = torch.zeros_like(batch["dx"])  # the vehicle stands still
    total, logs = trainer.compute_losses(batch)
    assert torch.isfinite(total)
    total.backward()
    grads = [p.grad for p in trainer.parameters if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert logs["photometric_forward"] >= 0


@pytest.mark.parametrize("clip", [0.0, 1e-3])
def test_gradient_clipping_scales_to_the_limit_and_logs_the_norm_before(tiny_sequence, tmp_path, clip):
    """optim.grad_clip: the step's gradients (left in .grad after the step) have the norm
    min(norm, clip), each scaled by the same factor as torch's clip_grad_norm_; the log's
    grad_norm is the norm before clipping."""
    cfg = _cfg(tiny_sequence, "model.deformable=false", "data.width=64", "data.height=32",
               f"optim.grad_clip={clip}")  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "run")
    batch = collate_snippets([trainer.dataset[0], trainer.dataset[1]])
    reference = Trainer(cfg, tmp_path / "reference")
    reference.distance_net.load_state_dict(trainer.distance_net.state_dict())
    reference.pose_net.load_state_dict(trainer.pose_net.state_dict())
    record = trainer.train_step(batch)
    grads = [p.grad for p in trainer.parameters if p.grad is not None]
    after = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])).item()
    assert record["grad_norm"] > 10 * 1e-3  # so that 1e-3 clips
    if clip == 0.0:
        assert after == pytest.approx(record["grad_norm"], rel=1e-5)
        return
    assert after == pytest.approx(clip, rel=1e-4)
    total, _ = reference.compute_losses(batch)  # the same forward and backward, clipped by torch
    total.backward()
    torch.nn.utils.clip_grad_norm_(reference.parameters, clip)
    for mine, theirs in zip(trainer.parameters, reference.parameters):
        if mine.grad is not None:
            torch.testing.assert_close(mine.grad, theirs.grad, rtol=1e-4, atol=1e-9)


def test_nan_stops_with_a_clear_message(tiny_sequence, tmp_path, monkeypatch):
    cfg = _cfg(tiny_sequence, "model.deformable=false", "train.max_steps=3")
    trainer = Trainer(cfg, tmp_path / "run")
    forward = trainer.distance_net.forward

    def poisoned(image):
        return {s: d * float("nan") for s, d in forward(image).items()}

    monkeypatch.setattr(trainer.distance_net, "forward", poisoned)
    with pytest.raises(NonFiniteLossError) as info:
        trainer.train()
    message = str(info.value)
    assert "non-finite loss" in message and "epoch 0" in message and "global step 0" in message
    assert str(tiny_sequence) in message and "frames [" in message
    assert trainer.step == 0 and not (tmp_path / "run" / "checkpoints" / "last.pt").exists()


def test_dataset_of_the_config(tiny_sequence):
    ds = SnippetDataset.from_config(_cfg(tiny_sequence))
    s = ds[0]
    assert s["images"].shape == (3, 3, 64, 96) and s["has_distance"]
    assert s["dx"][0, 1] > 0


def _small(seq: Path, *extra: str) -> list[str]:
    return [f"data.sequences={json.dumps([str(seq)])}", "data.static_speed_kmh=0.5", "train.epochs=5",
            "train.progress=false", "model.deformable=false", "data.width=64", "data.height=32",
            "train.batch_size=1", *extra]  # 3 snippets: 3 steps/epoch  # fmt: skip


@pytest.mark.slow
@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="signals need the main thread")
def test_interrupt_checkpoints_and_resumes_bit_identically(tiny_sequence, tmp_path, monkeypatch):
    """SIGTERM after k = 2 steps (mid-epoch): a checkpoint, then --resume to step 4 gives the
    weights of an uninterrupted 4-step run, bit for bit (CPU)."""
    overrides = _small(tiny_sequence, "train.max_steps=4", "train.checkpoint_every_s=0")
    out = tmp_path / "run"
    trainer = Trainer(load_config("smoke", overrides), out)
    real_step = trainer.train_step

    def step_then_signal(batch):
        record = real_step(batch)
        if trainer.step + 1 == 2:  # the handler only sets a flag: this step completes
            os.kill(os.getpid(), signal.SIGTERM)
        return record

    monkeypatch.setattr(trainer, "train_step", step_then_signal)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingInterrupted) as stop:  # a KeyboardInterrupt: callers stop as on Ctrl-C
        trainer.train()
    assert signal.getsignal(signal.SIGTERM) is before  # handlers restored
    summary = stop.value.summary
    assert stop.value.signum == signal.SIGTERM and "SIGTERM" in summary["reason"] and summary["step"] == 2
    state = load_checkpoint(out / "checkpoints" / "last.pt")
    assert (state["epoch"], state["step"], state["step_in_epoch"]) == (0, 2, 2)
    resumed = Trainer(load_config("smoke", overrides), out, resume=True)
    assert resumed.train()["step"] == 4
    reference = Trainer(load_config("smoke", overrides), tmp_path / "ref")
    reference.train()
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in reference.history[2:]]
    for name in ("distance_net", "pose_net"):
        ref_state = getattr(reference, name).state_dict()
        for key, value in getattr(resumed, name).state_dict().items():
            assert torch.equal(value, ref_state[key]), f"{name}.{key} differs after the interrupted run"


def test_step_interval_checkpoints(tiny_sequence, tmp_path, monkeypatch):
    saved: list[tuple[int, int]] = []
    for every, expected in ((1e-9, [(1, 1), (2, 2)]), (300.0, [(2, 2)])):
        saved.clear()
        cfg = load_config("smoke", _small(tiny_sequence, "train.max_steps=2", f"train.checkpoint_every_s={every}"))
        trainer = Trainer(cfg, tmp_path / f"run{every}")
        real_save = trainer.save

        def recording_save(path=None, trainer=trainer, real_save=real_save):
            saved.append((trainer.step, trainer.step_in_epoch))
            return real_save(path)

        monkeypatch.setattr(trainer, "save", recording_save)
        trainer.train()
        assert saved == expected, (every, saved)


def test_the_loss_never_reads_the_ground_truth(tiny_sequence, tmp_path):
    """Poisoned ground truth in the batch (NaN distance and poses) leaves the loss bit-identical."""
    trainer = Trainer(_cfg(tiny_sequence, "model.deformable=false"), tmp_path / "run")
    ds = SnippetDataset.from_config(trainer.cfg, augment=False, load_distance=True, load_pose=True)
    batch = collate_snippets([ds[0]])
    assert batch["has_distance"].all() and batch["has_pose"].all()
    clean, _ = trainer.compute_losses(batch)
    for key in ("distance", "T_gt", "T_world_camera"):
        batch[key] = torch.full_like(batch[key], float("nan"))
    poisoned, _ = trainer.compute_losses(batch)
    assert torch.isfinite(clean) and torch.equal(clean, poisoned)


# ----------------------------------------------------------------------------- the run folder (issue 22)

_HOLD_LOCK = """
import sys, time
from fdn.training.run_dir import RunLock
with RunLock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_out_folder_holding_a_run_or_foreign_files_is_refused(tiny_sequence, tmp_path, capsys):
    from fdn_cli import main as fdn

    args = ["train", "--config", "smoke", *_small(tiny_sequence, "train.max_steps=1")]
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.toml").write_text("# a previous run\n")
    for argv, needles in (
        ([*args, "--out", str(run)], ["holds a training run (config.toml)", "--resume", "--overwrite"]),
        ([*args, "--resume", "--out", str(run)], ["no checkpoints/last.pt"]),
    ):
        assert fdn(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and all(n in err for n in needles) and str(run) in err, err
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"x")
    for extra in ([], ["--overwrite"]):
        assert fdn([*args, *extra, "--out", str(foreign)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "not empty and holds no training run (holiday.jpg)" in err, err
    assert sorted(p.name for p in foreign.iterdir()) == [".fdn-train.lock", "holiday.jpg"]
    # --overwrite replaces the run's own files, keeps the user's, and trains
    (run / "tensorboard").mkdir()
    (run / "tensorboard" / "events.out.tfevents.old").write_bytes(b"old")
    (run / "eval").mkdir()
    assert fdn([*args, "--overwrite", "--out", str(run)]) == 0
    assert not (run / "tensorboard" / "events.out.tfevents.old").exists() and (run / "eval").is_dir()
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 1
    assert "# a previous run" not in (run / "config.toml").read_text()


def test_a_second_trainer_on_the_same_folder_is_refused_naming_the_pid(tiny_sequence, tmp_path, capsys):
    import subprocess
    import sys

    from fdn_cli import main as fdn

    out = tmp_path / "run"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        for extra in ([], ["--resume"], ["--overwrite"]):
            code = fdn(["train", "--config", "smoke", *_small(tiny_sequence), *extra, "--out", str(out)])
            err = capsys.readouterr().err.strip()
            assert code == 2 and len(err.splitlines()) == 1, err
            assert f"pid {holder.pid}" in err and "another training run" in err and str(out) in err, err
    finally:
        holder.kill()
        holder.wait()
    # the kernel released the killed holder's lock: the folder trains (the lock file is no run)
    assert fdn(["train", "--config", "smoke", *_small(tiny_sequence, "train.max_steps=1"), "--out", str(out)]) == 0


def test_the_lock_is_held_while_training_and_by_rank_0_alone(tiny_sequence, tmp_path, monkeypatch):
    import fcntl

    from fdn.training.distributed import Context, DistributedTrainer
    from fdn.training.run_dir import LOCK_NAME

    trainer = Trainer(load_config("smoke", _small(tiny_sequence, "train.max_steps=1")), tmp_path / "run")
    real_step = trainer.train_step
    seen: list[bool] = []

    def step_and_probe(batch):
        # another open file description of the lock file: blocked while this trainer holds it
        with open(tmp_path / "run" / LOCK_NAME, "rb") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                seen.append(False)
            except BlockingIOError:
                seen.append(True)
        return real_step(batch)

    monkeypatch.setattr(trainer, "train_step", step_and_probe)
    trainer.train()
    assert seen == [True]
    assert (tmp_path / "run" / LOCK_NAME).read_text().strip() == str(os.getpid())
    # after train() the lock is free again
    with open(tmp_path / "run" / LOCK_NAME, "rb") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    # ranks other than 0 share the folder without locking it
    rank1 = DistributedTrainer.__new__(DistributedTrainer)
    rank1.ctx = Context(1, 2, 1, torch.device("cpu"), "gloo")
    rank1.out_dir = tmp_path / "other"
    with rank1._run_lock():
        assert not (tmp_path / "other" / LOCK_NAME).exists()


@pytest.mark.parametrize("workers", [0, 2])
def test_a_data_error_in_a_loader_worker_is_the_same_one_line(tiny_sequence, tmp_path, capsys, workers):
    """A corrupt ground-truth file read by a worker (train.num_workers > 0) gives the reader's own line,
    as in one process (before: "Caught FormatError in DataLoader worker process 0" and its traceback)."""
    import shutil

    import numpy as np

    from fdn_cli import main as fdn

    seq = tmp_path / "seq"
    shutil.copytree(tiny_sequence, seq)
    for p in sorted((seq / "distance").glob("*.npy")):
        d = np.load(p)
        d[0, 0] = np.nan
        np.save(p, d)
    argv = ["train", "--config", "smoke", *_small(seq, "train.max_steps=1"), "train.supervision=gt_distance",
            f"train.num_workers={workers}", "--out", str(tmp_path / "run")]  # fmt: skip
    assert fdn(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"fdn train: error: {seq / 'distance'}") and "ground-truth distance has 1 NaN" in err, err


def _spy_on_the_objective(monkeypatch) -> list[tuple[tuple, dict]]:
    """The (args, kwargs) of every fdn.objective.objective call from now on (the call itself unchanged)."""
    from fdn.objective import objective

    calls = []
    original = objective.objective

    def spy(*args, **kwargs):
        calls.append((args, kwargs))
        return original(*args, **kwargs)

    monkeypatch.setattr(objective, "objective", spy)
    return calls


def test_the_automask_identity_limit_applies_from_its_step(tiny_sequence, tmp_path, monkeypatch):
    """loss.automask_identity_limit_from_step: Eq. (10) alone before that optimiser step, the limit from it on."""
    from fdn.objective import objective

    trainer = Trainer(_cfg(tiny_sequence, "model.deformable=false", "loss.automask_identity_limit=0.02",
                           "loss.automask_identity_limit_from_step=3"), tmp_path / "run")  # fmt: skip
    calls = _spy_on_the_objective(monkeypatch)
    batch = collate_snippets([SnippetDataset.from_config(trainer.cfg, augment=False)[0]])
    for step in (0, 2, 3, 7):
        trainer.step = step
        trainer.compute_losses(batch)
    seen = [args[4].automask_identity_limit for args, _ in calls]
    assert seen == [0.0, 0.0, 0.02, 0.02]
    assert objective.ObjectiveOptions(automask_identity_limit=0.02).at_step(0).automask_identity_limit == 0.02
    with pytest.raises(ValueError, match="automask_identity_limit_from_step must be >= 0"):
        objective.ObjectiveOptions(automask_identity_limit_from_step=-1)


def test_the_oracle_limits_the_automask_beyond_the_true_distance(tiny_sequence, tmp_path, monkeypatch):
    """loss.automask_limit_oracle_m: the objective gets where the true distance is beyond it, for every frame."""
    trainer = Trainer(_cfg(tiny_sequence, "model.deformable=false", "loss.automask_identity_limit=0.02",
                           "loss.automask_limit_oracle_m=10"), tmp_path / "run")  # fmt: skip
    calls = _spy_on_the_objective(monkeypatch)
    batch = collate_snippets([trainer.dataset[0]])  # the oracle's training set reads the ground truth
    assert bool(batch["has_distance"].all())
    total, _ = trainer.compute_losses(batch)
    assert torch.isfinite(total)
    where = calls[0][1]["limit_where"]
    assert sorted(where) == list(range(batch["images"].shape[1]))
    for f, mask in where.items():
        assert torch.equal(mask, batch["distance"][:, f] > 10)
    assert 0 < float(where[1].float().mean()) < 1


def test_the_predicted_selection_limits_the_automask_beyond_the_network_distance(tiny_sequence, tmp_path,
                                                                                  monkeypatch):  # fmt: skip
    """loss.automask_limit_predicted_m: the objective gets where the network's own distance (upsampled to the
    input size, no gradient) is beyond it, for every frame the network predicts; a known ramp stands in for it."""
    trainer = Trainer(_cfg(tiny_sequence, "model.deformable=false", "loss.automask_identity_limit=0.02",
                           "loss.automask_limit_predicted_m=10"), tmp_path / "run")  # fmt: skip
    calls = _spy_on_the_objective(monkeypatch)
    batch = collate_snippets([trainer.dataset[0]])
    b, n, _, h, w = batch["images"].shape
    assert not bool(torch.as_tensor(batch.get("has_distance", False)).any())  # no truth read for it
    real = trainer.distance_net
    finest = []

    def ramp(x):  # the real network's scales and shapes, its finest map a ramp 1-30 m down the rows
        out = real(x)
        s0 = min(out)
        finest.append(tuple(out[s0].shape[-2:]))
        rows = torch.linspace(1.0, 30.0, out[s0].shape[-2]).view(1, 1, -1, 1)
        out[s0] = out[s0] * 0 + rows  # still in the graph, so the objective's backward would run
        return out

    monkeypatch.setattr(trainer, "distance_net", ramp)
    total, logs = trainer.compute_losses(batch)
    assert torch.isfinite(total)
    where = calls[0][1]["limit_where"]
    assert sorted(where) == list(range(n))  # the backward sequence and CSDCL predict every frame
    assert finest == [(h, w)]  # the finest scale at the input size: the mask is the ramp's rows beyond 10 m
    expected = torch.linspace(1.0, 30.0, h).view(1, 1, -1, 1).expand(b, 1, h, w) > 10
    for mask in where.values():
        assert mask.shape == (b, 1, h, w) and mask.dtype == torch.bool
        assert torch.equal(mask, expected)
    assert 0 < float(expected.float().mean()) < 1
    assert float(logs["automask_limit_where"]) == pytest.approx(float(expected.float().mean()))  # logged


def test_the_predicted_selection_and_the_oracle_are_exclusive(tiny_sequence):
    with pytest.raises(ConfigError, match="loss.automask_limit_predicted_m.*set one of them"):
        _cfg(tiny_sequence, "loss.automask_limit_oracle_m=10", "loss.automask_limit_predicted_m=10")
