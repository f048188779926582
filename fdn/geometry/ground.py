"""Where each pixel's ray meets the road: the ground plane of the vehicle frame.

The vehicle frame (ISO 8855, CONVENTIONS.md) has its origin on the ground below the rear
axle and z up, so the road under the car is the plane z_vehicle = 0. A calibrated camera
(its extrinsic T_vehicle_camera) sees that plane along every ray that descends: the ray of
pixel p, unit direction r in the camera frame, leaves the camera centre c (height c_z) and
reaches the plane z = h after

    t(p) = (c_z - h) / -(R r)_z        where (R r)_z < 0 (the ray descends),

and never where it rises or runs level (t = inf). Nothing a camera on a road sees lies under
the road, so t(p) bounds the distance of pixel p from above: a surface at D > t(p) would be
below the plane (fdn.objective.losses.ground_bound, issue 17's lever ``loss.ground_bound``).
The bound is tight on the road itself and loose on everything standing on it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fdn.geometry.camera import CameraModel
from fdn.geometry.camera_batch import Cameras, per_sample

__all__ = ["ground_distance", "ground_distances"]


def ground_distance(
    camera: CameraModel, plane_height_m: float = 0.0, device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:  # fmt: skip
    """[H, W]: the distance along each pixel's ray from the camera centre to the plane z_vehicle = plane_height_m.

    inf where the ray does not descend to the plane (at or above the horizon) and outside the
    field of view. Computed in float64 from the camera's rays (its lookup table) and returned in
    ``dtype``. ``plane_height_m`` below 0 puts the plane under the road (a margin for camber,
    grade and pitch). ValueError when the camera has no extrinsic or is not above the plane.
    """
    if not getattr(camera, "has_extrinsic", False):
        raise ValueError(f"{camera!r}: the ground plane needs the camera's extrinsic (camera -> vehicle pose)")
    T = torch.as_tensor(camera.T_vehicle_camera, dtype=torch.float64)  # type: ignore[attr-defined]
    height = float(T[2, 3]) - float(plane_height_m)
    if not height > 0:
        raise ValueError(f"{camera!r}: the camera centre (z = {float(T[2, 3]):.3f} m in the vehicle frame) "
                         f"is not above the plane z = {plane_height_m} m")  # fmt: skip
    rays, valid = camera.pixel_rays(dtype=torch.float64)
    descent = -(rays @ T[2, :3])  # -(R r)_z: how fast the ray descends per metre along it
    limit = torch.full_like(descent, float("inf"))
    down = valid & (descent > 0)
    limit[down] = height / descent[down]
    return limit.to(device=device, dtype=dtype)


def ground_distances(camera: Cameras, batch: int, device: torch.device | str | None = None,
                     plane_height_m: float = 0.0) -> Tensor:  # fmt: skip
    """[B, 1, H, W] float32: :func:`ground_distance` of one camera (expanded) or of each of B cameras."""
    cameras = per_sample(camera, batch)
    if cameras is None:
        return ground_distance(camera, plane_height_m, device).expand(batch, 1, -1, -1)  # type: ignore[arg-type]
    return torch.stack([ground_distance(c, plane_height_m, device) for c in cameras]).unsqueeze(1)
