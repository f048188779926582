"""Differentiable view synthesis on any camera model (paper Eqs. 6-7 and 12).

The chain for every target pixel p_t: unproject with its distance (Eq. 6),
transform with T_source_target (the paper's T_{t->t'}), project into the source
(Eq. 7), sample the source bilinearly (grid_sample, align_corners=True, which
matches the integer-centre pixel convention with x_norm = 2 u / (W - 1) - 1).

``camera`` is one camera for the whole batch or a sequence of B cameras (mixed
batches, e.g. front and rear views); per-sample cameras loop over the batch, each
sample vectorised.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from fdn.geometry.camera import CameraModel
from fdn.geometry.camera_batch import Cameras, per_sample, pixel_valid

__all__ = ["backproject", "project_points", "uv_to_grid", "sample_grid", "sample", "flow_magnitude",
           "distance_in_source",
           "inverse_warp", "warp_distance", "transform_map"]


def _check_map(name: str, x: Tensor, camera: CameraModel) -> None:
    if x.dim() != 4:
        raise ValueError(f"{name} must be [B, C, H, W], got shape {tuple(x.shape)}")
    if x.shape[-2:] != (camera.height, camera.width):
        raise ValueError(
            f"{name} is {x.shape[-1]}x{x.shape[-2]} but the camera is {camera.width}x{camera.height}"
        )


def _rays_chw(camera: CameraModel, like: Tensor) -> tuple[Tensor, Tensor]:
    directions, valid = camera.pixel_rays(like.device, like.dtype)
    return directions.permute(2, 0, 1), valid


def backproject(distance: Tensor, camera: Cameras) -> Tensor:
    """Eq. (6): P_t = Pi^-1(p_t, D_t). distance [B,1,H,W] -> camera points [B,3,H,W]."""
    cameras = per_sample(camera, distance.shape[0])
    if cameras is None:
        _check_map("distance", distance, camera)  # type: ignore[arg-type]
        rays, _ = _rays_chw(camera, distance)  # type: ignore[arg-type]
        return rays.unsqueeze(0) * distance
    rays = []
    for cam in cameras:
        _check_map("distance", distance, cam)
        rays.append(_rays_chw(cam, distance)[0])
    return torch.stack(rays) * distance


def transform_map(T: Tensor, points: Tensor) -> Tensor:
    """Rigid transforms T [B,4,4] applied to point maps [B,3,H,W] -> [B,3,H,W]."""
    b, _, h, w = points.shape
    flat = points.reshape(b, 3, h * w)
    T = T.to(points.dtype)
    return (T[:, :3, :3] @ flat + T[:, :3, 3:4]).reshape(b, 3, h, w)


def project_points(points: Tensor, camera: Cameras) -> tuple[Tensor, Tensor]:
    """Camera points [B,3,H,W] -> uv [B,H,W,2] and valid [B,1,H,W] (in image and FOV)."""
    cameras = per_sample(camera, points.shape[0])
    xyz = points.permute(0, 2, 3, 1)
    if cameras is None:
        uv, valid = camera.project(xyz)  # type: ignore[union-attr]
    else:
        pairs = [cam.project(xyz[i]) for i, cam in enumerate(cameras)]
        uv = torch.stack([p[0] for p in pairs])
        valid = torch.stack([p[1] for p in pairs])
    return uv, valid.unsqueeze(1)


def _grid_scale(like: Tensor, width: int, height: int) -> Tensor:
    """Grid units per pixel, (u, v): grid_sample's align_corners=True puts pixel centres 0 and W-1 at -1 and 1."""
    return like.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])


def uv_to_grid(uv: Tensor, valid: Tensor, width: int, height: int) -> Tensor:
    """Pixel coordinates [B,H,W,2] -> grid_sample grid (align_corners=True).

    Invalid samples are sent far outside [-1, 1] so that zero padding returns 0 and
    no NaN or inf from a degenerate projection reaches grid_sample.
    """
    grid = uv * _grid_scale(uv, width, height) - 1.0
    return torch.where(valid.squeeze(1).unsqueeze(-1), grid, torch.full_like(grid, -3.0))


def sample_grid(distance: Tensor, T_source_target: Tensor, camera: Cameras) -> tuple[Tensor, Tensor, Tensor]:
    """The chain Eq. (6) -> transform -> Eq. (7) of every target pixel, shared by every sampling with it.

    distance [B,1,H,W] of the target pixels, T_source_target [B,4,4] -> (grid [B,H,W,2] for
    :func:`sample`, valid [B,1,H,W] bool: the ego mask M_{t->t'}, points in the source camera
    [B,3,H,W]). One grid serves every map sampled from the same source camera at the same
    size (the source image, its distance map): fdn.objective computes it once per pair.
    """
    if T_source_target.shape != (distance.shape[0], 4, 4):
        raise ValueError(f"T_source_target must be [B,4,4], got {tuple(T_source_target.shape)}")
    points_target = backproject(distance, camera)
    points_source = transform_map(T_source_target, points_target)
    uv, valid = project_points(points_source, camera)
    valid = valid & pixel_valid(camera, distance.shape[0], distance.device, distance.dtype) & (distance > 0)
    grid = uv_to_grid(uv, valid, distance.shape[-1], distance.shape[-2])
    return grid, valid, points_source


def flow_magnitude(grid: Tensor) -> Tensor:
    """|optical flow| in pixels: a :func:`sample_grid` grid [B,H,W,2] -> [B,1,H,W].

    The distance of each target pixel's sampling point in the source from the pixel itself
    (pixel centres at integer coordinates, CONVENTIONS.md); an invalid sample lies outside
    the image, so its flow is large. No gradient: it decides which pixels a term counts.
    """
    _, h, w, _ = grid.shape
    grid = grid.detach()
    v, u = torch.meshgrid(torch.arange(h, device=grid.device, dtype=grid.dtype),
                          torch.arange(w, device=grid.device, dtype=grid.dtype), indexing="ij")  # fmt: skip
    flow = (grid + 1.0) / _grid_scale(grid, w, h) - torch.stack([u, v], dim=-1)  # uv_to_grid inverted
    return flow.square().sum(-1).sqrt().unsqueeze(1)


def sample(source: Tensor, grid: Tensor) -> Tensor:
    """source [B,C,H,W] sampled bilinearly at a :func:`sample_grid` grid (zeros outside) -> [B,C,H,W]."""
    return F.grid_sample(source, grid.to(source.dtype), mode="bilinear", padding_mode="zeros", align_corners=True)


def distance_in_source(points_source: Tensor) -> Tensor:
    """||P|| of points [B,3,H,W] in the source camera -> [B,1,H,W]: D_{t->t'} of Eq. (12)."""
    # sqrt of the channel sum, not linalg.vector_norm(dim=1): that strided reduction is ~60x
    # slower on CPU (fdn's training-step profile). The clamp keeps the gradient finite at 0.
    return points_source.square().sum(1, keepdim=True).clamp_min(torch.finfo(points_source.dtype).tiny).sqrt()


def inverse_warp(
    source: Tensor, distance: Tensor, T_source_target: Tensor, camera: Cameras
) -> tuple[Tensor, Tensor]:
    """Reconstruct the target from a source frame: the paper's I^_{t'->t} (Eq. 7).

    source [B,C,H,W], distance of the target pixels [B,1,H,W] (metres),
    T_source_target [B,4,4] (maps target-camera points into the source camera)
    -> warped [B,C,H,W] and valid [B,1,H,W] bool: the ego mask M_{t->t'}, true where
    the target pixel is in the field of view, its point projects inside the source
    image and within the source's field of view.
    """
    if source.shape[-2:] != distance.shape[-2:]:
        raise ValueError(f"source {tuple(source.shape)} and distance {tuple(distance.shape)} differ in size")
    grid, valid, _ = sample_grid(distance, T_source_target, camera)
    return sample(source, grid), valid


def warp_distance(
    source_distance: Tensor, distance: Tensor, T_source_target: Tensor, camera: Cameras
) -> tuple[Tensor, Tensor, Tensor]:
    """The two distances the cross-sequence consistency loss compares (Eq. 12).

    Returns (sampled, transformed, valid), each [B,1,H,W]:
    sampled = D^_{t->t'}(p_t), the source distance map sampled bilinearly at p^_{t'};
    transformed = D_{t->t'}(p_t) = ||T_{t->t'} P_t||, the distance of the target's
    point seen from the source camera; valid = the ego mask M_{t->t'}.
    """
    if source_distance.shape[-2:] != distance.shape[-2:]:
        raise ValueError(f"source {tuple(source_distance.shape)} and distance {tuple(distance.shape)} differ in size")
    grid, valid, points_source = sample_grid(distance, T_source_target, camera)
    return sample(source_distance, grid), distance_in_source(points_source), valid
