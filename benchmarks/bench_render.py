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
  * peak resident memory (getrusage ru_maxrss).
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

from benchmarks.common import RESULTS, commit, machine, time_repeats, write_json

OUT = RESULTS / "render.json"


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_render", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes only (smoke run)")
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args(argv)

    import drjit as dr

    from fdn.camera import FisheyeCamera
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
