"""Oracles for the whole differentiable path, before any network.

On rendered sequences (albedo and path-traced shading) with their ground-truth
distance and poses, going through fdn.data (exact camera), fdn.warp and
fdn.losses exactly as training does:

1. the photometric loss is lowest at the true distance and the true pose:
   scaling the distance by 1.2 or 0.8, rotating the pose by 1 degree about any
   axis, or scaling its translation by 1.1 or 0.9 all raise it;
2. a free per-pixel log-distance map, initialised to a constant and optimised
   with the true poses through the photometric loss (+ smoothness), should
   approach the ground truth. See the xfail reason: on the current renders
   the photometric objective alone does not recover the (nearly textureless)
   road from a constant start.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fdn import losses
from fdn.config import load_config
from fdn.data import SnippetDataset
from fdn.metrics import distance_metrics
from fdn.pose import euler_to_matrix, make_transform
from fdn.warp import inverse_warp

SIZE = (128, 96)
STRIDE = 3  # frames between target and sources: 0.75 m baseline at 27 km/h and 30 fps


@pytest.fixture(scope="module", params=["albedo", "path"])
def snippet(request, tmp_path_factory):
    """Target + two sources of a rendered city sequence, with ground truth and the dynamic mask."""
    from synth.sequence import render_sequence

    out = tmp_path_factory.mktemp(f"oracle_{request.param}") / "seq"
    render_sequence(out, "city", seed=5, frames=1 + 2 * STRIDE, size=SIZE, shading=request.param,
                    spp=16, progress=False)  # fmt: skip
    cfg = load_config("smoke", [
        f"data.sequences={json.dumps([str(out)])}", "data.crop=[]", "data.crop_reference=[]",
        f"data.width={SIZE[0]}", f"data.height={SIZE[1]}", f"data.frame_stride={STRIDE}",
    ])  # fmt: skip
    ds = SnippetDataset(cfg.data.sequences, cfg.data, augment=False)
    s = ds[0]
    assert s["has_distance"] and s["has_pose"]
    folder = ds.sequences[0].folder
    dynamic = torch.from_numpy(np.asarray(folder.dynamic(int(s["frames"][1])))).bool()[None, None]
    # the vehicle data agree with the rendered motion: dx = |translation| of the true pose
    assert float(s["dx"][1, 0]) == pytest.approx(float(s["T_gt"][0, 1, :3, 3].norm()), rel=0.02)
    return request.param, s, dynamic


def _photometric(s, dynamic: torch.Tensor, distance: torch.Tensor, poses: dict[int, torch.Tensor],
                 images: torch.Tensor | None = None, camera=None, clip: float | None = None) -> torch.Tensor:  # fmt: skip
    """Forward-sequence photometric loss of the centre frame (ego mask, per-pixel min over sources)."""
    images = s["images"][None] if images is None else images
    camera = s["camera"] if camera is None else camera
    warped, valid = [], []
    for k in (0, 2):
        w, v = inverse_warp(images[:, k], distance, poses[k], camera)
        warped.append(w)
        valid.append(v & ~dynamic)  # moving objects break the static-scene assumption
    loss, _ = losses.reprojection_loss(images[:, 1], warped, valid, sources=None, clip_percentile=clip)
    return loss


def _rotation(deg: float, axis: int) -> torch.Tensor:
    e = torch.zeros(3)
    e[axis] = math.radians(deg)
    return make_transform(euler_to_matrix(e), torch.zeros(3))[None]


def test_true_distance_and_pose_minimise_the_photometric_loss(snippet):
    shading, s, dynamic = snippet
    distance = s["distance"][1][None]  # 0 (sky) is never valid in the warp
    poses = {k: s["T_gt"][k, 1][None] for k in (0, 2)}  # T_{source}_{target}
    true = float(_photometric(s, dynamic, distance, poses))
    perturbed = {
        "distance x1.2": _photometric(s, dynamic, distance * 1.2, poses),
        "distance x0.8": _photometric(s, dynamic, distance * 0.8, poses),
    }
    for axis in range(3):
        for sign in (1.0, -1.0):
            rotated = {k: _rotation(sign, axis) @ T for k, T in poses.items()}
            perturbed[f"rotation {sign:+.0f} deg about {'xyz'[axis]}"] = _photometric(s, dynamic, distance, rotated)
    for factor in (1.1, 0.9):
        scaled = {}
        for k, T in poses.items():
            T = T.clone()
            T[:, :3, 3] *= factor
            scaled[k] = T
        perturbed[f"translation x{factor}"] = _photometric(s, dynamic, distance, scaled)
    for name, value in perturbed.items():
        assert float(value) > 1.05 * true, f"{shading}: {name} gives {float(value):.4f} <= true {true:.4f}"


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="measured 04:45-04:55 UTC on city seed 5, 128x96: a free log-distance map (4-level pyramid "
    "parameterisation, photometric loss at 4 image scales + edge-aware smoothness, 300 Adam steps) does "
    "not reduce Abs Rel from the constant start (0.76 -> 0.8-1.0, albedo and path). The objective is "
    "degenerate per pixel on these renders: started AT the truth, the same optimiser lowers the loss "
    "from 0.090 to 0.035 while drifting to Abs Rel 0.14, and the road (most of the view) is nearly "
    "textureless, so far distances match it about as well as the truth. The true geometry is still the "
    "minimum against global perturbations (test above)",
)
def test_free_distance_map_recovers_the_ground_truth(snippet):
    shading, s, dynamic = snippet
    if shading == "path":
        pytest.skip("the known failure is recorded once, on the albedo render (keeps the suite fast)")
    gt = s["distance"][1, 0].numpy()
    camera = s["camera"]
    valid = camera.pixel_rays("cpu")[1].numpy()
    poses = {k: s["T_gt"][k, 1][None] for k in (0, 2)}
    h, w = gt.shape
    start = float(np.median(gt[gt > 0]))  # the best constant in the log sense: a hard start to beat
    levels = 4
    params = [torch.zeros(1, 1, h >> l, w >> l, requires_grad=True) for l in range(levels)]
    pyramid = []
    for level in range(levels):
        cam = camera if level == 0 else camera.resized(w >> level, h >> level)
        imgs = s["images"][None] if level == 0 else F.avg_pool2d(s["images"], 2**level)[None]
        dyn = dynamic if level == 0 else F.avg_pool2d(dynamic.float(), 2**level) > 0
        pyramid.append((cam, imgs, dyn))

    def log_distance() -> torch.Tensor:
        up = [p if p.shape[-1] == w else F.interpolate(p, size=(h, w), mode="bilinear", align_corners=False)
              for p in params]  # fmt: skip
        return math.log(start) + sum(up)

    optimiser = torch.optim.Adam(params, lr=0.05)
    for _ in range(300):
        log_d = log_distance()
        loss = 0.0
        for level, (cam, imgs, dyn) in enumerate(pyramid):
            d = log_d.exp() if level == 0 else F.avg_pool2d(log_d, 2**level).exp()
            loss = loss + _photometric(s, dyn, d, poses, imgs, cam, clip=95.0) + 0.01 * losses.smoothness_loss(d, imgs[:, 1])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    before = distance_metrics(np.full_like(gt, start), gt, 80.0, valid=valid)["abs_rel"]
    after = distance_metrics(log_distance().detach().exp()[0, 0].numpy(), gt, 80.0, valid=valid)["abs_rel"]
    assert after <= 0.5 * before, f"{shading}: Abs Rel {before:.3f} -> {after:.3f}"
