"""Benchmark of the ONNX export: onnxruntime (CPU) vs torch inference of DistanceNet, same run, same threads.

For the plain and the deformable DistanceNet (ResNet18, group norm, pixel shuffle,
random weights; the deformable one with non-zero offsets), at 512x256 (the paper's
network size), batch 1: export time, the exported model's max relative error
against torch, and the median time of one forward pass in torch (eval, no_grad)
and in onnxruntime's CPU provider, both with the same number of intra-op threads
(onnxruntime: inter-op 1, sequential execution), timed alternately in one process.

Run: .venv/bin/python -m benchmarks.bench_export [--repeats N] [--threads T ...] [--size WxH] [--out PATH]
Writes benchmarks/results/export.json atomically: {"commit", "machine", "results":
{"<variant>_threads<T>": {"torch", "onnxruntime" (median_s, median_cpu_s, frames_per_s),
"onnxruntime_speedup", "export_s", "max_relative_error", ...}}}. On a shared machine
prefer the 1-thread figures: multi-threaded runtimes spin in their barriers while
other jobs hold the cores, which inflates both wall and CPU time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import RESULTS, commit, machine, time_repeats, write_json
from fdn.nn import DeformConv2d, DistanceNet
from fdn.onnx_export import export_distance_net, parse_size

OUT = RESULTS / "export.json"


def _network(deformable: bool) -> DistanceNet:
    torch.manual_seed(0)
    net = DistanceNet(18, deformable=deformable)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():  # fractional offsets of up to ~2 px, so the deformable path does real sampling
        for module in net.modules():
            if isinstance(module, DeformConv2d):
                w, b = module.offset_conv.weight, module.offset_conv.bias
                w.copy_(torch.randn(w.shape, generator=gen) * (0.1 / (w[0].numel() ** 0.5)))
                b.copy_(torch.rand(b.shape, generator=gen) * 4.0 - 2.0)
    return net.eval()


def bench_variant(deformable: bool, width: int, height: int, threads: int, repeats: int) -> dict:
    import onnxruntime as ort

    net = _network(deformable)
    t0 = time.perf_counter()
    model = export_distance_net(net, width, height, dynamic_batch=False)
    export_s = time.perf_counter() - t0
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(2))
    feed = {"image": image.numpy()}

    def run_torch() -> np.ndarray:
        with torch.no_grad():
            return net(image)[0].numpy()

    def run_ort() -> np.ndarray:
        return session.run(None, feed)[0]

    want, got = run_torch(), run_ort()
    rel = float(np.max(np.abs(got.astype(np.float64) - want) / np.abs(want)))
    # alternate the two so that load from other jobs hits both alike
    timings: dict[str, list[dict]] = {"torch": [], "onnxruntime": []}
    for _ in range(repeats):
        timings["torch"].append(time_repeats(run_torch, 1, warmup=0))
        timings["onnxruntime"].append(time_repeats(run_ort, 1, warmup=0))
    result: dict = {"size": f"{width}x{height}", "batch": 1, "export_s": export_s, "onnx_bytes": len(model),
                    "max_relative_error": rel}  # fmt: skip
    for name, runs in timings.items():
        wall = [r["median_s"] for r in runs]
        cpu = [r["median_cpu_s"] for r in runs]
        result[name] = {"median_s": float(np.median(wall)), "min_s": float(np.min(wall)),
                        "median_cpu_s": float(np.median(cpu)), "frames_per_s": 1.0 / float(np.median(wall)),
                        "repeats": repeats}  # fmt: skip
    result["onnxruntime_speedup"] = result["torch"]["median_s"] / result["onnxruntime"]["median_s"]
    result["onnxruntime_speedup_cpu"] = result["torch"]["median_cpu_s"] / result["onnxruntime"]["median_cpu_s"]
    return result


def main(argv: list[str] | None = None, prog: str = "bench_export") -> int:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, torch.get_num_threads()],
                        help="intra-op thread counts, each used by both torch and onnxruntime "
                             "(default: 1 and torch's default)")
    parser.add_argument("--size", default="512x256", help="WIDTHxHEIGHT, multiples of 32")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    import onnxruntime as ort

    width, height = parse_size(args.size)
    info = machine()
    results: dict = {}
    for threads in dict.fromkeys(args.threads):
        torch.set_num_threads(threads)
        for deformable in (False, True):
            key = f"{'deformable' if deformable else 'plain'}_threads{threads}"
            results[key] = r = {"threads": threads, **bench_variant(deformable, width, height, threads, args.repeats)}
            print(f"{key:20s} {r['size']}: torch {r['torch']['frames_per_s']:.2f} frames/s, onnxruntime "
                  f"{r['onnxruntime']['frames_per_s']:.2f} frames/s (x{r['onnxruntime_speedup']:.2f}), "
                  f"export {r['export_s']:.0f} s, max rel error {r['max_relative_error']:.1e}", flush=True)
    write_json(args.out, {"commit": commit(), "machine": info, "onnxruntime": ort.__version__,
                          "results": results})  # fmt: skip
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
