"""PoseNet's initial translation along the direction of travel (fdn.nn.networks)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fdn.geometry.camera import FisheyeCamera
from fdn.nn.networks import PoseNet, travel_direction


def _rz(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def test_travel_direction_front_and_rear(front_json_path):
    cam = FisheyeCamera.from_woodscape(front_json_path)
    d = travel_direction(cam.T_vehicle_camera)
    # independent: vehicle +x expressed in the camera frame is the first row of R_vehicle_camera
    np.testing.assert_allclose(d, cam.T_vehicle_camera[0, :3] / np.linalg.norm(cam.T_vehicle_camera[0, :3]))
    assert d[2] > 0.9  # a front camera looks along the direction of travel (its z axis)
    # the same camera mounted looking backwards (turned 180 degrees about the vehicle's z axis)
    rear = _rz(180.0) @ cam.T_vehicle_camera
    np.testing.assert_allclose(travel_direction(rear), -d, atol=1e-12)
    # a camera looking left (90 degrees): the car moves towards its -x (to the image's left)
    left = travel_direction(_rz(90.0) @ cam.T_vehicle_camera)
    assert left @ d == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="4x4"):
        travel_direction(np.eye(3))


def test_initial_translation_points_along_the_given_direction():
    torch.manual_seed(0)
    net = PoseNet(num_layers=18, norm="group", deformable=False)
    direction = np.array([0.1, -0.05, -1.0])
    x, y = torch.rand(3, 3, 64, 128), torch.rand(3, 3, 64, 128)
    _, t0 = net(x, y)
    cos0 = torch.nn.functional.cosine_similarity(t0, torch.tensor(direction, dtype=torch.float32)[None], dim=-1)
    net.set_initial_translation(direction)
    euler, t = net(x, y)
    u = torch.tensor(direction / np.linalg.norm(direction), dtype=torch.float32)
    cos = torch.nn.functional.cosine_similarity(t, u[None], dim=-1)
    assert (cos > 0.99).all(), cos  # the input-dependent part is ~1e-3 against 1e-2
    assert (cos0 < 0.9).all()  # a fresh decoder points elsewhere
    assert float(t.norm(dim=-1).mean()) == pytest.approx(0.01, rel=0.2)
    assert euler.abs().max() < 1e-2  # rotation untouched (small)
    with pytest.raises(ValueError, match="non-zero"):
        net.set_initial_translation([0.0, 0.0, 0.0])
