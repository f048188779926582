"""loss.max_offset_by_scale: each scale's terms use only the frames within its offset of the target."""

from __future__ import annotations

import math

import pytest
import torch

from fdn.config import ConfigError, load_config
from fdn.geometry.camera import FisheyeCamera
from fdn.objective import objective


def test_frames_at_reads_one_entry_per_scale_and_the_last_beyond():
    options = objective.ObjectiveOptions(max_offset_by_scale=(1, 1, 2))
    assert options.frames_at(0, 5) == [1, 2, 3]
    assert options.frames_at(2, 5) == [0, 1, 2, 3, 4]
    assert options.frames_at(9, 5) == [0, 1, 2, 3, 4]
    assert objective.ObjectiveOptions().frames_at(0, 5) == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match=">= 1"):
        objective.ObjectiveOptions(max_offset_by_scale=(0,))


def _snippet(front_calibration, n: int):
    camera = FisheyeCamera.from_woodscape(front_calibration).resized(64, 48)
    g = torch.Generator().manual_seed(1)
    images = torch.rand(1, n, 3, 48, 64, generator=g, dtype=torch.float64)
    world = []
    for f in range(n):
        T = torch.eye(4, dtype=torch.float64)
        a = 0.01 * (f - n // 2)
        T[:3, :3] = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]],
                                 dtype=torch.float64)  # fmt: skip
        T[:3, 3] = torch.tensor([0.0, 0.0, 0.4 * (f - n // 2)], dtype=torch.float64)
        world.append(T)
    poses = {(a, b): (torch.linalg.inv(world[a]) @ world[b])[None] for a in range(n) for b in range(n) if a != b}
    maps = {s: {f: 4.0 + 3.0 * torch.rand(1, 1, 48 >> s, 64 >> s, generator=g, dtype=torch.float64)
                for f in range(n)} for s in range(2)}  # fmt: skip
    return camera, images, maps, poses


def test_a_five_frame_snippet_limited_to_offset_one_is_the_three_frame_objective(front_calibration):
    """At offset 1 the 5-frame objective's terms are those of frames 1, 2, 3 alone; at the scale
    allowed offset 2 they differ (more sources, more pairs)."""
    camera, images, maps, poses = _snippet(front_calibration, 5)
    limited = objective.objective(images, maps, poses, camera, objective.ObjectiveOptions(max_offset_by_scale=(1, 2)))
    sub = {s: {f - 1: m[f] for f in (1, 2, 3)} for s, m in maps.items()}
    sub_poses = {(a - 1, b - 1): T for (a, b), T in poses.items() if a in (1, 2, 3) and b in (1, 2, 3)}
    three = objective.objective(images[:, 1:4], sub, sub_poses, camera, objective.ObjectiveOptions())
    for name, value in limited.terms[0].items():
        torch.testing.assert_close(value, three.terms[0][name], rtol=1e-12, atol=0)
    assert any(not torch.allclose(limited.terms[1][k], three.terms[1][k]) for k in limited.terms[1])
    full = objective.objective(images, maps, poses, camera, objective.ObjectiveOptions())
    torch.testing.assert_close(limited.terms[1]["photometric_forward"], full.terms[1]["photometric_forward"],
                               rtol=1e-12, atol=0)  # fmt: skip


def test_config_refuses_offsets_the_snippet_does_not_hold():
    cfg = load_config("cpu", ["data.snippet_length=5", "loss.max_offset_by_scale=[1, 1, 2, 2]"])
    assert cfg.loss.max_offset_by_scale == [1, 1, 2, 2]
    assert objective.ObjectiveOptions.from_config(cfg.loss).max_offset_by_scale == (1, 1, 2, 2)
    with pytest.raises(ConfigError, match="loss.max_offset_by_scale"):
        load_config("cpu", ["loss.max_offset_by_scale=[1, 2]"])  # 3-frame snippets reach 1
    with pytest.raises(ConfigError, match="loss.max_offset_by_scale"):
        load_config("cpu", ["data.snippet_length=5", "loss.max_offset_by_scale=[0]"])
