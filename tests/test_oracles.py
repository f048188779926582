"""Oracles for the whole differentiable path, before any network.

On rendered sequences (albedo and path-traced shading) with their ground-truth
distance and poses, going through fdn.data.snippets (exact camera) and the training
objective itself (fdn.objective.objective, the code Trainer.compute_losses calls, fed
ground truth instead of the networks' outputs):

1. every term of Eq. (13) is lowest at the true distance and the true poses:
   the forward photometric term, the backward one, the cross-sequence distance
   consistency (CSDCL, Eq. 12) and the total each rise when the distance is
   scaled by 1.2 or 0.8, the pose rotated by 1 degree about any axis, or its
   translation scaled by 1.1 or 0.9;
2. a free log-distance map, initialised to the median of the ground truth and
   optimised with the true poses through the photometric loss (+ smoothness),
   halves Abs Rel against the ground truth (and does not with inverted poses).
   This needs anti-aliased albedo renders (synth.render, albedo_samples): with
   a single pixel-centre ray the band-limited textures alias and every frame
   samples them differently, so even the true geometry leaves a large
   photometric error (0.060 vs 0.019 at the truth, residential 160x120).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fdn.config import load_config
from fdn.data.snippets import SnippetDataset
from fdn.evaluation.metrics import distance_metrics
from fdn.geometry.pose import euler_to_matrix, make_transform
from fdn.objective import losses, objective
from fdn.objective import poses as poses_

SIZE = (128, 96)
STRIDE = 3  # frames between target and sources: 0.75 m baseline at 27 km/h and 30 fps


@pytest.fixture(scope="module", params=["albedo", "path"])
def snippet(request, tmp_path_factory):
    """Target + two sources of a rendered city sequence, with ground truth and the dynamic masks."""
    from synth.sequence import render_sequence

    out = tmp_path_factory.mktemp(f"oracle_{request.param}") / "seq"
    render_sequence(out, "city", seed=5, frames=1 + 2 * STRIDE, size=SIZE, shading=request.param,
                    spp=16, progress=False)  # fmt: skip
    cfg = load_config("smoke", [
        f"data.sequences={json.dumps([str(out)])}", "data.crop=[]", "data.crop_reference=[]",
        f"data.width={SIZE[0]}", f"data.height={SIZE[1]}", f"data.frame_stride={STRIDE}",
    ])  # fmt: skip
    ds = SnippetDataset(cfg.data.sequences, cfg.data, augment=False, load_distance=True, load_pose=True)
    s = ds[0]
    assert s["has_distance"] and s["has_pose"]
    folder = ds.sequences[0].folder
    dynamic = torch.stack([torch.from_numpy(np.asarray(folder.dynamic(int(f)))).bool()[None] for f in s["frames"]])
    # the vehicle data agree with the rendered motion: dx = |translation| of the true pose
    assert float(s["dx"][1, 0]) == pytest.approx(float(s["T_gt"][0, 1, :3, 3].norm()), rel=0.02)
    return request.param, s, dynamic, objective.ObjectiveOptions.from_config(cfg.loss)


def _rotation(deg: float, axis: int) -> torch.Tensor:
    e = torch.zeros(3)
    e[axis] = math.radians(deg)
    return make_transform(euler_to_matrix(e), torch.zeros(3))[None]


def _smooth_support(distance: torch.Tensor, rel: float = 0.1) -> torch.Tensor:
    """[1,1,H,W] bool: a surface (> 0) whose 4-neighbours are surfaces within ``rel`` of it."""
    d = F.pad(distance, (1, 1, 1, 1), mode="replicate")
    centre = d[..., 1:-1, 1:-1]
    ok = centre > 0
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = d[..., dy : dy + centre.shape[-2], dx : dx + centre.shape[-1]]
        ok = ok & (nb > 0) & ((nb - centre).abs() <= rel * centre)
    return ok


def _terms(s, dynamic: torch.Tensor, scale: float, T_source_centre: dict[int, torch.Tensor], options):
    """Eq. (13) through fdn.objective.objective with ground truth in place of the networks' outputs.

    distance: the true maps of every frame times ``scale`` (0 = sky stays invalid in the
    warp); poses: every pair composed from the centre's by fdn.objective.poses.snippet_poses, the
    composition the trainer uses on PoseNet's output. Moving objects break the
    static-scene assumption of the warp, so ``keep`` removes them from the targets.
    """
    n = s["images"].shape[0]
    distances = {0: {f: s["distance"][f][None] * scale for f in range(n)}}
    keep = {f: ~dynamic[f][None] for f in range(n)}
    # ground truth has holes (0 = sky), and between the pixel centres of an occlusion boundary
    # no distance exists to interpolate: CSDCL samples and smoothness only where it is defined
    defined = {f: _smooth_support(s["distance"][f][None]) & keep[f] for f in range(n)}
    poses = poses_.snippet_poses(T_source_centre, n // 2)
    result = objective.objective(s["images"][None], distances, poses, s["camera"], options, keep=keep,
                                 defined=defined)  # fmt: skip
    return {k: float(result.logs[k]) for k in (*TERMS, "loss")}


TERMS = ("photometric_forward", "photometric_backward", "distance_consistency")


def test_true_distance_and_pose_minimise_every_term_of_the_objective(snippet):
    shading, s, dynamic, options = snippet
    c = s["images"].shape[0] // 2
    # the true poses of the centre from the data set's poses.json (float64 composition)
    gt = poses_.ground_truth_poses(s["T_world_camera"][None])
    true_poses = {k: gt[(k, c)] for k in (0, 2)}  # T_{source}_{target}
    true = _terms(s, dynamic, 1.0, true_poses, options)
    perturbed = {
        "distance x1.2": _terms(s, dynamic, 1.2, true_poses, options),
        "distance x0.8": _terms(s, dynamic, 0.8, true_poses, options),
    }
    for axis in range(3):
        for sign in (1.0, -1.0):
            rotated = {k: _rotation(sign, axis) @ T for k, T in true_poses.items()}
            perturbed[f"rotation {sign:+.0f} deg about {'xyz'[axis]}"] = _terms(s, dynamic, 1.0, rotated, options)
    for factor in (1.1, 0.9):
        scaled = {}
        for k, T in true_poses.items():
            T = T.clone()
            T[:, :3, 3] *= factor
            scaled[k] = T
        perturbed[f"translation x{factor}"] = _terms(s, dynamic, 1.0, scaled, options)
    print(f"{shading}: truth " + ", ".join(f"{k} {v:.4g}" for k, v in true.items()))
    # CSDCL (Eq. 12) is an L1 in metres: shrinking every distance by 0.8 also shrinks the
    # residual the truth leaves (occlusions), so its margin is the smallest (measured 1.04x
    # for x0.8, 128x96 city; every other perturbation >= 1.07x)
    margin = {"photometric_forward": 1.05, "photometric_backward": 1.05, "distance_consistency": 1.02, "loss": 1.05}
    failures = []
    for name, values in perturbed.items():
        print(f"  {name}: " + ", ".join(f"{k} {v / true[k]:.3f}x" for k, v in values.items()))
        for term, m in margin.items():
            if not values[term] > m * true[term]:
                failures.append(f"{name}: {term} {values[term]:.4g} <= {m} x true {true[term]:.4g}")
    assert not failures, f"{shading}: " + "; ".join(failures)


ORACLE_SIZE = (160, 128)  # multiples of 32 (data config); the calibration is resized exactly (aspect_ratio)
ORACLE_SOURCES = (0, 2, 4, 6)  # snippet positions of the sources (t-3, t-1, t+1, t+3: 0.25 and 0.75 m baselines)
ORACLE_TARGET = 3


@pytest.fixture(scope="module")
def oracle_snippet(tmp_path_factory):
    """7 consecutive frames of a residential drive (anti-aliased albedo), target = centre frame."""
    from synth.sequence import render_sequence

    out = tmp_path_factory.mktemp("oracle_free_map") / "seq"
    # residential: facades on both sides (the asphalt is nearly textureless);
    # albedo shading anti-aliased with the default 16 sub-pixel rays (synth.render)
    render_sequence(out, "residential", seed=5, frames=7, size=ORACLE_SIZE, shading="albedo", progress=False)
    cfg = load_config("smoke", [
        f"data.sequences={json.dumps([str(out)])}", "data.crop=[]", "data.crop_reference=[]",
        f"data.width={ORACLE_SIZE[0]}", f"data.height={ORACLE_SIZE[1]}", "data.frame_stride=1",
        "data.snippet_length=7",
    ])  # fmt: skip
    ds = SnippetDataset(cfg.data.sequences, cfg.data, augment=False)
    s = ds[0]
    assert s["has_distance"] and s["has_pose"] and list(s["frames"]) == list(range(7))
    dynamic = torch.from_numpy(np.asarray(ds.sequences[0].folder.dynamic(ORACLE_TARGET))).bool()[None, None]
    return s, dynamic


# no automask (the identity warp is no competitor for a free map) and no clipping
FREE_MAP_OPTIONS = objective.ObjectiveOptions(automask=False, percentile=None)


def _gaussian_blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur [B,C,H,W] (replicate padding): a scale space at full resolution."""
    if sigma <= 0:
        return image
    r = int(math.ceil(3 * sigma))
    k = torch.exp(-torch.arange(-r, r + 1, dtype=image.dtype) ** 2 / (2 * sigma**2))
    k = k / k.sum()
    c = image.shape[1]
    x = F.conv2d(F.pad(image, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)


def _optimise_free_map(s, keep: torch.Tensor, poses: list[torch.Tensor], start: float) -> torch.Tensor:
    """Free log-distance map [1,1,H,W] optimised with Adam through fdn.geometry.warp + fdn.objective.losses.

    Coarse to fine: the map is log(start) + up(P8) + up(P4), P8 / P4 free grids at 1/8 and
    1/4 of the resolution, bilinearly upsampled (a per-pixel map is under-determined on
    flat paint: measured, it drifts even when started at the truth). Stages blur the
    images (sigma 4, 2, 1 px) so that the constant start is inside the basin of the
    photometric loss (its gradient only sees about a pixel around the current match);
    stage 1 moves P8 only. Loss: fdn.objective.objective.photometric_forward (per-pixel minimum over
    the sources, Eq. 8) over ``keep`` + 0.05 smoothness (Eq. 11).
    """
    camera = s["camera"]
    images = s["images"][None]
    h, w = images.shape[-2:]
    T_source_target = {(k, ORACLE_TARGET): T for k, T in zip(ORACLE_SOURCES, poses)}
    params = [torch.zeros(1, 1, math.ceil(h / f), math.ceil(w / f), requires_grad=True) for f in (8, 4)]

    def log_distance() -> torch.Tensor:
        return math.log(start) + sum(F.interpolate(p, size=(h, w), mode="bilinear", align_corners=False) for p in params)

    for stage, sigma in enumerate((4.0, 2.0, 1.0)):
        blurred = _gaussian_blur(images[0], sigma)[None]  # [1, N, 3, H, W]
        optimiser = torch.optim.Adam(params[: stage + 1], lr=0.1)
        for _ in range(40):
            distance = log_distance().exp()
            # the training objective's forward term (ego mask & keep, per-pixel minimum, Eq. 8)
            loss, _, _ = objective.photometric_forward(blurred, distance, T_source_target, camera, ORACLE_TARGET,
                                                       ORACLE_SOURCES, FREE_MAP_OPTIONS, keep={ORACLE_TARGET: keep})  # fmt: skip
            loss = loss + 0.05 * losses.smoothness_loss(distance, blurred[:, ORACLE_TARGET])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    return log_distance().detach()


def _free_map_abs_rel(s, dynamic: torch.Tensor, poses: list[torch.Tensor]) -> tuple[float, float]:
    gt = s["distance"][ORACLE_TARGET][None]  # [1, 1, H, W]
    # static, non-sky pixels inside the image circle: sky (gt 0) has no distance and
    # moving objects break the static-scene assumption of the warp
    keep = s["camera"].pixel_rays("cpu")[1][None, None] & (gt > 0) & ~dynamic
    gt_np, keep_np = gt[0, 0].numpy(), keep[0, 0].numpy()
    start = float(np.median(gt_np[keep_np]))  # the constant start: Abs Rel = the scene's spread
    pred = _optimise_free_map(s, keep, poses, start).exp()[0, 0].numpy()
    before = distance_metrics(np.full_like(gt_np, start), gt_np, 80.0, valid=keep_np)["abs_rel"]
    after = distance_metrics(pred, gt_np, 80.0, valid=keep_np)["abs_rel"]
    return before, after


@pytest.mark.slow
def test_free_distance_map_recovers_the_ground_truth(oracle_snippet):
    """A free distance map from a constant start, optimised with the TRUE poses through the
    photometric loss, halves Abs Rel; with the inverted poses (the wrong direction) it does not."""
    torch.set_num_threads(1)
    s, dynamic = oracle_snippet
    poses = [s["T_gt"][k, ORACLE_TARGET][None] for k in ORACLE_SOURCES]  # T_{source}_{target}
    before, after = _free_map_abs_rel(s, dynamic, poses)
    print(f"free map, true poses: Abs Rel {before:.3f} -> {after:.3f}")
    assert after <= 0.5 * before, f"Abs Rel {before:.3f} -> {after:.3f}"
    # the same optimisation with T_{target}_{source} in place of T_{source}_{target} must fail
    inverted = [torch.linalg.inv(T) for T in poses]
    _, after_inverted = _free_map_abs_rel(s, dynamic, inverted)
    print(f"free map, inverted poses: Abs Rel {before:.3f} -> {after_inverted:.3f}")
    assert after_inverted > 0.8 * before, f"inverted poses still give Abs Rel {after_inverted:.3f}"
