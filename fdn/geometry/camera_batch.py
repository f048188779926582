"""One camera or a list of B cameras for a batch: the single place that dispatches on it.

A batch of snippets carries ``camera``: one camera when every sample shares the
calibration (the cheap, common case: one pixel-ray cache, vectorised over the
batch) or a sequence of B cameras (mixed batches, e.g. front and rear views;
each sample is then vectorised on its own). fdn.data.snippets builds it
(:func:`batch_camera`), fdn.geometry.warp and fdn.objective.objective consume it
(:func:`per_sample`, :func:`pixel_valid`, :func:`depth_to_distance`).
"""

from __future__ import annotations

import json
from typing import Any, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from fdn.geometry import camera as _camera
from fdn.geometry.camera import CameraModel, PinholeCamera

__all__ = ["Cameras", "per_sample", "pixel_valid", "depth_to_distance", "same_camera", "batch_camera"]

Cameras = Union[CameraModel, Sequence[CameraModel]]


def per_sample(camera: Cameras, batch: int) -> list[CameraModel] | None:
    """None for one camera (the whole batch); else the list of B cameras (checked: len == batch)."""
    if isinstance(camera, CameraModel):
        return None
    cameras = list(camera)
    if len(cameras) != batch:
        raise ValueError(f"got {len(cameras)} cameras for a batch of {batch}")
    return cameras


def pixel_valid(
    camera: Cameras, batch: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Field-of-view mask of every pixel, [B, 1, H, W] bool (an expanded view for one camera)."""
    cameras = per_sample(camera, batch)
    if cameras is None:
        return camera.pixel_rays(device, dtype)[1].expand(batch, 1, -1, -1)  # type: ignore[union-attr]
    return torch.stack([c.pixel_rays(device, dtype)[1] for c in cameras]).unsqueeze(1)


def depth_to_distance(depth: Tensor, camera: Cameras) -> Tensor:
    """Depth z [B, 1, H, W] -> Euclidean distance [B, 1, H, W] (fdn.geometry.camera.depth_to_distance per camera)."""
    cameras = per_sample(camera, depth.shape[0])
    if cameras is None:
        return _camera.depth_to_distance(depth, camera)
    return torch.stack([_camera.depth_to_distance(depth[k], cam) for k, cam in enumerate(cameras)])


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    raise TypeError(type(obj).__name__)


def camera_key(camera: Any) -> str:
    """A string equal for two cameras exactly when their calibrations are equal."""
    if isinstance(camera, PinholeCamera):
        return "PinholeCamera" + json.dumps([camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height])
    if hasattr(camera, "to_woodscape"):
        try:
            return type(camera).__name__ + json.dumps(camera.to_woodscape(), sort_keys=True, default=_jsonable)
        except TypeError:
            pass
    return f"{type(camera).__name__}:{id(camera)}"


def same_camera(a: Any, b: Any) -> bool:
    """Whether two cameras have the same calibration (identity, or equal WoodScape dicts)."""
    if a is b:
        return True
    if type(a) is not type(b) or (a.width, a.height) != (b.width, b.height):
        return False
    return camera_key(a) == camera_key(b)


def batch_camera(cameras: Sequence[CameraModel]) -> Cameras:
    """The ``camera`` of a batch: the first camera when all share its calibration, else the list."""
    first = cameras[0]
    return first if all(same_camera(first, c) for c in cameras[1:]) else list(cameras)
