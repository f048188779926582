"""The oracle ladder's switches (train.supervision), PoseNet's input order and initial
translation, and ground-truth validation while training, on a tiny rendered sequence."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from fdn.config import load_config
from fdn.data.snippets import collate_snippets
from fdn.evaluation.curve import load_curve
from fdn.geometry.pose import invert_transform, pose_to_transform
from fdn.nn.networks import travel_direction
from fdn.training.train import Trainer


@pytest.fixture(scope="module")
def tiny_sequence(tmp_path_factory) -> Path:
    from synth.sequence import render_sequence

    out = tmp_path_factory.mktemp("ladder_render") / "seq"
    render_sequence(out, "city", seed=5, frames=4, size=(128, 96), shading="albedo", spp=1)
    return out


def _cfg(seq: Path, *overrides: str):
    return load_config("smoke", [f"data.sequences={json.dumps([str(seq)])}", "data.static_speed_kmh=0.5",
                                 "model.deformable=false", "data.color_augmentation=false", *overrides])  # fmt: skip


def _batch(trainer: Trainer) -> dict:
    return collate_snippets([trainer.dataset[0], trainer.dataset[1]])


def _poses_json(seq: Path) -> list[np.ndarray]:
    return [np.asarray(p["T_world_camera"], dtype=np.float64) for p in json.loads((seq / "poses.json").read_text())]


def test_gt_pose_oracle_never_calls_posenet_and_uses_the_true_motion(tiny_sequence, tmp_path, monkeypatch):
    trainer = Trainer(_cfg(tiny_sequence, "train.supervision=gt_pose"), tmp_path / "run")
    batch = _batch(trainer)

    def no_posenet(*args):
        raise AssertionError("PoseNet called under train.supervision = gt_pose")

    monkeypatch.setattr(trainer.pose_net, "forward", no_posenet)
    total, _ = trainer.compute_losses(batch)
    assert torch.isfinite(total)
    poses = trainer.ground_truth_poses(batch, batch["dx"])
    world = _poses_json(tiny_sequence)
    for k in range(2):
        f = batch["frames"][k].tolist()
        for s in (0, 2):
            T = np.linalg.inv(world[f[s]]) @ world[f[1]]  # T_s_c by hand
            t = T[:3, 3] / np.linalg.norm(T[:3, 3]) * float(batch["dx"][k, 1, s])  # scaled to dx, as PoseNet's
            np.testing.assert_allclose(poses[(s, 1)][k, :3, :3].numpy(), T[:3, :3], atol=1e-5)
            np.testing.assert_allclose(poses[(s, 1)][k, :3, 3].numpy(), t, atol=1e-5)
        T20 = np.linalg.inv(world[f[2]]) @ world[f[0]]  # a composed pair keeps the rotation exactly
        np.testing.assert_allclose(poses[(2, 0)][k, :3, :3].numpy(), T20[:3, :3], atol=1e-5)


def test_gt_distance_oracle_is_log_l1_on_the_ground_truth(tiny_sequence, tmp_path):
    trainer = Trainer(_cfg(tiny_sequence, "train.supervision=gt_distance", "loss.num_scales=1", "train.precision=float32",
                           "loss.backward_sequence=false", "loss.csdcl=false"), tmp_path / "run")  # fmt: skip
    assert trainer.dataset.load_distance and not trainer.dataset.load_pose
    batch = _batch(trainer)
    total, _ = trainer.compute_losses(batch)
    with torch.no_grad():
        pred = trainer.distance_net(batch["images_aug"][:, 1])[0]
    gt = batch["distance"][:, 1]
    valid = gt > 0
    expect = (pred.log() - gt.clamp_min(1e-6).log()).abs()[valid].mean()
    assert float(total.detach()) == pytest.approx(float(expect), rel=1e-5)
    total.backward()
    assert all(p.grad is None for p in trainer.pose_net.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trainer.distance_net.parameters())


@pytest.mark.parametrize("order", ["temporal", "target_first", "chain"])
def test_pose_order_feeds_pairs_and_inverts_the_past(tiny_sequence, tmp_path, order):
    trainer = Trainer(_cfg(tiny_sequence, f"model.pose_order={order}"), tmp_path / order)
    calls = []
    euler = torch.tensor([0.01, -0.02, 0.03])
    trans = torch.tensor([0.1, 0.2, -0.9])

    def stub(first, second):
        calls.append((first.clone(), second.clone()))
        b = first.shape[0]
        return euler.expand(b, 3), trans.expand(b, 3)

    trainer.pose_net.forward = stub
    images = torch.rand(2, 3, 3, 64, 96)
    dx = torch.full((2, 3, 3), 2.0)
    poses, _ = trainer.predict_poses(images, dx)
    first, second = calls[0]

    def pairs(a, b):  # batch-major, sources inner: [B * S, 3, H, W]
        return torch.stack([images[:, a], images[:, b]], 1).reshape(-1, 3, 64, 96)

    M = pose_to_transform(euler[None], trans[None] / trans.norm() * 2.0)[0]
    if order in ("temporal", "chain"):  # pairs (0, 1) and (1, 2); the past pair's output is T_1_0 (3 frames: same)
        torch.testing.assert_close(first, pairs(0, 1))
        torch.testing.assert_close(second, pairs(1, 2))
        torch.testing.assert_close(poses[(0, 1)][0], invert_transform(M))
    else:  # pairs (1, 0) and (1, 2): T_s_c directly
        torch.testing.assert_close(first, pairs(1, 1))
        torch.testing.assert_close(second, pairs(0, 2))
        torch.testing.assert_close(poses[(0, 1)][0], M)
    torch.testing.assert_close(poses[(2, 1)][0], M)
    torch.testing.assert_close(poses[(1, 2)][0], invert_transform(M))


def test_pose_init_points_the_translation_against_the_travel(tiny_sequence, tmp_path):
    travel = Trainer(_cfg(tiny_sequence, "model.pose_init=travel"), tmp_path / "a")
    d = travel_direction(travel.dataset.cameras[0].T_vehicle_camera)
    bias = travel.pose_net.decoder.pose2.bias[3:].detach().double().numpy()
    np.testing.assert_allclose(bias / np.linalg.norm(bias), -d, atol=1e-6)
    with torch.no_grad():
        _, t = travel.pose_net.snippet(_batch(travel)["images"], 1, [0, 2], "temporal")
    cos = (t.double().numpy() @ -d) / np.linalg.norm(t.double().numpy(), axis=-1)
    assert (cos > 0.99).all()  # T_later_earlier: points come closer to a front camera
    rand = Trainer(_cfg(tiny_sequence, "model.pose_init=random"), tmp_path / "b")
    torch.manual_seed(0)
    assert not torch.allclose(rand.pose_net.decoder.pose2.bias[3:], travel.pose_net.decoder.pose2.bias[3:])


@pytest.mark.slow
def test_validation_writes_the_curve_and_is_not_training_time(tiny_sequence, tmp_path):
    cfg = _cfg(tiny_sequence, "train.max_steps=2", "train.epochs=100", "train.val_every=1", "train.val_frames=2",
               "train.val_snippets=2", "data.max_snippets=2")  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "run")
    validate = trainer.validate

    def slow_validate(train_s):
        time.sleep(1.0)
        return validate(train_s)

    trainer.validate = slow_validate
    t0 = time.monotonic()
    summary = trainer.train()
    wall = time.monotonic() - t0
    curve = load_curve(tmp_path / "run" / "curve.json")
    assert [p["step"] for p in curve["points"]] == [0, 1, 2]
    assert summary["curve"] == str(tmp_path / "run" / "curve.json")
    for p in curve["points"]:
        assert set(p["metrics"]) == {"80", "40", "30"} and p["metrics"]["40"]["abs_rel"] > 0
        assert p["scale"]["40"] > 0 and p["pose"]["pairs"] == 4 and p["pose"]["rotation_deg"] >= 0
    assert [p["elapsed_s"] for p in curve["points"]] == sorted(p["elapsed_s"] for p in curve["points"])
    assert summary["elapsed_s"] < wall - 2.5  # three validations of >= 1 s each are not training time
