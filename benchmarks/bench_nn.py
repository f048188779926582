"""Benchmark of fdn.nn on CPU: DistanceNet forward+backward, deformable vs plain,
and deform_conv2d vs F.conv2d on typical layers.

Run: .venv/bin/python -m benchmarks.bench_nn [--repeats N] [--threads T] [--out PATH]
Writes benchmarks/results/nn.json atomically:
{"commit", "machine", "torch", "results": {...}} with median seconds per call.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from benchmarks.common import RESULTS, commit, machine, time_repeats, write_json
from benchmarks.step_timer import perturb_offsets
from fdn.nn import DistanceNet, _ext, deform_conv2d, deform_conv2d_reference
from fdn.nn.precision import autocast, cpu_has_bf16

OUT = RESULTS / "nn.json"


def bench_distancenet(height: int, width: int, batch: int, repeats: int, bf16: bool | None = None) -> dict:
    """Median forward+backward of DistanceNet (ResNet18, group norm, pixel shuffle).

    plain / deformable (C++ kernel) / deformable_reference (pure torch, the path before
    issue 8), float32, and plain / deformable under bfloat16 autocast; deformable
    layers with offsets of about a pixel (see step_timer.perturb_offsets). ``bf16``
    (default: when the CPU runs bfloat16 natively, fdn.nn.precision.cpu_has_bf16): time
    the bfloat16 variants; on other CPUs oneDNN emulates bfloat16, many times slower than
    float32, which ``precision=auto`` never chooses, so there is nothing to measure.
    """
    out: dict = {}
    image = torch.rand(batch, 3, height, width)
    if bf16 is None:
        bf16 = cpu_has_bf16()
    variants = [("plain", False, False, "float32"), ("deformable", True, True, "float32"),
                ("deformable_reference", True, False, "float32")]
    if bf16:
        variants += [("plain_bf16", False, False, "bfloat16"), ("deformable_bf16", True, True, "bfloat16")]
    else:
        out["bf16_skipped"] = "no native bfloat16 on this CPU (AMX-BF16 / AVX512-BF16): precision=auto is float32"
    for name, deformable, kernel, precision in variants:
        torch.manual_seed(0)
        net = DistanceNet(18, deformable=deformable)
        perturb_offsets(net)

        def step() -> None:
            net.zero_grad(set_to_none=True)
            with autocast("cpu", precision):
                outputs = net(image)
            loss = sum(o.float().mean() for o in outputs.values())
            loss.backward()

        with contextlib.nullcontext() if kernel else _ext.disabled():
            out[name] = time_repeats(step, repeats)
    for name in ("deformable", "deformable_reference", "deformable_bf16")[: 3 if bf16 else 2]:
        base = "plain_bf16" if name.endswith("bf16") else "plain"
        out[f"overhead_ratio_{name}"] = out[name]["median_s"] / out[base]["median_s"]
        out[f"overhead_ratio_cpu_{name}"] = out[name]["median_cpu_s"] / out[base]["median_cpu_s"]
    out["kernel_speedup"] = out["deformable_reference"]["median_s"] / out["deformable"]["median_s"]
    return out


def bench_layer(name: str, batch: int, in_ch: int, out_ch: int, height: int, width: int, repeats: int) -> dict:
    """deform_conv2d (random offsets, mask) vs F.conv2d, 3x3, padding 1: forward and forward+backward."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(batch, in_ch, height, width, generator=gen, requires_grad=True)
    w = (0.05 * torch.randn(out_ch, in_ch, 3, 3, generator=gen)).requires_grad_(True)
    offset = torch.randn(batch, 18, height, width, generator=gen, requires_grad=True)
    mask = torch.rand(batch, 9, height, width, generator=gen, requires_grad=True)
    result: dict = {"shape": f"B{batch} {in_ch}->{out_ch} {height}x{width}"}

    def deform_fwd() -> None:
        with torch.no_grad():
            deform_conv2d(x, offset, w, padding=1, mask=mask)

    def reference_fwd() -> None:
        with torch.no_grad():
            deform_conv2d_reference(x, offset, w, padding=1, mask=mask)

    def reference_fb() -> None:
        deform_conv2d_reference(x, offset, w, padding=1, mask=mask).sum().backward()

    def conv_fwd() -> None:
        with torch.no_grad():
            F.conv2d(x, w, padding=1)

    def deform_fb() -> None:
        deform_conv2d(x, offset, w, padding=1, mask=mask).sum().backward()

    def conv_fb() -> None:
        F.conv2d(x, w, padding=1).sum().backward()

    for key, fn in (("deform_forward", deform_fwd), ("conv_forward", conv_fwd),
                    ("deform_forward_backward", deform_fb), ("conv_forward_backward", conv_fb),
                    ("reference_forward", reference_fwd), ("reference_forward_backward", reference_fb)):
        result[key] = time_repeats(fn, repeats)
    result["forward_ratio"] = result["deform_forward"]["median_s"] / result["conv_forward"]["median_s"]
    result["forward_backward_ratio"] = (result["deform_forward_backward"]["median_s"]
                                        / result["conv_forward_backward"]["median_s"])
    result["reference_forward_ratio"] = result["reference_forward"]["median_s"] / result["conv_forward"]["median_s"]
    result["reference_forward_backward_ratio"] = (result["reference_forward_backward"]["median_s"]
                                                  / result["conv_forward_backward"]["median_s"])
    result["forward_ratio_cpu"] = result["deform_forward"]["median_cpu_s"] / result["conv_forward"]["median_cpu_s"]
    result["forward_backward_ratio_cpu"] = (result["deform_forward_backward"]["median_cpu_s"]
                                            / result["conv_forward_backward"]["median_cpu_s"])
    return result


def main(argv: list[str] | None = None, prog: str = "bench_nn") -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per case (median reported)")
    parser.add_argument("--quick", action="store_true", help="small sizes only (smoke run; not a record)")
    parser.add_argument("--out", type=Path, default=OUT, help="output JSON path")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default 1: stable medians on a shared box; 0: torch default)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    machine_info = machine()
    results: dict = {}
    for width, height in ((64, 32),) if args.quick else ((256, 128),):
        key = f"distancenet_fwd_bwd_{width}x{height}_b6"  # 6 frames: a batch of 2 snippets of 3
        results[key] = bench_distancenet(height, width, batch=6, repeats=args.repeats)
        print(key, json.dumps({k: (v["median_s"] if isinstance(v, dict) else v) for k, v in results[key].items()}),
              flush=True)
    # Typical layers at 512x256 input: encoder layer2 (stride 8) and the full-resolution decoder block.
    layers = (("layer_encoder_128ch_64x32", (2, 128, 128, 32, 64)), ("layer_decoder_16ch_256x512", (2, 16, 16, 256, 512)))
    if args.quick:
        layers = (("layer_encoder_32ch_16x8", (1, 32, 32, 8, 16)), ("layer_decoder_16ch_64x32", (1, 16, 16, 32, 64)))
    for name, spec in layers:
        results[name] = bench_layer(name, *spec, repeats=args.repeats)
        print(name, json.dumps({k: v for k, v in results[name].items() if "ratio" in k}), flush=True)
    payload = {"commit": commit(), "machine": machine_info, "torch": torch.__version__, "cpp_kernel": _ext.available(),
               "results": results, "total_wall_s": time.perf_counter() - started}
    write_json(args.out, payload)
    print(f"wrote {args.out} in {payload['total_wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
