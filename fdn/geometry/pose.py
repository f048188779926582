"""Rigid transforms, rotations and the scale-aware pose of the paper.

A pose ``T_a_b`` is a 4x4 matrix mapping points of frame b into frame a:
``X_a = T_a_b @ X_b``. The paper's T_{t->t'} (target to source) is ``T_source_target``.

Euler angles are (rx, ry, rz) in radians about the x, y, z axes, applied in that
order to a point: R = Rz @ Ry @ Rx (scipy's extrinsic "xyz"). This is the
parameterisation the pose network outputs.

All functions take torch tensors (anything ``torch.as_tensor`` accepts), are
batched over leading dimensions and differentiable.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "euler_to_matrix",
    "matrix_to_euler",
    "make_transform",
    "invert_transform",
    "transform_points",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "pose_to_transform",
    "vehicle_displacement",
    "scale_translation",
    "KMH_TO_MPS",
]

KMH_TO_MPS = 1.0 / 3.6


def _tensor(x, dtype: torch.dtype | None = None) -> Tensor:
    t = torch.as_tensor(x)
    if dtype is not None:
        return t.to(dtype)
    return t if t.is_floating_point() else t.to(torch.get_default_dtype())


def euler_to_matrix(angles: Tensor) -> Tensor:
    """Euler angles [..., 3] (rx, ry, rz) -> rotation matrices [..., 3, 3], R = Rz Ry Rx."""
    angles = _tensor(angles)
    rx, ry, rz = angles.unbind(-1)
    cx, sx = torch.cos(rx), torch.sin(rx)
    cy, sy = torch.cos(ry), torch.sin(ry)
    cz, sz = torch.cos(rz), torch.sin(rz)
    rows = [
        cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
        sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
        -sy, cy * sx, cy * cx,
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*angles.shape[:-1], 3, 3)


def matrix_to_euler(R: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] -> Euler angles [..., 3] with ry in [-pi/2, pi/2]."""
    R = _tensor(R)
    rx = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    ry = torch.atan2(-R[..., 2, 0], torch.hypot(R[..., 2, 1], R[..., 2, 2]))
    rz = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.stack([rx, ry, rz], dim=-1)


def make_transform(R: Tensor, t: Tensor) -> Tensor:
    """Rotation [..., 3, 3] and translation [..., 3] -> homogeneous transform [..., 4, 4]."""
    R, t = _tensor(R), _tensor(t)
    t = t.to(R.dtype)
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = torch.cat([R.expand(*batch, 3, 3), t.expand(*batch, 3).unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(*batch, 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def invert_transform(T: Tensor) -> Tensor:
    """Inverse of rigid transforms [..., 4, 4]: (R, t) -> (R^T, -R^T t)."""
    T = _tensor(T)
    R_inv = T[..., :3, :3].transpose(-1, -2)
    t_inv = -(R_inv @ T[..., :3, 3:4]).squeeze(-1)
    return make_transform(R_inv, t_inv)


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply transforms [..., 4, 4] to points [..., 3] (broadcast over leading dims)."""
    T, points = _tensor(T), _tensor(points)
    return (T[..., :3, :3] @ points.unsqueeze(-1)).squeeze(-1) + T[..., :3, 3]


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Quaternions [..., 4] in scalar-last order (x, y, z, w), as WoodScape -> [..., 3, 3]."""
    q = _tensor(q)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] (x, y, z, w), w >= 0.

    Shepperd's method: each branch divides by the largest of the four candidates,
    so it stays accurate for every rotation.
    """
    R = _tensor(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    candidates = torch.stack(
        [1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], dim=-1
    )
    best = candidates.argmax(dim=-1, keepdim=True)
    s = torch.sqrt(candidates.gather(-1, best).clamp_min(1e-12)).squeeze(-1) * 2  # s = 4 |component|
    r21, r12 = R[..., 2, 1], R[..., 1, 2]
    r02, r20 = R[..., 0, 2], R[..., 2, 0]
    r10, r01 = R[..., 1, 0], R[..., 0, 1]
    options = torch.stack(
        [
            torch.stack([s / 4, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s], dim=-1),
            torch.stack([(r01 + r10) / s, s / 4, (r12 + r21) / s, (r02 - r20) / s], dim=-1),
            torch.stack([(r02 + r20) / s, (r12 + r21) / s, s / 4, (r10 - r01) / s], dim=-1),
            torch.stack([(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, s / 4], dim=-1),
        ],
        dim=-2,
    )
    q = options.gather(-2, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)


def pose_to_transform(euler: Tensor, translation: Tensor) -> Tensor:
    """Pose-network output (Euler angles [..., 3], translation [..., 3]) -> T [..., 4, 4]."""
    return make_transform(euler_to_matrix(euler), translation)


def vehicle_displacement(speed_a_kmh, speed_b_kmh, time_a_us, time_b_us) -> Tensor:
    """Displacement magnitude between two frames from vehicle data (metres).

    dx = 0.5 (v_a + v_b) |t_b - t_a| with speeds in km/h (WoodScape ``ego_speed``)
    converted to m/s and timestamps in microseconds (CONVENTIONS.md). Computed in
    float64 so that microsecond timestamps keep their precision.
    """
    va = _tensor(speed_a_kmh, torch.float64) * KMH_TO_MPS
    vb = _tensor(speed_b_kmh, torch.float64) * KMH_TO_MPS
    dt = (_tensor(time_b_us, torch.float64) - _tensor(time_a_us, torch.float64)).abs() * 1e-6
    return 0.5 * (va + vb) * dt


def scale_translation(translation: Tensor, displacement: Tensor, eps: float = 1e-6) -> Tensor:
    """The scale-aware pose (paper, Sec. "Solving Scale Factor Ambiguity"):

        t_bar = t / max(||t||, eps) * dx

    translation [..., 3], displacement [...] (metres) -> t_bar [..., 3]. Zero
    translation or zero speed give a zero t_bar with finite gradients (the norm is
    taken through a clamp, so no 0/0 reaches autograd).
    """
    translation = _tensor(translation)
    displacement = _tensor(displacement).to(device=translation.device, dtype=translation.dtype)
    norm = torch.sqrt((translation * translation).sum(dim=-1, keepdim=True).clamp_min(eps * eps))
    return translation / norm * displacement.unsqueeze(-1)
