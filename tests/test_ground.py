"""The ground plane of the vehicle frame (fdn.geometry.ground) and the bound it gives (losses.ground_bound).

References: the closed form of a camera looking straight down (distance = height / cos theta),
the forward projection of the intersection points (a round trip that never uses the rays the
module reads), Mitsuba's ray-traced distance of a rendered street (nothing lies under the road,
and the road itself is on the plane), and the bound's value and gradient by hand.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fdn.geometry.camera import FisheyeCamera, PinholeCamera
from fdn.geometry.ground import ground_distance, ground_distances
from fdn.objective.losses import ground_bound

# camera axes in the vehicle frame (columns): x_c -> -y_v, y_c -> -x_v, z_c -> -z_v (looking straight down)
_DOWN = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _down_camera(height_m: float = 1.5) -> FisheyeCamera:
    return FisheyeCamera(160, 120, (60.0, -2.0, 1.5, -0.2), quaternion=Rotation.from_matrix(_DOWN).as_quat(),
                         translation=(1.0, 0.0, height_m))  # fmt: skip


def test_a_camera_looking_down_meets_the_ground_at_height_over_cos_theta():
    cam = _down_camera(1.5)
    limit = ground_distance(cam, dtype=torch.float64).numpy()
    theta = cam.pixel_theta()
    _, valid = cam.pixel_rays(dtype=torch.float64)
    valid = valid.numpy()
    below = valid & (theta < math.pi / 2 - 1e-3)
    assert below.mean() > 0.5
    np.testing.assert_allclose(limit[below], 1.5 / np.cos(theta[below]), rtol=1e-9)
    assert np.isinf(limit[valid & (theta > math.pi / 2 + 1e-3)]).all()  # rays that rise never meet it
    assert np.isinf(limit[~valid]).all()  # outside the field of view: no bound


def test_the_plane_under_the_road_scales_every_bound_by_the_heights():
    cam = _down_camera(1.5)
    on_road = ground_distance(cam, dtype=torch.float64)
    under = ground_distance(cam, plane_height_m=-0.3, dtype=torch.float64)
    finite = torch.isfinite(on_road)
    torch.testing.assert_close(under[finite], on_road[finite] * (1.8 / 1.5), rtol=1e-12, atol=0)
    assert torch.equal(torch.isfinite(under), finite)


def test_the_intersections_of_the_woodscape_front_camera_project_back_to_their_pixels(front_camera):
    """The real front camera (pitched 23 degrees down, 0.66 m up): the point at the bound's distance is on the
    road plane, and the camera's forward projection (not the rays' lookup table) maps it back to its pixel."""
    cam = front_camera.resized(320, 240)
    limit = ground_distance(cam, dtype=torch.float64)
    finite = torch.isfinite(limit)
    assert 0.3 < finite.float().mean() < 0.8  # the lower part of the image sees the road
    rays, _ = cam.pixel_rays(dtype=torch.float64)
    points = rays[finite] * limit[finite][:, None]  # camera frame
    T = torch.as_tensor(cam.T_vehicle_camera)
    in_vehicle = points @ T[:3, :3].T + T[:3, 3]
    torch.testing.assert_close(in_vehicle[:, 2], torch.zeros_like(in_vehicle[:, 2]), rtol=0, atol=1e-9)
    uv, ok = cam.project(points)
    assert bool(ok.all())
    v, u = torch.nonzero(finite, as_tuple=True)
    torch.testing.assert_close(uv, torch.stack([u, v], -1).to(uv.dtype), rtol=0, atol=1e-4)
    # nothing on the road is nearer than the point straight below the camera; this 190-degree lens, pitched 23
    # degrees down, sees past it, so the nearest bound is the camera's height
    height = float(T[2, 3])
    assert float(limit[finite].min()) >= height - 1e-9
    assert float(limit[finite].min()) < height * 1.01


def test_the_rendered_street_lies_on_or_above_the_plane_and_its_road_on_it(tmp_path):
    """Mitsuba's distance of a rendered street (the same camera model, ray-traced): no pixel beyond the bound
    (nothing under the road), and the road's pixels, a large part of the lower image, exactly at it."""
    from synth.sequence import render_sequence

    out = tmp_path / "seq"
    render_sequence(out, "residential", seed=5, frames=1, size=(128, 96), shading="albedo", spp=1, progress=False)
    cam = FisheyeCamera.from_woodscape(out / "calibration.json")
    truth = np.load(sorted((out / "distance").glob("*.npy"))[0]).astype(np.float64)
    limit = ground_distance(cam, dtype=torch.float64).numpy()
    seen = (truth > 0) & np.isfinite(truth) & np.isfinite(limit)
    ratio = truth[seen] / limit[seen]
    assert ratio.max() < 1 + 1e-3  # float32 distances
    assert (np.abs(ratio - 1) < 1e-3).sum() > 0.25 * seen.sum()


def test_the_batch_form_expands_one_camera_and_stacks_several():
    a, b = _down_camera(1.5), _down_camera(2.0)
    one = ground_distances(a, 3)
    assert one.shape == (3, 1, a.height, a.width) and one.dtype == torch.float32
    two = ground_distances([a, b], 2)
    finite = torch.isfinite(two[0])
    torch.testing.assert_close(two[1][finite], two[0][finite] * (2.0 / 1.5), rtol=1e-6, atol=0)


def test_a_camera_without_extrinsic_or_under_the_plane_is_refused():
    with pytest.raises(ValueError, match="extrinsic"):
        ground_distance(PinholeCamera(100.0, 100.0, 31.5, 23.5, 64, 48))
    with pytest.raises(ValueError, match="not above the plane"):
        ground_distance(_down_camera(0.2), plane_height_m=0.5)


def test_the_bound_costs_the_log_excess_and_nothing_on_or_in_front_of_the_road():
    limit = torch.tensor([4.0, 4.0, 10.0, float("inf")]).view(1, 1, 2, 2)
    distance = torch.tensor([8.0, 3.0, 10.0, 500.0]).view(1, 1, 2, 2).requires_grad_(True)
    value = ground_bound(distance, limit)
    assert value.item() == pytest.approx(math.log(2.0) / 4, rel=1e-6)  # one pixel twice too far, of four
    value.backward()
    # d/dD of log D / 4 at the one pixel beyond its bound; zero on the road (D = t), before it, and without a bound
    torch.testing.assert_close(distance.grad.flatten(), torch.tensor([1 / (4 * 8.0), 0.0, 0.0, 0.0]))


def test_the_bound_stays_finite_where_no_ray_meets_the_road():
    limit = torch.full((2, 1, 3, 3), float("inf"))
    distance = torch.rand(2, 1, 3, 3, requires_grad=True)
    value = ground_bound(distance, limit)
    value.backward()
    assert value.item() == 0.0 and bool(torch.isfinite(distance.grad).all()) and not distance.grad.any()
    with pytest.raises(ValueError, match="ground_bound"):
        ground_bound(distance, limit[:, :, :2])


def test_the_trainer_adds_the_weighted_bound(tmp_path):
    """loss.ground_bound: the total is the paper's objective plus weight x the bound of every predicted frame
    and scale (the same batch, networks and poses: only the weight differs), and the bound is logged."""
    from synth.sequence import render_sequence

    from fdn.config import load_config
    from fdn.data.snippets import collate_snippets
    from fdn.training.train import Trainer

    seq = tmp_path / "seq"
    render_sequence(seq, "city", seed=3, frames=3, size=(128, 96), shading="albedo", spp=1, progress=False)

    def trainer(*overrides: str) -> Trainer:
        cfg = load_config("smoke", [f"data.sequences={json.dumps([str(seq)])}", "data.static_speed_kmh=0.5",
                                    "data.color_augmentation=false", "model.deformable=false",
                                    "model.init_distance=30", *overrides])  # fmt: skip
        torch.manual_seed(0)
        return Trainer(cfg, tmp_path / f"run{len(overrides)}")

    plain, bounded = trainer(), trainer("loss.ground_bound=0.5", "loss.ground_margin_m=0.0")
    batch = collate_snippets([plain.dataset[0]])
    torch.manual_seed(1)
    total0, logs0 = plain.compute_losses(batch)
    torch.manual_seed(1)
    total1, logs1 = bounded.compute_losses(batch)
    assert "ground_bound" not in logs0
    # started 30 m away, the road below the horizon is beyond its bound: the term is active
    assert logs1["ground_bound"].item() > 0.05
    torch.testing.assert_close(total1, total0 + 0.5 * logs1["ground_bound"], rtol=1e-5, atol=1e-6)
    total1.backward()
    assert all(torch.isfinite(p.grad).all() for p in bounded.distance_net.parameters() if p.grad is not None)


def test_the_reach_benchmark_counts_ratios_of_bound_to_truth_by_hand():
    """benchmarks.ground_reach: t / D over the selected pixels with ground truth in (0, 40 m], inf unbounded."""
    from benchmarks.ground_reach import bound_ratios, summarise

    limit = np.array([[2.0, np.inf, 9.0], [4.0, 1.0, 3.0]])
    distance = np.array([[1.0, 2.0, 45.0], [2.0, 0.0, 1.0]])  # 45 m: beyond the cap; 0: no ground truth
    where = np.array([[True, True, True], [True, True, False]])
    ratios = bound_ratios(limit, distance, where, max_distance=40.0)
    assert sorted(ratios.tolist()) == [2.0, 2.0, np.inf]
    s = summarise(ratios)
    assert s["pixels"] == 3 and s["unbounded"] == pytest.approx(1 / 3)
    assert s["below"] == {"1.25": 0.0, "1.8": 0.0, "2.5": pytest.approx(2 / 3)}
    assert s["finite_quantiles_10_50_90"] == [2.0, 2.0, 2.0]
    assert summarise(np.empty(0)) == {"pixels": 0}


def test_the_reach_of_a_road_seen_from_above_is_the_ratio_of_the_heights():
    """A camera 1.5 m over a road whose truth is the road plane: with the bound's plane 0.1 m under the road
    every bounded pixel's t / D is 1.6 / 1.5 (the closed form of the margin), the rising rays unbounded."""
    from benchmarks.ground_reach import bound_ratios

    cam = _down_camera(1.5)
    road = ground_distance(cam, dtype=torch.float64).numpy()
    limit = ground_distance(cam, plane_height_m=-0.1, dtype=torch.float64).numpy()
    truth = np.where(np.isfinite(road), road, 20.0)  # a wall 20 m off where the rays rise
    ratios = bound_ratios(limit, truth, np.ones_like(truth, dtype=bool), max_distance=40.0)
    finite = np.isfinite(ratios)
    assert 0.5 < finite.mean() < 1.0
    np.testing.assert_allclose(ratios[finite], 1.6 / 1.5, rtol=1e-9)
