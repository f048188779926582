"""The paper's objective (Eq. 13) as pure functions of images, distances and poses.

Inputs, for a batch of N-frame snippets with the target c = N // 2:

- ``images`` [B, N, 3, H, W]: the un-augmented frames the loss compares;
- ``distances``: ``{scale s: {frame f: D [B, 1, H/2^s, W/2^s]}}`` (the network's
  output per frame and scale, or ground truth: ``{0: {f: D_gt}}``). A depth
  network's maps are depth z (``output="depth"``) and are converted to distance
  with the rays of the resolution they are warped at;
- ``poses``: :data:`Poses`, ``{(a, b): T_a_b [B, 4, 4]}`` mapping camera b into
  camera a (CONVENTIONS.md), so the paper's T_{t->t'} is ``poses[(t', t)]``. Built
  from PoseNet or from ground truth by fdn.objective.poses (the pose convention's one
  home). Only the pairs that a term uses are read;
- ``camera``: one camera or a list of B cameras (fdn.geometry.camera_batch).

Nothing here knows about networks, the dataset or ground truth: the trainer and
the oracle tests call the same code.

Where each scale's terms are computed (``ObjectiveOptions.scale_resolution``):

- ``"own"`` (default; the paper's Sec. "Final Training Loss": 4 scales "to prevent the
  training objective getting stuck in the local minima due to the gradient locality of
  the bilinear sampler", as in Zhou et al. 2017 and Godard et al. 2017): scale s warps
  and compares at its own resolution H/2^s x W/2^s, the images area-averaged to it and
  the camera resized exactly (:func:`images_at`, :func:`camera_at`). A pixel of scale s
  spans 2^s input pixels, so the coarse scales see motion errors 2^s times larger than
  the bilinear sampler's one-pixel reach at full resolution (benchmarks/results/
  resolution.json: between frames the nearest road, the bottom eighth of the rows, moves
  7.5 px at 128x64 and 15 px at 256x128, and a constant 6 m start misses that by 5 and
  10 px);
- ``"input"`` (monodepth2): every scale's map is upsampled bilinearly to the input size
  and every term is computed at full resolution. The gradient then reaches about one
  input pixel at every scale, and the basin of the photometric loss shrinks as the
  resolution grows: at 256x128 the nearest road stays far (README, "The resolution
  failure").

Terms of one scale:

- ^nL_p^f (:func:`photometric_forward`): I_c from every source, Eq. 8-10;
- ^nL_p^b (:func:`photometric_backward`): each source frame as target, I_c as
  the source, averaged over those targets;
- ^nL_dc (:func:`distance_consistency`, Eq. 12): every pair i < j, both
  directions, summed;
- ^nL_s (:func:`smoothness`, Eq. 11): every target's map at the scale's own
  resolution against the image area-averaged to it, averaged;

and :func:`objective` sums them over the scales (Eq. 13, fdn.objective.losses.multiscale_total).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from fdn.config import SCALE_RESOLUTIONS, WIDE_SOURCES, LossConfig
from fdn.errors import UserError
from fdn.geometry.camera import CameraModel
from fdn.geometry.camera_batch import Cameras, depth_to_distance, pixel_valid
from fdn.geometry.warp import distance_in_source, flow_magnitude, sample, sample_grid
from fdn.objective import losses

__all__ = [
    "Poses",
    "Grids",
    "ObjectiveOptions",
    "ObjectiveResult",
    "upsample_distances",
    "log_l1_to_ground_truth",
    "images_at",
    "camera_at",
    "wide_count",
    "photometric_forward",
    "photometric_backward",
    "distance_consistency",
    "smoothness",
    "mask_at",
    "scale_terms",
    "objective",
]

Poses = Mapping[tuple[int, int], Tensor]  # (a, b) -> T_a_b [B, 4, 4]: camera b -> camera a
Masks = Mapping[int, Tensor]  # frame -> [B, 1, H, W] bool: pixels the photometric terms may use
#: (a, b) -> fdn.geometry.warp.sample_grid of frame a's pixels into camera b (grid, valid, points):
#: one scale's terms share them (the forward sequence's warps are CSDCL's pairs (c, s), the
#: backward sequence's its pairs (s, c)), so 6 of 10 grids are computed per 3-frame scale.
Grids = dict[tuple[int, int], tuple[Tensor, Tensor, Tensor]]


@dataclass(frozen=True)
class ObjectiveOptions:
    """The loss settings (fdn.config.LossConfig) the objective reads."""

    alpha: float = 0.85  # SSIM weight, Eq. (8)
    beta: float = 0.001  # smoothness weight, Eq. (11); 0 = no smoothness term
    gamma: float = 0.001  # CSDCL weight, Eq. (12)
    percentile: float | None = 95.0  # photometric clipping; None = none
    automask: bool = True  # Eq. (10)
    # omega removes a pixel only where its identity error is below this too (losses.automask); 0 = Eq. (10)
    automask_identity_limit: float = 0.0
    automask_identity_limit_from_step: int = 0  # the optimiser step from which the limit applies (at_step)
    automask_identity_limit_from_scale: int = 0  # the finest scale at which it applies (at_scale)
    ego_mask: bool = True  # M_{t->t'}
    backward_sequence: bool = True
    csdcl: bool = True
    mean_over_scales: bool = True  # Eq. (13) "averaged over scale"
    scale_resolution: str = "own"  # "own": scale s at H/2^s x W/2^s; "input": upsampled to H x W (monodepth2)
    # largest |t' - t| of a source at scale s (entry s, the last for the scales beyond); () = all
    max_offset_by_scale: tuple[int, ...] = ()
    # a source k > 1 frames from its target counts at a pixel only where the predicted flow to
    # it is below k times this many input pixels (the pixel is far: one frame gives it little
    # parallax); 0 = everywhere (:func:`wide_count`)
    wide_source_max_flow: float = 0.0
    wide_sources: str = "beside"  # a counted wide source joins the +-1 one ("beside") or replaces it ("instead")

    def __post_init__(self) -> None:
        if self.scale_resolution not in SCALE_RESOLUTIONS:
            raise ValueError(f"fdn.objective.objective: scale_resolution must be one of {SCALE_RESOLUTIONS}, "
                             f"got {self.scale_resolution!r}")
        if any(int(k) < 1 for k in self.max_offset_by_scale):
            raise ValueError(f"fdn.objective.objective: max_offset_by_scale entries must be >= 1, "
                             f"got {self.max_offset_by_scale!r}")
        if self.wide_sources not in WIDE_SOURCES:
            raise ValueError(f"fdn.objective.objective: wide_sources must be one of {WIDE_SOURCES}, "
                             f"got {self.wide_sources!r}")
        if not self.automask_identity_limit >= 0.0:
            raise ValueError(f"fdn.objective.objective: automask_identity_limit must be >= 0, "
                             f"got {self.automask_identity_limit!r}")
        for name in ("automask_identity_limit_from_step", "automask_identity_limit_from_scale"):
            if getattr(self, name) < 0:
                raise ValueError(f"fdn.objective.objective: {name} must be >= 0, got {getattr(self, name)!r}")
        if not self.wide_source_max_flow >= 0.0:
            raise ValueError(f"fdn.objective.objective: wide_source_max_flow must be >= 0, "
                             f"got {self.wide_source_max_flow!r}")

    def at_step(self, step: int) -> "ObjectiveOptions":
        """The options of optimiser step ``step``: without the automask's identity limit before
        ``automask_identity_limit_from_step``, these options from it on."""
        if self.automask_identity_limit > 0 and step < self.automask_identity_limit_from_step:
            return replace(self, automask_identity_limit=0.0)
        return self

    def at_scale(self, scale: int) -> "ObjectiveOptions":
        """The options of scale ``scale``'s terms: without the identity limit at the scales finer
        than ``automask_identity_limit_from_scale``."""
        if self.automask_identity_limit > 0 and scale < self.automask_identity_limit_from_scale:
            return replace(self, automask_identity_limit=0.0)
        return self

    def frames_at(self, scale: int, n: int) -> list[int]:
        """The frames of an n-frame snippet that scale ``scale``'s terms use (the target n // 2 always)."""
        c = n // 2
        if not self.max_offset_by_scale:
            return list(range(n))
        limit = self.max_offset_by_scale[min(scale, len(self.max_offset_by_scale) - 1)]
        return [f for f in range(n) if abs(f - c) <= limit]

    @classmethod
    def from_config(cls, loss: LossConfig) -> "ObjectiveOptions":
        return cls(alpha=loss.alpha, beta=loss.beta, gamma=loss.gamma, percentile=loss.percentile,
                   automask=loss.automask, automask_identity_limit=loss.automask_identity_limit,
                   automask_identity_limit_from_step=loss.automask_identity_limit_from_step,
                   automask_identity_limit_from_scale=loss.automask_identity_limit_from_scale,
                   ego_mask=loss.ego_mask, backward_sequence=loss.backward_sequence, csdcl=loss.csdcl,
                   scale_resolution=loss.scale_resolution,
                   max_offset_by_scale=tuple(loss.max_offset_by_scale),
                   wide_source_max_flow=loss.wide_source_max_flow, wide_sources=loss.wide_sources)  # fmt: skip


@dataclass
class ObjectiveResult:
    """``total`` (differentiable scalar), ``logs`` (detached: ``loss``, each term averaged over
    scales, ``L_n/scale{s}``), ``terms`` ``{scale: {term: scalar}}`` (differentiable) and
    ``info`` (scale 0, forward sequence: ``error``, ``mask``, ``automask`` [B,1,H,W], ``warped``
    [B,3,H,W] from the first source; detached)."""

    total: Tensor
    logs: dict[str, Tensor]
    terms: dict[int, dict[str, Tensor]]
    info: dict[str, Tensor] = field(default_factory=dict)


# ----------------------------------------------------------------------------- terms


def upsample_distances(
    distances: Mapping[int, Tensor], size: tuple[int, int], camera: Cameras, output: str = "distance"
) -> dict[int, Tensor]:
    """``{frame: D [B,1,h,w]}`` -> ``{frame: distance [B,1,H,W]}`` at the input size.

    Bilinear (align_corners=False) where h, w differ from ``size``; a depth map z becomes the
    distance z / cos(theta) (fdn.geometry.warp backprojects along unit rays).
    """
    full = {f: (d if tuple(d.shape[-2:]) == tuple(size)
                else F.interpolate(d, size=size, mode="bilinear", align_corners=False))
            for f, d in distances.items()}  # fmt: skip
    if output == "depth":
        full = {f: depth_to_distance(d, camera) for f, d in full.items()}
    return full


def _grid(grids: Grids | None, a: int, b: int, distance: Tensor, poses: Poses, camera: Cameras
          ) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """sample_grid of frame a's pixels (``distance``: its map) into camera b, from ``grids`` when there."""
    if grids is not None and (a, b) in grids:
        return grids[(a, b)]
    found = sample_grid(distance, poses[(b, a)], camera)
    if grids is not None:
        grids[(a, b)] = found
    return found


def _keep(valid: Tensor, keep: Masks | None, frame: int) -> Tensor:
    return valid if keep is None or frame not in keep else valid & keep[frame]


def wide_count(grid: Tensor, offset: int, options: ObjectiveOptions, input_pixels: float = 1.0) -> Tensor | None:
    """Where a source ``offset`` frames from its target counts in the photometric terms; None: everywhere.

    ``grid``: the sample_grid of the target's pixels into that source [B,H,W,2] -> [B,1,H,W]
    bool. ``input_pixels``: input pixels per pixel of the grid (2^s at scale s computed at its
    own resolution). The +-1 sources count everywhere; with ``options.wide_source_max_flow`` =
    m > 0 a source k > 1 frames away counts only where the predicted flow to it is below k m
    input pixels, i.e. one frame's flow below m: far pixels, whose parallax over one frame is
    sub-pixel, get the k-times wider baseline, near ones keep the +-1 sources. The choice
    follows the prediction and carries no gradient; CSDCL, a geometric term, keeps every pair.
    Measured (README, "The baseline per pixel"): it helps the far range and costs the near one
    more the tighter m is.
    """
    k = abs(int(offset))
    if k <= 1 or options.wide_source_max_flow <= 0:
        return None
    return flow_magnitude(grid) * input_pixels < k * options.wide_source_max_flow


def _instead(counts: list[Tensor | None], offsets: Sequence[int], like: Tensor) -> list[Tensor]:
    """wide_sources = "instead": a source counts only where no wider source on its side does.

    counts: each source's :func:`wide_count` (None: everywhere); like: a [B,1,H,W] map of the target.
    """
    full = [torch.ones_like(like, dtype=torch.bool) if c is None else c for c in counts]
    out = []
    for count, k in zip(full, offsets):
        for other, j in zip(full, offsets):
            if j * k > 0 and abs(j) > abs(k):
                count = count & ~other
        out.append(count)
    return out


def photometric_forward(
    images: Tensor, distance: Tensor, poses: Poses, camera: Cameras, centre: int, sources: Sequence[int],
    options: ObjectiveOptions, keep: Masks | None = None, grids: Grids | None = None, input_pixels: float = 1.0,
    limit_where: Masks | None = None,
) -> tuple[Tensor, dict[str, Tensor], list[Tensor]]:  # fmt: skip
    """^nL_p^f: I_c reconstructed from every source (Eq. 7-10, fdn.objective.losses.reprojection_loss).

    images [B,N,3,H,W]; distance of the centre [B,1,H,W]; uses poses[(s, c)] = T_s_c.
    ``keep[c]`` (optional) removes target pixels, e.g. moving objects for an oracle;
    ``grids`` (optional) the scale's shared warp grids (:data:`Grids`); a source beyond +-1
    counts where :func:`wide_count` says (``input_pixels`` as there), beside the nearer
    sources on its side or, with ``options.wide_sources = "instead"``, in their place.
    Returns (loss, info of reprojection_loss, warped images).
    """
    warped, valids, counts = [], [], []
    for s in sources:
        grid, valid, _ = _grid(grids, centre, s, distance, poses, camera)
        wimg = sample(images[:, s], grid)
        warped.append(wimg)
        valids.append(_keep(valid, keep, centre) if options.ego_mask else (None if keep is None else keep.get(centre)))
        counts.append(wide_count(grid, s - centre, options, input_pixels))
    if options.wide_sources == "instead":
        counts = _instead(counts, [s - centre for s in sources], distance)
    loss, info = losses.reprojection_loss(
        images[:, centre], warped, valids,
        sources=[images[:, s] for s in sources] if options.automask else None,
        alpha=options.alpha, clip_percentile=options.percentile, counts=counts,
        automask_identity_limit=options.automask_identity_limit,
        automask_limit_where=None if limit_where is None else limit_where.get(centre),
    )  # fmt: skip
    return loss, info, warped


def photometric_backward(
    images: Tensor, distances: Mapping[int, Tensor], poses: Poses, camera: Cameras, centre: int,
    targets: Sequence[int], options: ObjectiveOptions, keep: Masks | None = None, grids: Grids | None = None,
    input_pixels: float = 1.0, limit_where: Masks | None = None,
) -> Tensor:  # fmt: skip
    """^nL_p^b: each frame t of ``targets`` reconstructed from I_c (poses[(c, t)] = T_c_t), averaged.

    distances {frame: [B,1,H,W]} must hold every target's map; ``grids`` as photometric_forward's.
    A target beyond +-1 counts only the pixels :func:`wide_count` admits (its term is the mean
    over those, 0 when there are none; the average over the targets stays over all of them).
    """
    back = []
    for t in targets:
        grid, valid, _ = _grid(grids, t, centre, distances[t], poses, camera)
        wimg = sample(images[:, centre], grid)
        mask = _keep(valid, keep, t) if options.ego_mask else (None if keep is None else keep.get(t))
        loss_b, _ = losses.reprojection_loss(
            images[:, t], [wimg], [mask],
            sources=[images[:, centre]] if options.automask else None,
            alpha=options.alpha, clip_percentile=options.percentile,
            counts=[wide_count(grid, t - centre, options, input_pixels)],
            automask_identity_limit=options.automask_identity_limit,
            automask_limit_where=None if limit_where is None else limit_where.get(t),
        )  # fmt: skip
        back.append(loss_b)
    return torch.stack(back).mean()


def distance_consistency(
    distances: Mapping[int, Tensor], poses: Poses, camera: Cameras, frames: Sequence[int],
    keep: Masks | None = None, defined: Masks | None = None, grids: Grids | None = None,
) -> Tensor:  # fmt: skip
    """^nL_dc, Eq. (12): sum over every pair i < j of ``frames``, both directions (a -> b), of
    mean_valid |D_{a->b} - D^_{a->b}| (fdn.geometry.warp.warp_distance's chain + fdn.objective.losses.distance_consistency).

    distances {frame: [B,1,H,W]}; uses poses[(b, a)] = T_b_a for both orders. ``keep[a]``
    removes target pixels; ``defined[b]`` (ground truth with holes) keeps only samples whose
    whole bilinear footprint in frame b is defined (a hole is 0, not a distance); ``grids``
    as photometric_forward's.
    """
    dc = []
    frames = list(frames)
    for x, i in enumerate(frames):
        for j in frames[x + 1 :]:
            for a, b in ((i, j), (j, i)):
                grid, valid, points = _grid(grids, a, b, distances[a], poses, camera)
                transformed = distance_in_source(points)
                if defined is None or b not in defined:
                    sampled = sample(distances[b], grid)
                else:
                    # sample the definition mask with the same grid: 1 only when all 4 neighbours are defined
                    both = sample(torch.cat([distances[b], defined[b].to(distances[b].dtype)], dim=1), grid)
                    sampled = both[:, :1]
                    valid = valid & (both[:, 1:] > 1.0 - 1e-4)
                valid = _keep(valid, keep, a)
                dc.append(losses.distance_consistency(sampled, transformed, valid))
    return torch.stack(dc).sum()


def smoothness(
    distances: Mapping[int, Tensor], images: Tensor, targets: Sequence[int], valid: Tensor,
    defined: Masks | None = None,
) -> Tensor:  # fmt: skip
    """^nL_s, Eq. (11): edge-aware smoothness of each target's map at its own resolution.

    distances {frame: [B,1,h,w]} (the maps as predicted, not upsampled); images
    [B,N,3,H,W] and valid [B,1,H,W] (the field of view) at the same or an integer multiple
    of the maps' size: they are area-averaged to it (a coarse pixel is in the field of
    view when most of its input pixels are). ``defined[f]`` (ground truth with holes)
    where frame f's distance is defined. Averaged over the targets.
    """
    sm = []
    for f in targets:
        d = distances[f]
        size = tuple(d.shape[-2:])
        img, vmask = images[:, f], valid
        if tuple(img.shape[-2:]) != size:
            img = F.interpolate(img, size=size, mode="area")
            vmask = F.interpolate(valid.float(), size=size, mode="area") > 0.5
        if defined is not None and f in defined:
            vmask = vmask & mask_at(defined[f], size)
        sm.append(losses.smoothness_loss(d, img, vmask))
    return torch.stack(sm).mean()


def images_at(images: Tensor, size: tuple[int, int]) -> Tensor:
    """[B,N,C,H,W] -> [B,N,C,h,w]: area-averaged (exact for the integer factors of the scales).

    Under the pixel convention (centres on integers, CONVENTIONS.md) a 2^s x 2^s box mean
    is the image of the camera resized by 2^-s (:func:`camera_at`).
    """
    b, n, c, h, w = images.shape
    if (h, w) == tuple(size):
        return images
    return F.interpolate(images.reshape(b * n, c, h, w), size=size, mode="area").reshape(b, n, c, *size)


def camera_at(camera: Cameras, size: tuple[int, int]) -> Cameras:
    """The camera (or each of B cameras) for the image resized to ``size`` = (h, w), cached."""
    if isinstance(camera, CameraModel):
        return camera.at_size(size[1], size[0])
    return [cam.at_size(size[1], size[0]) for cam in camera]


def mask_at(mask: Tensor, size: tuple[int, int]) -> Tensor:
    """[B,1,H,W] bool -> [B,1,h,w]: a coarse pixel is kept only when all its input pixels are."""
    if tuple(mask.shape[-2:]) == tuple(size):
        return mask
    return F.interpolate(mask.float(), size=size, mode="area") > 1.0 - 1e-6


def scale_terms(
    images: Tensor, distances: Mapping[int, Tensor], poses: Poses, camera: Cameras,
    options: ObjectiveOptions, output: str = "distance", keep: Masks | None = None,
    defined: Masks | None = None, valid: Tensor | None = None, frames: Sequence[int] | None = None,
    input_pixels: float = 1.0, limit_where: Masks | None = None,
) -> tuple[dict[str, Tensor], dict[str, Any]]:  # fmt: skip
    """The terms of L_n for one scale (see the module docstring). Returns (terms, forward info).

    images [B,N,3,H,W] and ``camera`` at the resolution where the terms are computed;
    distances {frame: [B,1,h,w]} at that resolution or coarser (upsampled bilinearly to
    it for the photometric and consistency terms; the smoothness uses them as they are);
    ``keep``, ``defined`` and ``valid`` (the field of view) at the images' resolution;
    ``frames`` the snippet frames the terms use (default all; the target N // 2 always);
    ``input_pixels`` input pixels per pixel of this resolution (:func:`wide_count`);
    ``limit_where`` where the automask's identity limit applies (:func:`objective`).
    """
    b, n, _, h, w = images.shape
    c = n // 2
    frames = list(range(n)) if frames is None else sorted(set(frames) | {c})
    sources = [s for s in frames if s != c]
    if valid is None:
        valid = pixel_valid(camera, b, images.device)
    full = upsample_distances(distances, (h, w), camera, output)
    grids: Grids = {}
    terms: dict[str, Tensor] = {}
    loss_f, info, warped = photometric_forward(images, full[c], poses, camera, c, sources, options, keep, grids,
                                               input_pixels, limit_where)  # fmt: skip
    terms["photometric_forward"] = loss_f
    info = {"error": info["error"], "mask": info["mask"], "automask": info["automask"], "warped": warped[0].detach()}
    if options.backward_sequence:
        terms["photometric_backward"] = photometric_backward(images, full, poses, camera, c, sources, options, keep,
                                                             grids, input_pixels, limit_where)  # fmt: skip
    if options.csdcl and options.gamma > 0:
        terms["distance_consistency"] = distance_consistency(full, poses, camera, frames, keep, defined, grids)
    if options.beta > 0:
        targets = [c] + (sources if options.backward_sequence else [])
        terms["smoothness"] = smoothness(distances, images, targets, valid, defined)
    return terms, info


def objective(
    images: Tensor, distances: Mapping[int, Mapping[int, Tensor]], poses: Poses, camera: Cameras,
    options: ObjectiveOptions, output: str = "distance", keep: Masks | None = None,
    defined: Masks | None = None, limit_where: Masks | None = None,
) -> ObjectiveResult:  # fmt: skip
    """Eq. (13): L = sum_n L_n / 2^(n-1) (averaged over the scales when options.mean_over_scales).

    images [B,N,3,H,W]; distances {scale: {frame: [B,1,H/2^s,W/2^s]}} with the centre frame
    at every scale, and every frame when the backward sequence or CSDCL is on; poses
    {(a, b): T_a_b [B,4,4]}; ``camera`` at the input size. Scale s is computed at its own
    resolution or at the input's (``options.scale_resolution``, module docstring). Two
    optional masks {frame: [B,1,H,W] bool}: ``keep`` removes target pixels from the
    photometric and consistency terms (the recorded moving objects under loss.motion_mask;
    otherwise training passes none), ``defined`` (never in training: the networks' maps are
    defined everywhere) says where a
    frame's distance is defined (ground truth: > 0) for CSDCL's source samples and the
    smoothness term. ``limit_where`` (the same form) says where the automask's identity limit
    applies (the trainer passes it for loss.automask_limit_oracle_m, pixels whose true distance is
    beyond that, and for loss.automask_limit_predicted_m, the network's own). At a coarser
    resolution a pixel is kept or defined (or limited) when all of its input pixels are.
    ``info`` of the result is the finest scale's.
    """
    b = images.shape[0]
    valid_input = pixel_valid(camera, b, images.device)
    per_scale: dict[int, dict[str, Tensor]] = {}
    info0: dict[str, Tensor] = {}
    for s in sorted(distances):
        maps = distances[s]
        at_s = options.at_scale(s)  # the identity limit may apply at the coarse scales only
        frames = at_s.frames_at(s, images.shape[1])
        size = tuple(next(iter(maps.values())).shape[-2:])
        if at_s.scale_resolution == "own" and size != tuple(images.shape[-2:]):
            cam_s = camera_at(camera, size)
            keep_s = None if keep is None else {f: mask_at(m, size) for f, m in keep.items()}
            defined_s = None if defined is None else {f: mask_at(m, size) for f, m in defined.items()}
            where_s = None if limit_where is None else {f: mask_at(m, size) for f, m in limit_where.items()}
            terms, info = scale_terms(images_at(images, size), maps, poses, cam_s, at_s, output, keep_s,
                                      defined_s, pixel_valid(cam_s, b, images.device), frames,
                                      images.shape[-1] / size[1], where_s)  # fmt: skip
        else:
            terms, info = scale_terms(images, maps, poses, camera, at_s, output, keep, defined, valid_input,
                                      frames, limit_where=limit_where)  # fmt: skip
        per_scale[s] = terms
        if not info0:
            info0 = info
    total, logs = losses.multiscale_total(per_scale, beta=options.beta, gamma=options.gamma,
                                          mean_over_scales=options.mean_over_scales)  # fmt: skip
    return ObjectiveResult(total=total, logs=dict(logs), terms=per_scale, info=info0)


def log_l1_to_ground_truth(distances: Mapping[int, Mapping[int, Tensor]], gt: Tensor, frames: Sequence[int],
                           size: tuple[int, int]) -> Tensor:  # fmt: skip
    """The gt_distance rung's loss (the supervised ceiling): mean |log D - log D_gt| over pixels with ground truth.

    distances {scale: {frame: [B, 1, h, w]}}, each upsampled bilinearly to ``size``;
    gt [B, N, 1, H, W] (0 = none). Averaged over frames and scales. UserError when the
    batch has no ground truth at all.
    """
    terms = []
    for s, maps in distances.items():
        for f in frames:
            d = maps[f]
            if tuple(d.shape[-2:]) != tuple(size):
                d = F.interpolate(d, size=size, mode="bilinear", align_corners=False)
            g = gt[:, f]
            valid = g > 0
            if valid.any():
                terms.append((d.clamp_min(1e-6).log() - g.clamp_min(1e-6).log()).abs()[valid].mean())
    if not terms:
        raise UserError("train.supervision = 'gt_distance': the batch has no ground-truth distance")
    return torch.stack(terms).mean()
