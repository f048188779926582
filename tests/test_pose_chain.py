"""model.pose_order = "chain": PoseNet on neighbouring frames, the wider pairs composed.

The reference is the recorded trajectory itself: a curved, rotating drive of five camera
poses (scipy's rotations, not fdn's), whose neighbouring transforms fed through
fdn.objective.poses.chained_poses must give every T_s_c that the world poses give.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fdn.geometry.pose import invert_transform, matrix_to_euler, pose_to_transform
from fdn.nn.networks import pose_pairs
from fdn.objective.poses import chained_poses, ground_truth_poses, metric_snippet_poses


def _drive(n: int, batch: int = 2, seed: int = 0) -> torch.Tensor:
    """T_world_camera [B, n, 4, 4] float64: a camera turning and pitching along a curve."""
    rng = np.random.default_rng(seed)
    out = np.zeros((batch, n, 4, 4))
    for b in range(batch):
        yaw, pos = 0.0, np.zeros(3)
        for i in range(n):
            R = Rotation.from_euler("yxz", [yaw, rng.uniform(-0.02, 0.02), rng.uniform(-0.01, 0.01)]).as_matrix()
            out[b, i, :3, :3], out[b, i, :3, 3], out[b, i, 3, 3] = R, pos, 1.0
            step = rng.uniform(0.4, 1.2)  # metres per frame, varying speed
            pos = pos + R @ np.array([0.0, 0.0, step]) + rng.normal(0, 0.02, 3)
            yaw += rng.uniform(-0.08, 0.08)
    return torch.from_numpy(out)


def _links(world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The neighbouring transforms T_{i+1}_i as PoseNet's (euler, unit-free translation), and dx [B, n, n]."""
    gt = ground_truth_poses(world, torch.float64)
    n = world.shape[1]
    links = [gt[(i + 1, i)] for i in range(n - 1)]
    euler = torch.stack([matrix_to_euler(T[:, :3, :3]) for T in links], 1)
    translation = torch.stack([T[:, :3, 3] for T in links], 1)
    positions = world[:, :, :3, 3]
    dx = (positions[:, :, None] - positions[:, None, :]).norm(dim=-1)
    return euler, translation * 7.0, dx  # PoseNet's translation is up to scale: dx restores it


@pytest.mark.parametrize("n", [3, 5, 7])
def test_chained_poses_recover_the_trajectory(n):
    world = _drive(n)
    euler, translation, dx = _links(world)
    c = n // 2
    gt = ground_truth_poses(world, torch.float64)
    chained = chained_poses(euler, translation, dx, c)
    assert sorted(chained) == [s for s in range(n) if s != c]
    for s, T in chained.items():
        np.testing.assert_allclose(T.numpy(), gt[(s, c)].numpy(), atol=1e-9, err_msg=f"T_{s}_{c}")
    every = metric_snippet_poses(euler, translation, dx, c, [s for s in range(n) if s != c], "chain")
    assert set(every) == set(gt)
    for key, T in gt.items():
        np.testing.assert_allclose(every[key].numpy(), T.numpy(), atol=1e-9, err_msg=str(key))


def test_each_link_is_scaled_to_its_own_displacement():
    """A wide pair's translation is the composed chain's, not dx[c, s]: on a curve the chord is shorter than the arc."""
    world = _drive(5, seed=3)
    euler, translation, dx = _links(world)
    wrong = dx.clone()
    wrong[:, 2, 3] = wrong[:, 3, 2] = 2 * dx[:, 2, 3]  # only the link 2 -> 3 changes
    chained = chained_poses(euler, translation, wrong, 2)
    assert chained[3][:, :3, 3].norm(dim=-1) == pytest.approx(2 * dx[:, 2, 3], rel=1e-9)
    np.testing.assert_allclose(chained[1].numpy(), chained_poses(euler, translation, dx, 2)[1].numpy(), atol=1e-12)
    assert not torch.allclose(chained[4], chained_poses(euler, translation, dx, 2)[4])


def test_three_frames_chain_is_the_temporal_order():
    """For N = 3 the neighbouring pairs are the (earlier, later) pairs of "temporal": same inputs, same poses."""
    images = torch.rand(2, 3, 3, 8, 12)
    for order in ("temporal", "chain"):
        first, second = pose_pairs(images, 1, [0, 2], order)
        torch.testing.assert_close(first, images[:, [0, 1]].reshape(-1, 3, 8, 12))
        torch.testing.assert_close(second, images[:, [1, 2]].reshape(-1, 3, 8, 12))
    euler = torch.randn(2, 2, 3, dtype=torch.float64) * 0.02
    translation = torch.randn(2, 2, 3, dtype=torch.float64)
    dx = torch.tensor([[0.0, 1.0, 2.1], [1.0, 0.0, 1.1], [2.1, 1.1, 0.0]], dtype=torch.float64).expand(2, 3, 3)
    temporal = metric_snippet_poses(euler, translation, dx, 1, [0, 2], "temporal")
    chain = metric_snippet_poses(euler, translation, dx, 1, [0, 2], "chain")
    for key in temporal:
        torch.testing.assert_close(chain[key], temporal[key])


def test_five_frame_chain_feeds_neighbours_and_composes_their_outputs():
    images = torch.arange(5, dtype=torch.float32).reshape(1, 5, 1, 1, 1).expand(2, 5, 3, 4, 4).contiguous()
    first, second = pose_pairs(images, 2, [0, 1, 3, 4], "chain")
    assert first[:, 0, 0, 0].tolist() == [0, 1, 2, 3] * 2  # batch-major, pairs (0,1) (1,2) (2,3) (3,4)
    assert second[:, 0, 0, 0].tolist() == [1, 2, 3, 4] * 2
    with pytest.raises(ValueError, match="chain"):
        pose_pairs(images, 2, [1, 3], "chain")
    euler = torch.randn(2, 4, 3, dtype=torch.float64) * 0.03
    translation = torch.randn(2, 4, 3, dtype=torch.float64)
    dx = torch.full((2, 5, 5), 0.8, dtype=torch.float64)
    link = [pose_to_transform(euler[:, i], translation[:, i] / translation[:, i].norm(dim=-1, keepdim=True) * 0.8)
            for i in range(4)]  # fmt: skip
    poses = metric_snippet_poses(euler, translation, dx, 2, [0, 1, 3, 4], "chain")
    torch.testing.assert_close(poses[(3, 2)], link[2])
    torch.testing.assert_close(poses[(4, 2)], link[3] @ link[2])
    torch.testing.assert_close(poses[(1, 2)], invert_transform(link[1]))
    torch.testing.assert_close(poses[(0, 2)], invert_transform(link[1] @ link[0]))
    torch.testing.assert_close(poses[(4, 0)], link[3] @ link[2] @ link[1] @ link[0])


def test_chained_poses_refuse_a_mismatched_snippet():
    with pytest.raises(ValueError, match="chained_poses"):
        chained_poses(torch.zeros(1, 4, 3), torch.ones(1, 4, 3), torch.ones(1, 3, 3), 1)
