"""Geometry benchmark on CPU: the unprojection lookup table against per-pixel
numpy.roots, project / unproject throughput, and inverse_warp forward+backward.

Run: .venv/bin/python -m benchmarks.bench_geometry [--repeats N] [--out PATH]

Writes benchmarks/results/geometry.json atomically:
{"commit": git HEAD (+dirty) or "unknown", "machine": {...}, "results": {...}}
with medians over repeats (after warm-up), and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import RESULTS, commit, machine, time_repeats, write_json
from fdn.geometry.camera import FisheyeCamera
from fdn.geometry.pose import pose_to_transform
from fdn.geometry.warp import inverse_warp
from fdn.nn import _ext
from fdn.paths import default_calibration

OUT = RESULTS / "geometry.json"


def bench_lookup_table(calibration: dict, repeats: int, n_roots: int = 2000) -> dict[str, Any]:
    """Per-camera lookup table + pixel_rays (1280x966) vs numpy.roots per pixel.

    Times, in one run: the whole set-up of a camera (from_woodscape, whose constructor
    builds the lookup table, then the float32 ray table and validity), the constructor
    alone (the lookup table's share), the same set-up on the pure-torch fallback, and
    numpy.roots on a sample of pixels. Wall and process-CPU medians; the C++ pass splits
    its rows across torch's intra-op threads (``torch_threads``).
    """
    cam = FisheyeCamera.from_woodscape(calibration)
    width, height = cam.width, cam.height

    def build() -> None:
        fresh = FisheyeCamera.from_woodscape(calibration)  # no cache: LUT and rays from scratch
        fresh.pixel_rays(dtype=torch.float32)

    lut = time_repeats(build, repeats)
    constructor = time_repeats(lambda: FisheyeCamera.from_woodscape(calibration), repeats)
    with _ext.disabled():  # the pure-torch fallback of the same algorithm, same run
        lut_torch = time_repeats(build, repeats)
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.5, width - 0.5, n_roots)
    v = rng.uniform(-0.5, height - 0.5, n_roots)
    radius = np.hypot(u - cam.cx, (v - cam.cy) / cam.aspect_ratio)
    k1, k2, k3, k4 = cam.k

    def roots() -> None:
        # the brute-force reference: one numpy.roots call per pixel (what the LUT replaces)
        for r in radius:
            z = np.roots([k4, k3, k2, k1, -r])
            real = z[np.abs(z.imag) < 1e-9].real
            real[real >= 0].min()

    per_sample = time_repeats(roots, max(1, repeats // 2))
    pixels = width * height
    extrapolated = per_sample["median_s"] / n_roots * pixels
    extrapolated_cpu = per_sample["median_cpu_s"] / n_roots * pixels
    return {
        "image": f"{width}x{height}",
        "torch_threads": torch.get_num_threads(),
        "target_s": 0.035,
        "lut_and_pixel_rays": lut,
        "constructor_with_lut": constructor,
        "cpp_kernel": _ext.available(),
        "lut_and_pixel_rays_torch_fallback": lut_torch,
        "kernel_speedup_vs_torch_fallback": lut_torch["median_s"] / lut["median_s"],
        "kernel_speedup_vs_torch_fallback_cpu": lut_torch["median_cpu_s"] / lut["median_cpu_s"],
        "numpy_roots_sample": {"pixels": n_roots, **per_sample},
        "numpy_roots_all_pixels_extrapolated_s": extrapolated,
        "numpy_roots_all_pixels_extrapolated_cpu_s": extrapolated_cpu,
        "speedup_vs_numpy_roots": extrapolated / lut["median_s"],
        "speedup_vs_numpy_roots_cpu": extrapolated_cpu / lut["median_cpu_s"],
    }


def bench_project_unproject(calibration: dict, repeats: int, n: int = 1_000_000) -> dict[str, Any]:
    cam = FisheyeCamera.from_woodscape(calibration)
    g = torch.Generator().manual_seed(0)
    theta = torch.rand(n, generator=g) * math.pi
    phi = (torch.rand(n, generator=g) * 2 - 1) * math.pi
    dist = 0.5 + 50 * torch.rand(n, generator=g)
    points = torch.stack([torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)], -1)
    points = (points * dist[:, None]).float()
    uv = torch.stack([torch.rand(n, generator=g) * cam.width - 0.5, torch.rand(n, generator=g) * cam.height - 0.5], -1)
    uv, dist = uv.float(), dist.float()
    with torch.no_grad():
        project = time_repeats(lambda: cam.project(points), repeats)
        unproject = time_repeats(lambda: cam.unproject(uv, dist), repeats)
    return {
        "points": n,
        "dtype": "float32",
        "project": {**project, "points_per_s": n / project["median_s"]},
        "unproject": {**unproject, "points_per_s": n / unproject["median_s"]},
    }


def bench_inverse_warp(calibration: dict, repeats: int, batch: int = 8) -> dict[str, Any]:
    """inverse_warp at the paper's 512x256 (crop 1024x512 of 1280x966, then half size)."""
    cam = FisheyeCamera.from_woodscape(calibration).cropped(128, 227, 1024, 512).resized(512, 256)
    g = torch.Generator().manual_seed(1)
    source = torch.rand(batch, 3, 256, 512, generator=g).requires_grad_(True)
    distance = (1.0 + 30.0 * torch.rand(batch, 1, 256, 512, generator=g)).requires_grad_(True)
    euler = (0.02 * torch.randn(batch, 3, generator=g)).requires_grad_(True)
    translation = (0.3 * torch.randn(batch, 3, generator=g)).requires_grad_(True)
    cam.pixel_rays(dtype=torch.float32)  # cached once per camera, as in training

    def forward_backward() -> None:
        for p in (source, distance, euler, translation):
            p.grad = None
        warped, valid = inverse_warp(source, distance, pose_to_transform(euler, translation), cam)
        (warped * valid).abs().mean().backward()

    def forward() -> None:
        with torch.no_grad():
            inverse_warp(source, distance, pose_to_transform(euler, translation), cam)

    return {
        "image": "512x256",
        "batch": batch,
        "dtype": "float32",
        "forward_backward": time_repeats(forward_backward, repeats, warmup=2),
        "forward": time_repeats(forward, repeats, warmup=1),
    }


def markdown_table(results: dict[str, Any], machine: dict[str, Any]) -> str:
    lut, pu, warp = results["lookup_table"], results["project_unproject"], results["inverse_warp"]

    def wall_cpu(t: dict[str, Any]) -> str:
        return f"{t['median_s'] * 1e3:.1f} ms wall, {t['median_cpu_s'] * 1e3:.1f} ms CPU"

    kernel = "C++ pass" if lut["cpp_kernel"] else "pure torch: the C++ kernel is not built"
    rows = [
        (f"LUT + pixel_rays, 1280x966 (float32, {kernel}, {lut['torch_threads']} threads)",
         f"{wall_cpu(lut['lut_and_pixel_rays'])} (target {lut['target_s'] * 1e3:.0f} ms wall)"),
        ("of which the camera constructor (LUT)", wall_cpu(lut["constructor_with_lut"])),
        ("the same, pure-torch fallback", f"{wall_cpu(lut['lut_and_pixel_rays_torch_fallback'])} "
         f"({lut['kernel_speedup_vs_torch_fallback']:.1f}x / {lut['kernel_speedup_vs_torch_fallback_cpu']:.1f}x slower)"),
        ("numpy.roots per pixel, 1280x966 (extrapolated from 2000 px)",
         f"{lut['numpy_roots_all_pixels_extrapolated_s']:.1f} s ({lut['speedup_vs_numpy_roots']:.0f}x slower wall, "
         f"{lut['speedup_vs_numpy_roots_cpu']:.0f}x CPU)"),
        ("project, 1e6 points float32", f"{pu['project']['points_per_s'] / 1e6:.1f} M points/s"),
        ("unproject, 1e6 points float32", f"{pu['unproject']['points_per_s'] / 1e6:.1f} M points/s"),
        ("inverse_warp 512x256 x8, forward", f"{warp['forward']['median_s'] * 1e3:.0f} ms"),
        ("inverse_warp 512x256 x8, forward+backward", f"{warp['forward_backward']['median_s'] * 1e3:.0f} ms"),
    ]
    head = f"Geometry on CPU ({machine['cpu']}, {machine['cores']} cores, torch {machine['torch']}), medians:\n\n"
    lines = ["| operation | median |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows]
    return head + "\n".join(lines)


def main(argv: list[str] | None = None, prog: str = "bench_geometry") -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per measurement (median)")
    parser.add_argument("--out", type=Path, default=OUT, help="JSON output path")
    parser.add_argument("--calibration", type=Path, default=None,
                        help="WoodScape calibration (default: the packaged real front calibration)")
    args = parser.parse_args(argv)
    calib_path = args.calibration or default_calibration()
    with open(calib_path, encoding="utf-8") as f:
        calibration = json.load(f)
    machine_info = machine()
    results = {
        "calibration": str(calib_path),
        "lookup_table": bench_lookup_table(calibration, args.repeats),
        "project_unproject": bench_project_unproject(calibration, args.repeats),
        "inverse_warp": bench_inverse_warp(calibration, args.repeats),
    }
    write_json(args.out, {"commit": commit(), "machine": machine_info, "results": results})
    print(markdown_table(results, machine_info))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
