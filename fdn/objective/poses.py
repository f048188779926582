"""The pose convention of the method, in one place: PoseNet's pairs, metric scale, composition, ground truth.

Poses are ``{(a, b): T_a_b [B, 4, 4]}`` mapping camera b into camera a
(CONVENTIONS.md); the paper's T_{t->t'} is ``poses[(t', t)]``. For a snippet of N
frames with the target c = N // 2:

1. PoseNet sees each (centre, source) pair in the order of ``model.pose_order``
   (fdn.nn.networks.pose_pairs): "temporal" feeds (earlier, later) and returns
   T_later_earlier, i.e. T_s_c for a future source and T_c_s for a past one, which
   :func:`metric_snippet_poses` inverts; "target_first" feeds (I_c, I_s) and returns T_s_c;
   "chain" feeds the neighbouring frames (i, i + 1), returns T_{i+1}_i, and T_s_c is their
   product (:func:`chained_poses`).
2. Its translation is scaled to the vehicle's displacement |t| = dx (Sec. "Solving
   Scale Factor Ambiguity", :func:`network_poses`, fdn.geometry.pose.scale_translation);
   dx is symmetric, so the direction of a pair does not change it. A chain scales each
   link to its own dx[i, i + 1], so a curved path's chord is not forced to the arc's sum.
3. Every other pair is composed from the centre's (:func:`snippet_poses`): the backward
   sequence and CSDCL use T_c_s = T_s_c^-1 and T_j_i = T_j_c T_c_i, one rigid motion per
   pair, not a second prediction.

The ground-truth rung (``train.supervision = gt_pose``) takes the same path from the
recorded poses (:func:`ground_truth_poses`): each T_s_c's translation is scaled to dx
as PoseNet's is, so the oracle differs from the method only in the rotation and the
direction of travel (:func:`scaled_ground_truth_poses`).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import torch
from torch import Tensor

from fdn.geometry.pose import invert_transform, pose_to_transform, scale_translation

__all__ = ["chained_poses", "ground_truth_poses", "metric_snippet_poses", "network_poses", "scaled_ground_truth_poses", "snippet_poses"]


def network_poses(euler: Tensor, translation: Tensor, dx: Tensor, centre: int, sources: Sequence[int]) -> dict[int, Tensor]:
    """PoseNet output -> ``{s: T_s_c [B, 4, 4]}`` with metric translation.

    euler, translation [B, S, 3] (PoseNet(I_c, I_s) for the sources in order, the paper's
    T_{t->t'}); dx [B, N, N] vehicle displacement in metres. The translation is scaled to
    |t| = dx[c, s] (Sec. "Solving Scale Factor Ambiguity", fdn.geometry.pose.scale_translation).
    """
    return {s: pose_to_transform(euler[:, k], scale_translation(translation[:, k], dx[:, centre, s]))
            for k, s in enumerate(sources)}  # fmt: skip


def snippet_poses(T_source_centre: Mapping[int, Tensor], centre: int) -> dict[tuple[int, int], Tensor]:
    """Every pose of the snippet from the centre's: ``{(a, b): T_a_b}`` for all a != b.

    T_{s}_{c} given; T_{c}_{s} = T_{s}_{c}^-1; T_{j}_{i} = T_{j}_{c} T_{c}_{i}. The backward
    sequence and CSDCL use these compositions rather than another prediction, so that
    the pose of a pair is one consistent rigid motion.
    """
    T: dict[tuple[int, int], Tensor] = {}
    for s, T_sc in T_source_centre.items():
        T[(s, centre)] = T_sc
        T[(centre, s)] = invert_transform(T_sc)
    sources = list(T_source_centre)
    for i in sources:
        for j in sources:
            if i != j:
                T[(j, i)] = T[(j, centre)] @ T[(centre, i)]
    return T


def ground_truth_poses(T_world_camera: Tensor, dtype: torch.dtype = torch.float32) -> dict[tuple[int, int], Tensor]:
    """Ground-truth ``{(a, b): T_a_b = T_world_a^-1 T_world_b}`` for all a != b.

    T_world_camera [B, N, 4, 4] (camera -> world, poses.json; float64 recommended), composed in
    its own precision, returned as ``dtype``.
    """
    inv = invert_transform(T_world_camera)
    n = T_world_camera.shape[1]
    return {(a, b): (inv[:, a] @ T_world_camera[:, b]).to(dtype) for a in range(n) for b in range(n) if a != b}


def chained_poses(euler: Tensor, translation: Tensor, dx: Tensor, centre: int) -> dict[int, Tensor]:
    """PoseNet's output on neighbouring frames -> ``{s: T_s_c [B, 4, 4]}``, metric.

    euler, translation [B, N - 1, 3] for the pairs (i, i + 1), i = 0 .. N - 2, each the
    transform T_{i+1}_i; dx [B, N, N] metres, each link's translation scaled to dx[i, i + 1].
    A later source is T_s_c = T_s_{s-1} ... T_{c+1}_c, an earlier one
    T_s_c = (T_c_{c-1} ... T_{s+1}_s)^-1.
    """
    n = euler.shape[1] + 1
    if not 0 <= centre < n or translation.shape[1] != n - 1 or dx.shape[-1] != n:
        raise ValueError(f"fdn.objective.poses: chained_poses: {n - 1} pairs, translation {tuple(translation.shape)}, "
                         f"dx {tuple(dx.shape)} and centre {centre} do not describe one snippet")
    link = [pose_to_transform(euler[:, i], scale_translation(translation[:, i], dx[:, i, i + 1])) for i in range(n - 1)]
    T_sc: dict[int, Tensor] = {}
    later = None
    for s in range(centre + 1, n):  # T_s_c = T_s_{s-1} T_{s-1}_c
        later = link[s - 1] if later is None else link[s - 1] @ later
        T_sc[s] = later
    earlier = None
    for s in range(centre - 1, -1, -1):  # T_c_s = T_c_{s+1} T_{s+1}_s
        earlier = link[s] if earlier is None else earlier @ link[s]
        T_sc[s] = invert_transform(earlier)
    return {s: T_sc[s] for s in range(n) if s != centre}


def metric_snippet_poses(euler: Tensor, translation: Tensor, dx: Tensor, centre: int, sources: Sequence[int],
                         order: str = "temporal") -> dict[tuple[int, int], Tensor]:  # fmt: skip
    """PoseNet's output for the pairs of ``order`` -> every pose of the snippet, metric (steps 1-3 above).

    euler, translation [B, S, 3] for the pairs of fdn.nn.networks.pose_pairs (``sources`` in
    order; for "chain" the neighbouring frames); dx [B, N, N] metres.
    """
    if order not in ("temporal", "target_first", "chain"):
        raise ValueError(f"fdn.objective.poses: order must be 'temporal', 'target_first' or 'chain', got {order!r}")
    if order == "chain":
        return snippet_poses(chained_poses(euler, translation, dx, centre), centre)
    T_sc = network_poses(euler, translation, dx, centre, sources)
    if order == "temporal":  # the past pair gave T_c_s (earlier -> later)
        T_sc = {s: (invert_transform(T) if s < centre else T) for s, T in T_sc.items()}
    return snippet_poses(T_sc, centre)


def scaled_ground_truth_poses(T_world_camera: Tensor, dx: Tensor, centre: int) -> dict[tuple[int, int], Tensor]:
    """The gt_pose rung: recorded T_s_c with the translation scaled to dx (as PoseNet's), composed.

    T_world_camera [B, N, 4, 4] (poses.json), dx [B, N, N].
    """
    gt = ground_truth_poses(T_world_camera)
    T_sc = {}
    for s in range(T_world_camera.shape[1]):
        if s != centre:
            T = gt[(s, centre)].clone()
            T[:, :3, 3] = scale_translation(T[:, :3, 3], dx[:, centre, s])
            T_sc[s] = T
    return snippet_poses(T_sc, centre)
