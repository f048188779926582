"""Why the method depends on the input resolution: the measurements behind loss.scale_resolution.

On the Abs Rel benchmark's training snippets (benchmarks/absrel.py, data "full"), with
their ground-truth distance and poses, at each network size (default 128x64, 256x128,
512x256), no training involved:

* ``flow``: the ground-truth optical flow between the target and its sources, in pixels
  of the network input, per distance band and per band of image rows, and how far the
  flow of a constant start (model.init_distance) lands from it. The photometric loss's
  gradient reaches about a pixel around the current match (bilinear sampler, 3x3 SSIM).
* ``landscape``: the forward photometric term (ego mask, automask, percentile clipping
  as in training) inside one band of rows when the distance there is the truth times k
  (the truth elsewhere), at the input resolution and, for the coarsest scale, at its own
  resolution (images area-averaged, camera resized) and upsampled to the input
  (monodepth2). A narrow valley with a flat floor outside it means: no gradient back to
  the truth from there.
* ``gradients``: a freshly initialised DistanceNet (the preset's init) and PoseNet on a
  batch: each (scale, term)'s share of the distance network's gradient norm, and the
  fraction of pixels whose distance gradient points toward the ground truth, per
  distance band, for both settings of loss.scale_resolution.

    python -m benchmarks.resolution [--sizes 128x64,256x128,512x256] [--snippets 12]
    python -m benchmarks.resolution --breakdown RUN [RUN ...]   # trained runs of benchmarks/work/runs
    python -m benchmarks.resolution --automask [--sizes 256x128] [--snippets 24]

Writes benchmarks/results/resolution.json (a clean commit; see benchmarks/common.py).
``--breakdown`` scores trained runs (benchmarks.absrel's run folders, each with its
config.toml) on the test split at 40 m per ground-truth distance band and per eighth of
the image rows, beside the per-pixel prior at the same size, into
resolution_breakdown.json: where a model's error lies.

``--automask`` (resolution_automask.json): what the static-pixel mask omega (Eq. 10)
keeps of each band of the static scene when the distance in the 20-40 m band is the
truth times k (the truth elsewhere, the true poses): a far surface estimated too near
is warped worse than not at all and removed, so it gets no gradient; with
loss.automask_identity_limit (fdn.objective.losses.automask) it is removed only where
the unwarped sources also fit it within the limit. Beside it, the quantiles of that
minimum identity error on the static bands, the moving objects (the renders' motion
masks) and the sky, which is what a limit must separate.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tomllib
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from benchmarks.common import RESULTS, commit, machine, write_json

__all__ = ["flow_bands", "landscape", "gradient_shares", "automask_keep", "main"]

DISTANCE_BANDS = ((0.0, 5.0), (5.0, 20.0), (20.0, 40.0))
#: Row bands as fractions of the height, bottom first: the nearest road is the bottom eighth.
ROW_BANDS = ((0.875, 1.0), (0.75, 0.875), (0.5, 0.75), (0.0, 0.5))
SCALES_K = (0.5, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0, 3.0)


def _band_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}"


def _snippets(dataset: str, width: int, height: int, count: int, overrides: Sequence[str] = (),
              load_moving: bool = False) -> tuple[Any, dict]:  # fmt: skip
    """(config, a collated batch of ``count`` evenly spaced training snippets with ground truth;
    with ``load_moving`` the frames' motion masks too)."""
    from fdn.config import load_config
    from fdn.data.snippets import SnippetDataset, collate_snippets
    from fdn.data.subsets import evenly_spaced

    cfg = load_config("cpu", [f"data.dataset={dataset}", f"data.width={width}", f"data.height={height}", *overrides])
    ds = SnippetDataset.from_config(cfg, split="train", augment=False, load_distance=True, load_pose=True,
                                    load_moving=load_moving)  # fmt: skip
    return cfg, collate_snippets([ds[i] for i in evenly_spaced(len(ds), count)])


def _target(batch: dict) -> tuple[int, list[int], dict]:
    """(the target frame c = N // 2, its sources, the true poses of every pair) of a snippet batch."""
    n = batch["images"].shape[1]
    c = n // 2
    return c, [s for s in range(n) if s != c], _true_poses(batch)


def _true_poses(batch: dict) -> dict:
    """Ground-truth relative poses of every pair, translations scaled to the vehicle's dx (as gt_pose trains)."""
    from fdn.objective.poses import scaled_ground_truth_poses

    return scaled_ground_truth_poses(batch["T_world_camera"], batch["dx"], batch["images"].shape[1] // 2)


def flow_bands(batch: dict, init_distance: float) -> dict[str, Any]:
    """Median ground-truth flow (px) target -> each source, and |flow(init) - flow(gt)|, per band."""
    from fdn.geometry.warp import backproject, project_points, transform_map

    images, camera = batch["images"], batch["camera"]
    b, n, _, h, w = images.shape
    c = n // 2
    gt = batch["distance"][:, c]  # [B,1,H,W]
    fov = camera.pixel_rays("cpu")[1][None, None].expand(b, 1, h, w)
    grid = torch.stack(torch.meshgrid(torch.arange(w, dtype=torch.float32), torch.arange(h, dtype=torch.float32),
                                      indexing="xy"), -1)  # fmt: skip
    rows = torch.arange(h, dtype=torch.float32).view(1, 1, h, 1).expand(b, 1, h, w)
    flows, errors, masks = [], [], []
    for s in range(n):
        if s == c:
            continue
        T = batch["T_gt"][:, s, c]

        def flow(distance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            uv, valid = project_points(transform_map(T, backproject(distance, camera)), camera)
            return (uv - grid).norm(dim=-1)[:, None], valid

        f_gt, valid = flow(gt.clamp_min(0.1))
        f_init, _ = flow(torch.full_like(gt, init_distance))
        flows.append(f_gt), errors.append((f_init - f_gt).abs()), masks.append(valid & fov & (gt > 0))
    flow_all, err_all, mask_all = torch.cat(flows), torch.cat(errors), torch.cat(masks)
    gt_all, rows_all = gt.repeat(n - 1, 1, 1, 1), rows.repeat(n - 1, 1, 1, 1)

    def summary(m: torch.Tensor) -> dict[str, float] | None:
        if not bool(m.any()):
            return None
        return {"flow_px_median": float(flow_all[m].median()), "flow_px_p90": float(torch.quantile(flow_all[m], 0.9)),
                "init_error_px_median": float(err_all[m].median()), "pixels": int(m.sum())}  # fmt: skip

    out: dict[str, Any] = {"distance_bands": {}, "row_bands": {}}
    for lo, hi in DISTANCE_BANDS:
        out["distance_bands"][_band_name(lo, hi)] = summary(mask_all & (gt_all >= lo) & (gt_all < hi))
    for lo, hi in ROW_BANDS:
        out["row_bands"][_band_name(lo, hi)] = summary(mask_all & (rows_all >= lo * h) & (rows_all < hi * h))
    return out


def landscape(batch: dict, cfg: Any, coarsest: int = 3) -> dict[str, Any]:
    """Forward photometric term per row band with the distance there = truth x k (see the module docstring).

    Returns {row band: {"input": [...], "coarse_own": [...], "coarse_upsampled": [...]}}, one value per
    k of SCALES_K: the term's per-pixel error (counted pixels; 0 elsewhere) averaged over the band's
    field of view, at the input resolution, and for scale ``coarsest`` at its own resolution and
    upsampled to the input.
    """
    from fdn.geometry.warp import inverse_warp
    from fdn.objective import losses, objective

    images, camera = batch["images"], batch["camera"]
    h, w = images.shape[-2:]
    c, sources, poses = _target(batch)
    truth = batch["distance"][:, c]
    truth = torch.where(truth > 0, truth, torch.full_like(truth, cfg.model.max_distance))  # sky: far
    size = (h // 2**coarsest, w // 2**coarsest)
    coarse_images, coarse_camera = objective.images_at(images, size), objective.camera_at(camera, size)

    def term(imgs: torch.Tensor, cam: Any, distance: torch.Tensor, band: torch.Tensor) -> float:
        warped, valids = zip(*(inverse_warp(imgs[:, s], distance, poses[(s, c)], cam) for s in sources))
        _, info = losses.reprojection_loss(imgs[:, c], list(warped), list(valids),
                                           sources=[imgs[:, s] for s in sources], alpha=cfg.loss.alpha,
                                           clip_percentile=cfg.loss.percentile)  # fmt: skip
        fov = (cam.pixel_rays("cpu")[1][None, None].float() * band).expand_as(info["error"])
        counted = torch.where(info["mask"] > 0, info["error"], torch.zeros_like(info["error"]))
        return float((counted * fov).sum() / fov.sum().clamp_min(1.0))

    out: dict[str, Any] = {"k": list(SCALES_K), "coarse_scale": coarsest, "row_bands": {}}
    for lo, hi in ROW_BANDS:
        band = torch.zeros(1, 1, h, w)
        band[..., int(lo * h) : int(hi * h), :] = 1.0
        coarse_band = F.interpolate(band, size=size, mode="area")
        values: dict[str, list[float]] = {"input": [], "coarse_own": [], "coarse_upsampled": []}
        for k in SCALES_K:
            distance = truth * (1.0 + (k - 1.0) * band)
            coarse = F.interpolate(distance, size=size, mode="area")
            values["input"].append(term(images, camera, distance, band))
            values["coarse_own"].append(term(coarse_images, coarse_camera, coarse, coarse_band))
            upsampled = F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)
            values["coarse_upsampled"].append(term(images, camera, upsampled, band))
        out["row_bands"][_band_name(lo, hi)] = values
    return out


def gradient_shares(batch: dict, cfg: Any, scale_resolution: str, seed: int = 0) -> dict[str, Any]:
    """Each (scale, term)'s share of DistanceNet's gradient norm at initialisation, and how often the
    distance gradient points toward the truth (per distance band), PoseNet's poses."""
    from fdn.checkpoint import build_networks
    from fdn.objective.poses import metric_snippet_poses
    from fdn.nn.networks import pose_pairs, travel_direction
    from fdn.objective import objective

    torch.manual_seed(seed)
    distance_net, pose_net = build_networks(cfg)
    if cfg.model.pose_init == "travel":
        pose_net.set_initial_translation(-travel_direction(batch["camera"].T_vehicle_camera))
    images, camera, dx = batch["images"], batch["camera"], batch["dx"]
    b, n, _, h, w = images.shape
    c = n // 2
    sources = [s for s in range(n) if s != c]
    out = distance_net(images.reshape(b * n, 3, h, w))
    maps = {s: {f: d.reshape(b, n, 1, *d.shape[-2:])[:, f] for f in range(n)} for s, d in out.items()}
    order = cfg.model.pose_order
    euler, trans = pose_net(*pose_pairs(images, c, sources, order))
    poses = metric_snippet_poses(euler.reshape(b, len(sources), 3), trans.reshape(b, len(sources), 3), dx, c, sources,
                                 order)  # fmt: skip
    options = dataclasses.replace(objective.ObjectiveOptions.from_config(cfg.loss), scale_resolution=scale_resolution)
    result = objective.objective(images, maps, poses, camera, options)
    weights = {"photometric_forward": 1.0, "photometric_backward": 1.0,
               "distance_consistency": cfg.loss.gamma, "smoothness": cfg.loss.beta}  # fmt: skip
    params = list(distance_net.parameters())
    truth = batch["distance"][:, c]
    rows: dict[str, Any] = {}
    for s, terms in result.terms.items():
        for name, value in terms.items():
            weighted = weights[name] * value / 2**s / len(result.terms)
            grads = torch.autograd.grad(weighted, params + [out[s]], retain_graph=True, allow_unused=True)
            norm = math.sqrt(sum(float(g.square().sum()) for g in grads[:-1] if g is not None))
            g_map = grads[-1].reshape(b, n, 1, *out[s].shape[-2:])[:, c]
            d_map = out[s].detach().reshape(b, n, 1, *out[s].shape[-2:])[:, c]
            t_map = F.interpolate(truth, size=d_map.shape[-2:], mode="nearest")
            moves = (t_map > 0) & (g_map != 0)  # pixels this term pushes (the centre frame's map)
            toward = torch.sign(-g_map) == torch.sign(t_map - d_map)
            bands = {}
            for lo, hi in DISTANCE_BANDS:
                m = moves & (t_map >= lo) & (t_map < hi)
                bands[_band_name(lo, hi)] = float(toward[m].float().mean()) if bool(m.any()) else None
            rows[f"scale{s}/{name}"] = {"value": float(value.detach()), "grad_norm": norm, "toward_truth": bands}
    total = sum(r["grad_norm"] for r in rows.values()) or 1.0
    for r in rows.values():
        r["grad_share"] = r["grad_norm"] / total
    return rows


def truth_or_prediction(net: torch.nn.Module, batch: dict, cfg: Any) -> dict[str, Any]:
    """Per distance band of the target: is the forward photometric term lower at the model's
    prediction or with the truth put in that band (the prediction elsewhere)? True poses.

    An objective biased against the truth would score the prediction lower; a lower score at
    the truth means the network did not get there (a signal or optimisation limit). Returns
    {band: {"pred_over_gt_median", "at_prediction", "at_truth", "counted_at_prediction",
    "counted_at_truth"}}: the error averaged over the band's pixels with a valid warp, and the
    fraction of the band the loss counts (ego mask and automask).
    """
    from fdn.geometry.warp import inverse_warp
    from fdn.objective import losses

    images, camera = batch["images"], batch["camera"]
    c, sources, poses = _target(batch)
    with torch.no_grad():
        pred = net(images[:, c])[0]
    gt = batch["distance"][:, c]
    fov = camera.pixel_rays("cpu")[1][None, None]

    def term(distance: torch.Tensor, band: torch.Tensor) -> tuple[float, float]:
        warped, valids = zip(*(inverse_warp(images[:, s], distance, poses[(s, c)], camera) for s in sources))
        _, info = losses.reprojection_loss(images[:, c], list(warped), list(valids),
                                           sources=[images[:, s] for s in sources], alpha=cfg.loss.alpha,
                                           clip_percentile=cfg.loss.percentile)  # fmt: skip
        warpable = band & losses.is_valid_error(info["error"])
        return float(info["error"][warpable].mean()), float((info["mask"] > 0)[band].float().mean())

    out: dict[str, Any] = {}
    for lo, hi in ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 40.0)):
        band = fov & (gt > 0) & (gt >= lo) & (gt < hi)
        if not bool(band.any()):
            continue
        at_pred, counted_pred = term(pred, band)
        at_truth, counted_truth = term(torch.where(band, gt, pred), band)
        out[_band_name(lo, hi)] = {"pred_over_gt_median": float((pred[band] / gt[band]).median()),
                                   "at_prediction": at_pred, "at_truth": at_truth,
                                   "counted_at_prediction": counted_pred, "counted_at_truth": counted_truth}  # fmt: skip
    return out


def breakdown(runs: Sequence[str], row_bands: int = 8, snippets: int = 24) -> dict[str, Any]:
    """{run: {"network_size", "steps", "model": breakdown, "prior": breakdown, "truth_or_prediction"}}:
    the breakdowns on the test split (40 m), :func:`truth_or_prediction` on ``snippets``
    training snippets."""
    from benchmarks.absrel import WORK, render
    from fdn.checkpoint import load_checkpoint, load_distance_net
    from fdn.config import load_config
    from fdn.evaluation.baselines import fit_baselines
    from fdn.evaluation.validation import HeldOutFrames

    dataset = render("full")
    out: dict[str, Any] = {}
    for name in runs:
        folder = WORK / "runs" / name
        checkpoint = folder / "checkpoints" / "last.pt"
        cfg = load_config(str(folder / "config.toml"), [f"data.dataset={dataset}"])
        frames = HeldOutFrames(cfg, dataset, split="test")
        net, _, _ = load_distance_net(checkpoint)
        raw = tomllib.loads((folder / "config.toml").read_text()).get("loss", {})
        # a run from before loss.scale_resolution existed upsampled every scale to the input
        out[name] = {"network_size": [cfg.data.width, cfg.data.height],
                     "scale_resolution": raw.get("scale_resolution", "input (before the option)"), "steps": int(load_checkpoint(checkpoint)["step"]),
                     "model": frames.breakdown(net, row_bands=row_bands),
                     "prior": frames.breakdown(fit_baselines(cfg, dataset).net("prior"), row_bands=row_bands)}  # fmt: skip
        _, batch = _snippets(str(dataset), cfg.data.width, cfg.data.height, snippets)
        out[name]["truth_or_prediction"] = truth_or_prediction(net, batch, cfg)
        rows = out[name]["model"]["by_rows"]
        print(f"{name}: Abs Rel per eighth of the rows, top to bottom: "
              + " ".join(f"{r['abs_rel']:.3f}" for r in rows), flush=True)  # fmt: skip
    return out


#: Static bands of the automask measurement (metres) and the multiples k of the truth in the far one.
AUTOMASK_BANDS = ((0.0, 2.0), (2.0, 5.0), (5.0, 20.0), (20.0, 40.0))  # 0-2 m: the nearest road
AUTOMASK_K = (1.0, 0.8, 0.6, 0.4, 0.3, 0.2)
AUTOMASK_LIMITS = (0.0, 0.01, 0.02, 0.05, 0.1)
IDENTITY_QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)


def automask_keep(batch: dict, cfg: Any) -> dict[str, Any]:
    """omega's keep fraction per static band with the far band's distance = truth x k (module docstring).

    ``batch``: training snippets with distance, poses and motion masks. Returns {"k", "limits",
    "keep": {limit: {band: [fraction per k, None where the band has no pixels]}},
    "keep_at_start": {limit: {band: fraction}} (every pixel at the constant start,
    model.init_distance, as training begins), "identity_error": {region: {"quantiles", "values", "pixels"}}}.
    """
    from fdn.geometry.warp import inverse_warp
    from fdn.objective import losses

    images, camera = batch["images"], batch["camera"]
    b, _, _, h, w = images.shape
    c, sources, poses = _target(batch)
    truth = batch["distance"][:, c]
    sky = truth <= 0
    truth = torch.where(sky, torch.full_like(truth, cfg.model.max_distance), truth)
    fov = camera.pixel_rays("cpu")[1][None, None].expand(b, 1, h, w)
    moving = batch["moving"][:, c].bool()
    static = fov & ~sky & ~moving
    far_lo, far_hi = AUTOMASK_BANDS[-1]
    in_far = (truth >= far_lo) & (truth < far_hi)
    identity = [losses.photometric_error(images[:, c], images[:, s], cfg.loss.alpha) for s in sources]
    minimum_identity = torch.cat(identity, 1).min(1, keepdim=True).values

    def kept(distance: torch.Tensor) -> dict[str, dict[str, float | None]]:
        warped, valids = zip(*(inverse_warp(images[:, s], distance, poses[(s, c)], camera) for s in sources))
        errors = [losses.photometric_error(images[:, c], wi, cfg.loss.alpha, v) for wi, v in zip(warped, valids)]
        out: dict[str, dict[str, float | None]] = {}
        for limit in AUTOMASK_LIMITS:
            omega = losses.automask(errors, identity, identity_limit=limit) > 0
            out[f"{limit:g}"] = {}
            for lo, hi in AUTOMASK_BANDS:
                band = static & (truth >= lo) & (truth < hi)
                fraction = float(omega[band].float().mean()) if bool(band.any()) else None
                out[f"{limit:g}"][_band_name(lo, hi)] = fraction
        return out

    by_k = [kept(torch.where(in_far, truth * k, truth)) for k in AUTOMASK_K]
    keep = {limit: {band: [row[limit][band] for row in by_k] for band in by_k[0][limit]} for limit in by_k[0]}
    # the constant start: model.init_distance, or with 0 the zero-bias heads' sigmoid 0.5 (mid-range, linear map)
    m = cfg.model
    start = m.init_distance if m.init_distance > 0 else 0.5 * (m.min_distance + m.max_distance)
    at_start = kept(torch.full_like(truth, float(start)))
    regions = {**{f"static {_band_name(lo, hi)} m": static & (truth >= lo) & (truth < hi) for lo, hi in AUTOMASK_BANDS},
               "moving objects": fov & moving, "sky": fov & sky}  # fmt: skip
    q = torch.tensor(IDENTITY_QUANTILES, dtype=minimum_identity.dtype)
    quantiles = {name: {"quantiles": list(IDENTITY_QUANTILES), "pixels": int(m.sum()),
                        "values": torch.quantile(minimum_identity[m], q).tolist() if bool(m.any()) else None}
                 for name, m in regions.items()}  # fmt: skip
    return {"k": list(AUTOMASK_K), "k_band": _band_name(far_lo, far_hi), "limits": list(AUTOMASK_LIMITS),
            "keep": keep, "keep_at_start": at_start, "start_distance": float(start),
            "identity_error": quantiles}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.resolution", description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="128x64,256x128,512x256", help="network sizes WxH, comma-separated")
    parser.add_argument("--snippets", type=int, default=12, help="training snippets per measurement")
    parser.add_argument("--gradient-snippets", type=int, default=4, help="snippets of the gradient measurement")
    parser.add_argument("--automask", action="store_true",
                        help="what the static-pixel mask keeps of a far band estimated too near "
                             "(resolution_automask.json)")
    parser.add_argument("--breakdown", nargs="+", metavar="RUN", default=[],
                        help="score these trained runs (benchmarks/work/runs/RUN) per distance band and row band")
    args = parser.parse_args(argv)
    from benchmarks.absrel import render

    if args.breakdown:
        record = {"commit": commit(), "machine": machine(), "split": "test", "cap": 40.0,
                  "runs": breakdown(args.breakdown)}  # fmt: skip
        write_json(RESULTS / "resolution_breakdown.json", record)
        return 0

    torch.set_num_threads(max(1, torch.get_num_threads()))
    dataset = render("full")
    if args.automask:
        return automask_command(str(dataset), args.sizes.split(",")[0], args.snippets)
    record: dict[str, Any] = {"commit": commit(), "machine": machine(), "data": "absrel full (train split)",
                              "snippets": args.snippets, "sizes": {}}  # fmt: skip
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.lower().split("x"))
        cfg, batch = _snippets(str(dataset), width, height, args.snippets)
        entry: dict[str, Any] = {"flow": flow_bands(batch, cfg.model.init_distance or 50.0)}
        entry["landscape"] = landscape(batch, cfg)
        if width * height <= 256 * 128:  # the gradient pass keeps every scale's graph: memory
            _, small = _snippets(str(dataset), width, height, args.gradient_snippets)
            entry["gradients"] = {mode: gradient_shares(small, cfg, mode) for mode in ("input", "own")}
        record["sizes"][size] = entry
        flow = entry["flow"]["row_bands"][_band_name(*ROW_BANDS[0])]
        print(f"{size}: bottom rows' flow {flow['flow_px_median']:.1f} px (p90 {flow['flow_px_p90']:.1f}), "
              f"a constant start misses it by {flow['init_error_px_median']:.1f} px", flush=True)
        write_json(RESULTS / "resolution.json", record)
    return 0


def automask_command(dataset: str, size: str, snippets: int) -> int:
    """``--automask``: :func:`automask_keep` on ``snippets`` training snippets at ``size``; prints and records it."""
    width, height = (int(v) for v in size.lower().split("x"))
    cfg, batch = _snippets(dataset, width, height, snippets, load_moving=True)
    result = automask_keep(batch, cfg)
    for limit, bands in result["keep"].items():
        for band, values in bands.items():
            print(f"limit {limit}: static {band} m kept at k = " +
                  ", ".join(f"{k:g}: {v:.2f}" for k, v in zip(result["k"], values)))  # fmt: skip
    for limit, bands in result["keep_at_start"].items():
        print(f"limit {limit}, every pixel at the {result['start_distance']:g} m start: kept " +
              ", ".join(f"static {band} m {v:.2f}" for band, v in bands.items() if v is not None))  # fmt: skip
    for region, entry in result["identity_error"].items():
        print(f"identity error, {region}: " + ("none" if entry["values"] is None else
              ", ".join(f"q{q:g} {v:.4f}" for q, v in zip(entry["quantiles"], entry["values"]))))  # fmt: skip
    record = {"commit": commit(), "machine": machine(), "data": "absrel full (train split)", "size": size,
              "snippets": snippets, **result}  # fmt: skip
    print(f"wrote {write_json(RESULTS / 'resolution_automask.json', record)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
