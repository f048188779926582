"""One scale's terms share their warp grids (fdn.objective.objective.Grids): the same values
and gradients as every term warping on its own, with 6 grids per 3-frame scale instead of 10."""

from __future__ import annotations

import math

import pytest
import torch

from fdn.geometry import warp
from fdn.geometry.camera import FisheyeCamera
from fdn.objective import objective


def _rotation_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


@pytest.fixture(scope="module")
def snippet(front_calibration):
    """(camera 64x48, images [2,3,3,48,64], distances {scale: {frame: map}} (leaves), poses)."""
    camera = FisheyeCamera.from_woodscape(front_calibration).resized(64, 48)
    g = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 3, 48, 64, generator=g, dtype=torch.float64)
    # camera f in the world: a few centimetres apart along z with a small roll each
    world = []
    for f in range(3):
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3] = _rotation_z(0.01 * (f - 1))
        T[:3, 3] = torch.tensor([0.02 * f, 0.0, 0.3 * (f - 1)], dtype=torch.float64)
        world.append(T)
    poses = {(a, b): (torch.linalg.inv(world[a]) @ world[b]).expand(2, 4, 4).contiguous()
             for a in range(3) for b in range(3) if a != b}  # fmt: skip
    leaves = {s: (3.0 + 5.0 * torch.rand(2 * 3, 1, 48 >> s, 64 >> s, generator=g, dtype=torch.float64))
              for s in range(3)}  # fmt: skip
    return camera, images, leaves, poses


def _run(snippet, monkeypatch=None, share=True):
    camera, images, leaves, poses = snippet
    leaves = {s: d.clone().requires_grad_(True) for s, d in leaves.items()}
    maps = {s: {f: d.reshape(2, 3, 1, *d.shape[-2:])[:, f] for f in range(3)} for s, d in leaves.items()}
    calls = []
    real = warp.sample_grid

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(objective, "sample_grid", counted)
        if not share:  # every term computes its own grid
            mp.setattr(objective, "_grid", lambda grids, a, b, d, p, cam: counted(d, p[(b, a)], cam))
        result = objective.objective(images, maps, poses, camera, objective.ObjectiveOptions())
        result.total.backward()
    return result, {s: d.grad for s, d in leaves.items()}, len(calls)


def test_shared_grids_give_the_same_objective_and_gradients(snippet):
    shared, grads_shared, n_shared = _run(snippet)
    alone, grads_alone, n_alone = _run(snippet, share=False)
    assert n_alone == 3 * 10 and n_shared == 3 * 6  # per scale: 2 + 2 photometric, 6 CSDCL warps
    torch.testing.assert_close(shared.total, alone.total, rtol=1e-13, atol=0)
    for s in shared.terms:
        for name, value in shared.terms[s].items():
            torch.testing.assert_close(value, alone.terms[s][name], rtol=1e-13, atol=0)
    for s in grads_shared:
        assert grads_shared[s].abs().sum() > 0
        torch.testing.assert_close(grads_shared[s], grads_alone[s], rtol=1e-10, atol=1e-15)


def test_public_warps_agree_with_the_shared_chain(snippet):
    """inverse_warp / warp_distance (each its own grid) equal sample_grid + sample."""
    camera, images, leaves, poses = snippet
    d0 = leaves[0].reshape(2, 3, 1, 48, 64)
    target, source = d0[:, 1], d0[:, 2]
    grid, valid, points = warp.sample_grid(target, poses[(2, 1)], camera)
    warped, valid_w = warp.inverse_warp(images[:, 2], target, poses[(2, 1)], camera)
    assert torch.equal(warped, warp.sample(images[:, 2], grid)) and torch.equal(valid_w, valid)
    sampled, transformed, valid_d = warp.warp_distance(source, target, poses[(2, 1)], camera)
    assert torch.equal(sampled, warp.sample(source, grid)) and torch.equal(valid_d, valid)
    assert torch.equal(transformed, warp.distance_in_source(points))
    with pytest.raises(ValueError, match="differ in size"):
        warp.inverse_warp(images[:, 2, :, :24, :32], target, poses[(2, 1)], camera)
