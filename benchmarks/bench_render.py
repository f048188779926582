"""Renderer benchmark (CPU unless a CUDA Mitsuba variant is usable).

Run: .venv/bin/python -m benchmarks.bench_render [--quick] [--out PATH]

On the city preset (seed 3, t = 1 s) at 640x483 and 1280x966:
  * distance pass (pixel-centre rays, ray_intersect + shape ids + numpy):
    frames/s and rays/s, against raw ``scene.ray_intersect`` throughput on
    the same rays (the upper limit);
  * colour (path shading, max_depth 3, denoised) at 16 and 64 spp: frames/s,
    camera paths/s (one repeat; at 1280x966 measured on the central quarter
    band of rows and extrapolated to the full frame, said so in the JSON);
  * noise floor of the default shading: two renders with different sampler
    seeds -> mean abs difference and PSNR (8-bit sRGB images), with and
    without the denoiser;
  * peak resident memory (getrusage ru_maxrss);
  * ``stock_path``: our fisheye path shading against Mitsuba's stock ``path``
    integrator (the limit) on the same scene, emitter, integrator settings
    (max_depth, rr_depth), spp and pixel count, the stock one rendered by
    ``mi.render`` through a built-in perspective sensor at the camera's pose
    (STOCK_FOV_DEG across the width; the fisheye cannot be a stock sensor):
    at 640x483 / 16 spp and at the dataset settings (320x240 / 8 spp), timed
    alternately in rounds (medians of >= 3 after a warm-up), wall and process
    CPU; the ratio ours / stock of the shading alone, the denoiser timed on its
    own, and the share of primary rays that hit geometry in each view (the two
    views see different amounts of sky, which costs nothing to shade);
  * ``datasets``: frames/s of ``render_sequence`` (rendering and writing the
    files, as ``fdn dataset`` does) at the settings of synth/configs/demo.toml
    and of benchmarks/absrel.py's "full" dataset, one scene per category, after
    a warm-up sequence (JIT compilation excluded): the cost of a frame and of a
    sequence's set-up, and frames/s over a sequence of the config's length.
Writes benchmarks/results/render.json atomically: {"commit", "machine", "results"}.
Timings are medians over repeats after one warm-up render (JIT compilation).
"""

from __future__ import annotations

import argparse
import itertools
import os
import resource
import time
from typing import Any

import numpy as np

from benchmarks.common import ROOT, RESULTS, commit, machine, time_alternating, time_repeats, write_json

OUT = RESULTS / "render.json"
#: Horizontal field of view of the stock perspective sensor (degrees): as wide as a
#: perspective projection usefully goes; the fisheye sees ~190 degrees.
STOCK_FOV_DEG = 120.0


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def _perspective_sensor(mi: Any, renderer: Any, time_s: float, spp: int) -> Any:
    """Mitsuba's stock perspective sensor at the renderer's camera pose and pixel count (box filter)."""
    T = renderer.T_world_camera(time_s).copy()
    T[:3, 3] -= renderer.origin  # the scene handed to Mitsuba is shifted by the renderer's origin
    # OpenCV camera axes (x right, y down, z forward) -> Mitsuba's sensor axes (x left, y up, z forward)
    to_world = T @ np.diag([-1.0, -1.0, 1.0, 1.0])
    return mi.load_dict({
        "type": "perspective", "fov": STOCK_FOV_DEG, "fov_axis": "x",
        "to_world": mi.ScalarTransform4f(to_world.tolist()),
        "film": {"type": "hdrfilm", "width": renderer.width, "height": renderer.height, "pixel_format": "rgb",
                 "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": spp},
    })  # fmt: skip


def _sensor_hit_fraction(mi: Any, scene: Any, sensor: Any, width: int, height: int) -> float:
    """Share of the sensor's pixel-centre rays that hit geometry."""
    import drjit as dr

    idx = dr.arange(mi.UInt32, width * height)
    pos = mi.Vector2f(mi.Float(idx % width) + 0.5, mi.Float(idx // width) + 0.5) / mi.ScalarVector2f(width, height)
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    return float(np.mean(np.array(scene.ray_intersect(ray).is_valid())))


def bench_stock_path(world: Any, cam: Any, spp: int, time_s: float, repeats: int) -> dict[str, Any]:
    """Our fisheye path shading vs Mitsuba's stock path integrator, same scene and sample budget.

    ours: ``Renderer._path_radiance`` without the denoiser (sub-pixel rays from the
    fisheye model, the scene's ``path`` integrator, the albedo and coverage the
    denoiser needs, accumulation into numpy); stock: ``mi.render`` of the same
    scene object (so the same emitter and integrator) through a perspective sensor
    with the same W x H and spp, evaluated. The frame (distance pass + shading +
    denoiser + tone mapping, as a dataset renders it) and the denoiser alone are
    timed in the same rounds.
    """
    import drjit as dr

    from synth.render import Renderer, denoise_demodulated, select_variant

    mi = select_variant()
    r = Renderer(world, cam, shading="path", spp=spp)
    r.set_time(time_s)
    sensor = _perspective_sensor(mi, r, time_s, spp)
    origin, dirs, valid = r.world_rays(time_s)
    hit_t, hit_idx, _, _ = r._trace_geometry(origin, dirs, want_albedo=False)
    distance, surface = hit_t.reshape(r.height, r.width), hit_idx.reshape(r.height, r.width)
    calls = {"ours": 0, "stock": 0, "frame": 0}

    def ours() -> None:
        calls["ours"] += 1
        r.denoise = False
        try:
            r._path_radiance(time_s, 1000 + calls["ours"], origin, distance, surface)
        finally:
            r.denoise = True

    def stock() -> None:
        calls["stock"] += 1
        image = mi.render(r.scene, sensor=sensor, spp=spp, seed=calls["stock"])
        dr.eval(image)
        dr.sync_thread()

    def frame() -> None:
        calls["frame"] += 1
        r.frame(time_s, 2000 + calls["frame"])

    def denoiser() -> None:
        denoise_demodulated(r.last_raw_radiance, r.last_albedo, r.last_coverage, distance, surface)

    timed = time_alternating({"ours": ours, "stock": stock, "frame": frame, "denoiser": denoiser}, max(3, repeats))
    paths = r.width * r.height * spp
    out: dict[str, Any] = {
        "image": f"{r.width}x{r.height}", "spp": spp, "max_depth": r.max_depth, "paths": paths,
        "stock_sensor": f"perspective, {STOCK_FOV_DEG:g} deg across the width, box filter, same pose",
        "primary_hit_fraction": {"ours_fisheye": float(np.mean(distance[valid] > 0)),
                                 "stock_perspective": _sensor_hit_fraction(mi, r.scene, sensor, r.width, r.height)},
    }  # fmt: skip
    for name, rec in timed.items():
        out[name] = {**rec, "paths_per_s": paths / rec["median_s"]} if name in ("ours", "stock") else rec
    out["frame"]["frames_per_s"] = 1.0 / timed["frame"]["median_s"]
    out["ratio_ours_over_stock"] = timed["ours"]["median_s"] / timed["stock"]["median_s"]
    out["ratio_ours_over_stock_cpu"] = timed["ours"]["median_cpu_s"] / timed["stock"]["median_cpu_s"]
    out["target_ratio"] = 1.5
    return out


def _dataset_settings() -> dict[str, dict[str, Any]]:
    """The render settings of the demo dataset and of absrel's "full" dataset (one scene per category)."""
    import tomllib

    from benchmarks.absrel import DATASETS
    from synth.dataset import DATASET_SCHEMA
    from synth.sequence import parse_size

    configs = {"demo": tomllib.loads((ROOT / "synth" / "configs" / "demo.toml").read_text(encoding="utf-8")),
               "absrel_full": tomllib.loads(DATASETS["full"])}  # fmt: skip
    out = {}
    for name, cfg in configs.items():
        width, height = parse_size(cfg["size"])
        out[name] = {
            "size": [width, height], "spp": cfg.get("spp"), "shading": cfg.get("shading", "path"),
            "frames": int(cfg.get("frames", DATASET_SCHEMA["frames"].default)),
            "fps": float(cfg.get("fps", DATASET_SCHEMA["fps"].default)),
            "max_depth": cfg.get("max_depth", DATASET_SCHEMA["max_depth"].default),
            "denoise": cfg.get("denoise", DATASET_SCHEMA["denoise"].default),
            # one scene per category, the first seed of the config's train split
            "scenes": [(preset, seeds[0]) for preset, seeds in sorted(cfg["splits"]["train"].items())],
        }  # fmt: skip
    return out


def bench_datasets(frames: int, quick: bool) -> dict[str, Any]:
    """frames/s of render_sequence (rendering + writing the files) at the dataset configs' settings.

    Per scene two fresh sequences, of 1 and of ``frames`` frames, through the same
    code as ``fdn dataset``: their difference gives the cost of a frame, the rest
    is the per-sequence set-up (world build, scene.ply, renderer and exposure
    calibration). From the two, frames/s for a sequence of the config's length.
    One warm-up sequence first: the first render of a process compiles kernels.
    """
    import tempfile

    from synth.sequence import render_sequence

    if frames < 2:
        raise ValueError(f"bench_datasets: frames must be >= 2, got {frames}")
    out: dict[str, Any] = {}
    for name, st in _dataset_settings().items():
        size = (160, 120) if quick else tuple(st["size"])
        kwargs = dict(size=size, fps=st["fps"], spp=st["spp"], shading=st["shading"], max_depth=st["max_depth"],
                      denoise=st["denoise"], progress=False)  # fmt: skip
        per_scene = {}
        with tempfile.TemporaryDirectory(prefix="bench_render_") as tmp:

            def sequence(tag: str, preset: str, seed: int, n: int) -> tuple[float, float]:
                t0, c0 = time.perf_counter(), time.process_time()
                render_sequence(os.path.join(tmp, f"{tag}_{preset}_{seed}"), preset, seed, frames=n, **kwargs)
                return time.perf_counter() - t0, time.process_time() - c0

            sequence("warmup", *st["scenes"][0], 1)
            for preset, seed in st["scenes"]:
                one, one_cpu = sequence("one", preset, seed, 1)
                many, many_cpu = sequence("many", preset, seed, frames)
                frame_s = max(many - one, 0.0) / (frames - 1)
                setup_s = max(one - frame_s, 0.0)
                per_scene[f"{preset}_{seed}"] = {
                    "sequence_1_frame_s": one, "sequence_1_frame_cpu_s": one_cpu,
                    f"sequence_{frames}_frames_s": many, f"sequence_{frames}_frames_cpu_s": many_cpu,
                    "frame_s": frame_s, "frame_cpu_s": max(many_cpu - one_cpu, 0.0) / (frames - 1), "setup_s": setup_s,
                }  # fmt: skip
        frame_s = float(np.mean([v["frame_s"] for v in per_scene.values()]))
        setup_s = float(np.mean([v["setup_s"] for v in per_scene.values()]))
        n = st["frames"]
        out[name] = {
            **{k: v for k, v in st.items() if k != "scenes"}, "size": list(size),
            "what": "render_sequence (as fdn dataset: world, scene.ply, renderer, frames, files) of 1 and of "
                    f"{frames} frames per scene; frame_s from their difference, setup_s the rest",
            "scenes": per_scene, "frame_s": frame_s, "setup_s": setup_s,
            "frames_per_s": 1.0 / frame_s if frame_s > 0 else None,
            f"frames_per_s_sequence_of_{n}": n / (setup_s + n * frame_s),
        }  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_render", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes only (smoke run)")
    p.add_argument("--out", default=str(OUT))
    p.add_argument("--repeats", type=int, default=3, help="rounds of the stock comparison (median; at least 3)")
    args = p.parse_args(argv)

    import drjit as dr

    from fdn.geometry.camera import FisheyeCamera
    from synth.render import DEFAULT_SPP, Renderer, select_variant
    from synth.scene import build_world
    from synth.sequence import default_calibration_path

    mi = select_variant()
    t_start = time.perf_counter()
    machine_info = {**machine(), "mitsuba_variant": mi.variant(), "load_average_at_start": list(os.getloadavg())}
    world = build_world("city", 3)
    base = FisheyeCamera.from_woodscape(default_calibration_path())
    sizes = [(160, 120), (320, 240)] if args.quick else [(640, 483), (1280, 966)]
    time_s = 1.0
    results: dict[str, Any] = {"scene": {"preset": "city", "seed": 3, "time_s": time_s, "triangles": world.triangle_count}}
    for k, (w, h) in enumerate(sizes):
        big = k == 1
        cam = base.resized(w, h)
        key = f"{w}x{h}"
        res: dict[str, Any] = {}
        n = w * h
        # -- distance pass
        r = Renderer(world, cam, shading="albedo")
        origin, dirs, _ = r.world_rays(time_s)
        # one warm-up call (JIT compilation) before every timed series
        t = time_repeats(lambda: r._trace_geometry(origin, dirs, want_albedo=False), 2 if big else 5)
        med = t["median_s"]
        res["distance_pass"] = {"seconds": med, "frames_per_s": 1 / med, "rays_per_s": n / med, "times": t["times"]}
        # raw ray_intersect on the same rays (no id lookup, no numpy round trip)
        ray = r._make_ray(origin, dirs.reshape(-1, 3))

        def raw() -> None:
            si = r.scene.ray_intersect(ray)
            dr.eval(si.t)
            dr.sync_thread()

        t = time_repeats(raw, 3 if big else 10)
        med = t["median_s"]
        res["raw_ray_intersect"] = {"seconds": med, "rays_per_s": n / med, "times": t["times"]}
        # albedo frame (complete frame() call): warm-up on frame 0, then frames 0, 1, ...
        frame_index = itertools.chain([0], itertools.count())
        med = time_repeats(lambda: r.frame(time_s, next(frame_index)), 2 if big else 3)["median_s"]
        res["albedo_frame"] = {"seconds": med, "frames_per_s": 1 / med}
        del r
        # -- colour (at the big size on the central quarter band of rows, to keep the
        # benchmark within minutes on 2 cores: paths/s measured there, frames/s extrapolated)
        colour_cam = cam.cropped(0, (h - h // 4) // 2, w, h // 4) if big else cam
        n_colour = colour_cam.width * colour_cam.height
        for spp in (16, 64):
            rp = Renderer(world, colour_cam, shading="path", spp=spp)
            if spp == 16:
                rp.frame(time_s, 100)  # warm-up (JIT compilation of the path tracer)
            reps = 1 if (big or spp == 64) else 2
            frames_out: list[dict] = []
            raws: list[np.ndarray] = []

            def render(rp: Renderer = rp) -> None:  # bind this spp's renderer now
                # frame index = sampler seed: 0, 1, ... in call order
                frames_out.append(rp.frame(time_s, len(frames_out)))
                raws.append(rp.last_raw_radiance)

            t = time_repeats(render, reps, warmup=0)
            med, times = t["median_s"], t["times"]
            paths_per_s = n_colour * spp / med
            entry = {"spp": spp, "seconds": med * n / n_colour, "frames_per_s": paths_per_s / (n * spp), "paths_per_s": paths_per_s, "times": times}
            if big:
                entry["measured_on"] = f"{colour_cam.width}x{colour_cam.height} central band; seconds / frames_per_s extrapolated to {w}x{h}"
            if spp == DEFAULT_SPP and not big:
                # noise floor: one more render with another seed when needed
                while len(frames_out) < 2:
                    render()
                a, b = frames_out[0]["rgb8"], frames_out[1]["rgb8"]
                from synth.render import srgb_encode, tonemap

                ra = np.round(srgb_encode(tonemap(raws[0] * rp._exposure)) * 255)
                rb = np.round(srgb_encode(tonemap(raws[1] * rp._exposure)) * 255)
                entry["noise_floor"] = {
                    "what": "two renders, sampler seeds differ (frame index 0 vs 1), 8-bit sRGB",
                    "denoised_mean_abs_diff": float(np.mean(np.abs(a.astype(float) - b.astype(float))) / 255),
                    "denoised_psnr_db": _psnr(a, b),
                    "raw_mean_abs_diff": float(np.mean(np.abs(ra - rb)) / 255),
                    "raw_psnr_db": _psnr(ra, rb),
                }
            res[f"path_{spp}spp"] = entry
            del rp
            print(f"{key} path {spp} spp: {entry['seconds']:.1f} s/frame", flush=True)
        results[key] = res
        print(f"{key}: distance {res['distance_pass']['rays_per_s'] / 1e6:.2f} Mrays/s, raw {res['raw_ray_intersect']['rays_per_s'] / 1e6:.2f} Mrays/s", flush=True)
    # -- the stock path integrator on the same scene: at the 640x483 / 16 spp and
    # at the dataset settings (demo.toml; absrel's "full" renders the same)
    demo = _dataset_settings()["demo"]
    stock_cases = [(160, 120, 4)] if args.quick else [(640, 483, 16), (*demo["size"], demo["spp"])]
    results["stock_path"] = {}
    for w, h, spp in stock_cases:
        entry = bench_stock_path(world, base.resized(w, h), spp, time_s, args.repeats)
        results["stock_path"][f"{w}x{h}_{spp}spp"] = entry
        print(f"{w}x{h} {spp} spp: ours {entry['ours']['median_s']:.2f} s, stock {entry['stock']['median_s']:.2f} s "
              f"(ours / stock {entry['ratio_ours_over_stock']:.2f} wall, {entry['ratio_ours_over_stock_cpu']:.2f} CPU), "
              f"denoiser {entry['denoiser']['median_s']:.2f} s, frame {entry['frame']['median_s']:.2f} s", flush=True)
    # -- frames/s at the dataset settings (render_sequence: rendering and files)
    results["datasets"] = bench_datasets(frames=2 if args.quick else 6, quick=args.quick)
    for name, entry in results["datasets"].items():
        n = entry["frames"]
        print(f"dataset {name}: {entry['frame_s']:.2f} s a frame + {entry['setup_s']:.2f} s a sequence: "
              f"{entry[f'frames_per_s_sequence_of_{n}']:.2f} frames/s over its {n}-frame sequences", flush=True)
    results["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    results["total_seconds"] = time.perf_counter() - t_start
    machine_info["load_average_at_end"] = list(os.getloadavg())
    out = {"commit": commit(), "machine": machine_info, "results": results}
    write_json(args.out, out)
    # summary table
    print("| size | distance rays/s | raw intersect rays/s | 16 spp s/frame | 64 spp s/frame |")
    print("|---|---|---|---|---|")
    for w, h in sizes:
        r = results[f"{w}x{h}"]
        print(
            f"| {w}x{h} | {r['distance_pass']['rays_per_s']:.3g} | {r['raw_ray_intersect']['rays_per_s']:.3g} | "
            f"{r['path_16spp']['seconds']:.2f} | {r['path_64spp']['seconds']:.2f} |"
        )
    nf = results[f"{sizes[0][0]}x{sizes[0][1]}"]["path_16spp"].get("noise_floor")
    if nf:
        print(f"noise floor ({sizes[0][0]}x{sizes[0][1]}, 16 spp): {nf}")
    print(f"peak RSS {results['peak_rss_mb']:.0f} MB, total {results['total_seconds']:.0f} s -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
