"""loss.wide_source_max_flow: a source beyond +-1 counts only where the predicted flow to it is small
(beside the +-1 source on its side, or instead of it: loss.wide_sources).

The flow of a warp grid is checked against a closed form (a rotation about the optical axis
turns every pixel about the principal point); the gate's limits against the objectives it must
reduce to; its split of near and far pixels against errors computed source by source, with the
flow taken from the camera's projection rather than from the grid.
"""

from __future__ import annotations

import math

import pytest
import torch

from fdn.config import ConfigError, load_config
from fdn.geometry.camera import FisheyeCamera
from fdn.geometry.warp import backproject, flow_magnitude, sample, sample_grid, transform_map
from fdn.objective import losses, objective


def _rotation_z(angle: float) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(angle), math.sin(angle)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    return T[None]


def test_flow_of_a_roll_is_the_chord_about_the_principal_point():
    """Rolling the camera by psi about its axis moves pixel p by 2 r sin(psi / 2), r = |p - c|
    (a radially symmetric camera with aspect ratio 1), whatever the distance."""
    camera = FisheyeCamera(64, 48, (30.0, 0.0, -2.0, 0.0), cx_offset=1.3, cy_offset=-0.7)
    psi = 0.05
    distance = 3.0 + 10.0 * torch.rand(1, 1, 48, 64, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    grid, valid, _ = sample_grid(distance, _rotation_z(psi), camera)
    flow = flow_magnitude(grid)
    v, u = torch.meshgrid(torch.arange(48.0, dtype=torch.float64), torch.arange(64.0, dtype=torch.float64),
                          indexing="ij")  # fmt: skip
    r = ((u - camera.cx) ** 2 + (v - camera.cy) ** 2).sqrt()
    chord = 2.0 * r * math.sin(psi / 2.0)
    inside = valid[0, 0]
    assert inside.float().mean() > 0.5
    torch.testing.assert_close(flow[0, 0][inside], chord[inside], rtol=0, atol=1e-6)
    assert (flow[0, 0][~inside] > 1.0).all()  # an invalid sample is sent outside the image
    assert not flow.requires_grad


def _snippet(n: int, near: float = 2.0, far: float = 60.0):
    """A forward-moving camera over random images; the bottom half of every map is near, the top far."""
    camera = FisheyeCamera(64, 48, (30.0, 0.0, -2.0, 0.0))
    g = torch.Generator().manual_seed(3)
    images = torch.rand(1, n, 3, 48, 64, generator=g, dtype=torch.float64)
    world = []
    for f in range(n):
        T = torch.eye(4, dtype=torch.float64)
        T[:3, 3] = torch.tensor([0.05, 0.0, 0.5 * (f - n // 2)], dtype=torch.float64)
        world.append(T)
    poses = {(a, b): (torch.linalg.inv(world[a]) @ world[b])[None] for a in range(n) for b in range(n) if a != b}
    rows = torch.arange(48, dtype=torch.float64).view(1, 1, 48, 1).expand(1, 1, 48, 64)
    base = torch.where(rows >= 24, torch.full_like(rows, near), torch.full_like(rows, far))
    maps = {0: {f: base * (1.0 + 0.1 * torch.rand(1, 1, 48, 64, generator=g, dtype=torch.float64))
                for f in range(n)}}  # fmt: skip
    return camera, images, maps, poses


def test_an_unreachable_limit_is_the_ungated_objective_and_a_zero_one_is_the_three_frame_forward_term():
    camera, images, maps, poses = _snippet(5)
    plain = objective.objective(images, maps, poses, camera, objective.ObjectiveOptions())
    everywhere = objective.objective(images, maps, poses, camera, objective.ObjectiveOptions(wide_source_max_flow=1e9))
    for name, value in plain.terms[0].items():
        torch.testing.assert_close(everywhere.terms[0][name], value, rtol=1e-12, atol=0)
    # a limit no pixel meets: the +-2 sources never count, so the forward term is frames 1-3's;
    # the backward term averages frames 1, 3 (as there) and frames 0, 4 (nothing counted: 0)
    nowhere = objective.objective(images, maps, poses, camera, objective.ObjectiveOptions(wide_source_max_flow=1e-9))
    sub = {0: {f - 1: maps[0][f] for f in (1, 2, 3)}}
    sub_poses = {(a - 1, b - 1): T for (a, b), T in poses.items() if a in (1, 2, 3) and b in (1, 2, 3)}
    three = objective.objective(images[:, 1:4], sub, sub_poses, camera, objective.ObjectiveOptions())
    torch.testing.assert_close(nowhere.terms[0]["photometric_forward"], three.terms[0]["photometric_forward"],
                               rtol=1e-12, atol=0)  # fmt: skip
    torch.testing.assert_close(nowhere.terms[0]["photometric_backward"],
                               0.5 * three.terms[0]["photometric_backward"], rtol=1e-12, atol=0)  # fmt: skip
    torch.testing.assert_close(nowhere.terms[0]["distance_consistency"], plain.terms[0]["distance_consistency"],
                               rtol=1e-12, atol=0)  # CSDCL keeps every pair  # fmt: skip
    # a 3-frame snippet has no wide source: the option changes nothing
    three_gated = objective.objective(images[:, 1:4], sub, sub_poses, camera,
                                      objective.ObjectiveOptions(wide_source_max_flow=1e-9))  # fmt: skip
    torch.testing.assert_close(three_gated.total, three.total, rtol=1e-12, atol=0)


def _flow_by_projection(distance: torch.Tensor, T: torch.Tensor, camera: FisheyeCamera) -> torch.Tensor:
    """|flow| through the camera's own project (not through the warp grid)."""
    points = transform_map(T, backproject(distance, camera)).permute(0, 2, 3, 1)
    uv, _ = camera.project(points)
    v, u = torch.meshgrid(torch.arange(48.0, dtype=torch.float64), torch.arange(64.0, dtype=torch.float64),
                          indexing="ij")  # fmt: skip
    return (uv - torch.stack([u, v], -1)).norm(dim=-1)[:, None]


def test_the_far_pixels_see_four_sources_and_the_near_ones_two():
    camera, images, maps, poses = _snippet(5)
    distance = maps[0][2]
    flow = {s: _flow_by_projection(distance, poses[(s, 2)], camera) for s in (0, 4)}
    far_rows, near_rows = slice(4, 20), slice(33, 46)
    limit = 1.0  # per frame, input pixels: between the far and the near rows' flows
    assert max(float(flow[s][..., far_rows, :].max()) for s in (0, 4)) < 2 * limit
    assert min(float(flow[s][..., near_rows, 8:56].min()) for s in (0, 4)) > 2 * limit
    options = objective.ObjectiveOptions(wide_source_max_flow=limit, automask=False, percentile=None)
    _, info, _ = objective.photometric_forward(images, distance, poses, camera, 2, [0, 1, 3, 4], options)
    # the reference: every source's error alone, each +-2 one dropped where its projected flow >= 2 * limit
    errors = {}
    for s in (0, 1, 3, 4):
        grid, valid, _ = sample_grid(distance, poses[(s, 2)], camera)
        errors[s] = losses.photometric_error(images[:, 2], sample(images[:, s], grid), options.alpha, valid)
        if s in (0, 4):
            errors[s] = torch.where(flow[s] < 2 * limit, errors[s], torch.full_like(errors[s], losses.INVALID_ERROR))
    expected = torch.minimum(torch.minimum(errors[0], errors[1]), torch.minimum(errors[3], errors[4]))
    torch.testing.assert_close(info["error"], expected, rtol=1e-12, atol=0)
    # and it is a choice: far pixels do take a +-2 source somewhere, near pixels never
    near_pair = torch.minimum(errors[1], errors[3])
    assert (expected[..., far_rows, :] < near_pair[..., far_rows, :]).any()
    torch.testing.assert_close(expected[..., near_rows, 8:56], near_pair[..., near_rows, 8:56], rtol=0, atol=0)


def test_instead_one_source_per_side_counts_at_every_pixel():
    """wide_sources = "instead": where the +-2 source counts the +-1 source on its side does not,
    so every pixel takes its minimum over exactly one source per side."""
    camera, images, maps, poses = _snippet(5)
    distance = maps[0][2]
    limit = 1.0
    options = objective.ObjectiveOptions(wide_source_max_flow=limit, wide_sources="instead", automask=False,
                                         percentile=None)  # fmt: skip
    _, info, _ = objective.photometric_forward(images, distance, poses, camera, 2, [0, 1, 3, 4], options)
    errors, far = {}, {}
    for s in (0, 1, 3, 4):
        grid, valid, _ = sample_grid(distance, poses[(s, 2)], camera)
        errors[s] = losses.photometric_error(images[:, 2], sample(images[:, s], grid), options.alpha, valid)
    for wide, near in ((0, 1), (4, 3)):
        far[wide] = _flow_by_projection(distance, poses[(wide, 2)], camera) < 2 * limit
        errors[near] = torch.where(far[wide], torch.full_like(errors[near], losses.INVALID_ERROR), errors[near])
        errors[wide] = torch.where(far[wide], errors[wide], torch.full_like(errors[wide], losses.INVALID_ERROR))
    expected = torch.minimum(torch.minimum(errors[0], errors[1]), torch.minimum(errors[3], errors[4]))
    torch.testing.assert_close(info["error"], expected, rtol=1e-12, atol=0)
    assert far[0][..., 4:20, :].all() and not far[0][..., 33:46, 8:56].any()
    # without a limit every pixel takes the +-2 sources alone: the objective of frames 0, 2, 4
    every = objective.ObjectiveOptions(wide_sources="instead", automask=False, percentile=None)
    _, info_every, _ = objective.photometric_forward(images, distance, poses, camera, 2, [0, 1, 3, 4], every)
    _, info_02, _ = objective.photometric_forward(images, distance, poses, camera, 2, [0, 4], every)
    torch.testing.assert_close(info_every["error"], info_02["error"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="wide_sources"):
        objective.ObjectiveOptions(wide_sources="both")


def test_the_limit_is_in_input_pixels_at_every_scale():
    """At scale s computed at its own resolution a pixel spans 2^s input pixels: the same
    limit admits the same (far) part of the image at scale 0 and scale 1."""
    camera, images, maps, poses = _snippet(5)
    grid0, _, _ = sample_grid(maps[0][2], poses[(4, 2)], camera)
    half = objective.camera_at(camera, (24, 32))
    coarse = torch.nn.functional.interpolate(maps[0][2], size=(24, 32), mode="area")
    grid1, _, _ = sample_grid(coarse, poses[(4, 2)], half)
    options = objective.ObjectiveOptions(wide_source_max_flow=3.0)  # splits the near rows (3-11 px per frame)
    fine = objective.wide_count(grid0, 2, options, 1.0)
    pooled = torch.nn.functional.avg_pool2d(fine.double(), 2) > 0.5

    def agreement(input_pixels: float) -> float:
        coarse_count = objective.wide_count(grid1, 2, options, input_pixels)
        return float((pooled == coarse_count)[..., 2:22, 4:28].double().mean())  # away from the border

    assert agreement(2.0) > 0.98  # measured 0.998 (the gate's edge)
    assert agreement(1.0) < 0.8  # the limit read in the coarse scale's own pixels admits near pixels
    assert objective.wide_count(grid0, 1, options) is None  # +-1 always counts
    assert objective.wide_count(grid0, 2, objective.ObjectiveOptions()) is None  # off


def test_gradients_do_not_flow_through_the_choice():
    camera, images, maps, poses = _snippet(5)
    distance = maps[0][2].clone().requires_grad_(True)
    options = objective.ObjectiveOptions(wide_source_max_flow=1.5)
    loss, _, _ = objective.photometric_forward(images, distance, poses, camera, 2, [0, 1, 3, 4], options)
    (grad,) = torch.autograd.grad(loss, distance)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_config_key_and_its_bounds():
    cfg = load_config("cpu", ["data.snippet_length=5", "loss.wide_source_max_flow=1.5"])
    assert objective.ObjectiveOptions.from_config(cfg.loss).wide_source_max_flow == 1.5
    cfg = load_config("cpu", ["data.snippet_length=5", "loss.wide_sources=instead"])
    assert objective.ObjectiveOptions.from_config(cfg.loss).wide_sources == "instead"
    with pytest.raises(ConfigError, match="loss.wide_sources"):
        load_config("cpu", ["loss.wide_sources=both"])
    assert load_config("cpu").loss.wide_source_max_flow == 0.0
    with pytest.raises(ConfigError, match="loss.wide_source_max_flow"):
        load_config("cpu", ["loss.wide_source_max_flow=-1"])
    with pytest.raises(ValueError, match=">= 0"):
        objective.ObjectiveOptions(wide_source_max_flow=-0.5)


def test_count_masks_must_match_the_sources():
    target = torch.rand(1, 3, 8, 8, dtype=torch.float64)
    with pytest.raises(ValueError, match="count masks"):
        losses.reprojection_loss(target, [target, target], counts=[None])
