"""Training and inference speed on this machine: training samples/s (one optimiser
step of fdn.train.Trainer on a batch of N=3 snippets, the full objective) at 256x128
(and 512x256 with --paper-size), and DistanceNet inference frames/s at 512x256; medians.

Two paths are timed in the same run, so their ratio is meaningful on a shared box:
"baseline" (float32, pure-torch deformable convolution: the path before issue 8) and
"fast" (train.precision=auto: bfloat16 autocast where the CPU has AMX/AVX512-BF16,
the C++ deformable kernel). Deformable networks get non-zero offsets (a trained
network's, about a pixel) so the gathers are not the trivial zero-offset case.

Run: .venv/bin/python -m benchmarks.bench_train [--repeats 3] [--batch 2] [--threads T] [--paper-size]
Writes benchmarks/results/train_speed.json atomically:
{"commit", "machine", "results": {...}}.

The batch is synthetic (random images, 0.5 m per frame, the real WoodScape front
camera cropped and resized exactly as in training), so only compute is measured.
Both the cpu preset's network (plain convolutions) and the paper's (deformable)
are timed; wall and process-CPU seconds are both recorded (the CPU time is less
sensitive to other jobs on a shared box).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from typing import Any

import torch

from benchmarks.common import RESULTS, commit, machine, time_repeats, write_json
from fdn.nn import DeformConv2d, _ext
from fdn.nn.precision import autocast, resolve_precision


def _batch(width: int, height: int, batch: int) -> dict[str, Any]:
    from fdn.config import load_config
    from fdn.data import network_camera, scaled_crop
    from fdn.paths import default_calibration
    from fdn.io_woodscape import load_calibration

    cfg = load_config("paper", [f"data.width={width}", f"data.height={height}"])
    cam = load_calibration(default_calibration())
    camera = network_camera(cam, scaled_crop(cfg.data, cam.width, cam.height), width, height)
    g = torch.Generator().manual_seed(0)
    images = torch.rand(batch, 3, 3, height, width, generator=g)
    dx = torch.full((batch, 3, 3), 0.5)
    dx[:, [0, 1, 2], [0, 1, 2]] = 0.0
    dx[:, 0, 2] = dx[:, 2, 0] = 1.0
    return {"images": images, "images_aug": images, "dx": dx, "camera": camera,
            "sequence": ["synthetic"] * batch, "frames": torch.zeros(batch, 3, dtype=torch.int64)}  # fmt: skip


class _FixedDataset(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 1

    def __getitem__(self, i: int) -> dict:  # pragma: no cover - never iterated here
        raise IndexError


def _perturb_offsets(*nets: torch.nn.Module) -> None:
    """Offsets of about a pixel and masks around 1, as a trained DCN has (zero offsets at init)."""
    g = torch.Generator().manual_seed(1)
    for net in nets:
        for m in net.modules():
            if isinstance(m, DeformConv2d):
                with torch.no_grad():
                    m.offset_conv.weight.normal_(0.0, 0.002, generator=g)
                    m.offset_conv.bias.normal_(0.0, 0.5, generator=g)


def _path(fast: bool) -> Any:
    return contextlib.nullcontext() if fast else _ext.disabled()


def bench_train_step(width: int, height: int, batch: int, deformable: bool, repeats: int,
                     fast: bool = True) -> dict[str, Any]:
    from fdn.config import load_config
    from fdn.train import Trainer

    precision = "auto" if fast else "float32"
    cfg = load_config("paper", [f"data.width={width}", f"data.height={height}", f"train.batch_size={batch}",
                                f"model.deformable={str(deformable).lower()}", "train.device=cpu",
                                f"train.precision={precision}"])  # fmt: skip
    ds = _FixedDataset()
    ds.num_static_dropped = 0
    trainer = Trainer(cfg, out_dir=None, dataset=ds)  # type: ignore[arg-type]
    _perturb_offsets(trainer.distance_net, trainer.pose_net)
    b = _batch(width, height, batch)
    with _path(fast):
        timing = time_repeats(lambda: trainer.train_step(b), repeats)
    timing["precision"] = str(resolve_precision(precision, "cpu")).replace("torch.", "")
    timing["samples_per_s"] = batch / timing["median_s"]
    timing["samples_per_cpu_s"] = batch / timing["median_cpu_s"]
    return timing


@torch.no_grad()
def bench_inference(width: int, height: int, deformable: bool, repeats: int, fast: bool = True) -> dict[str, Any]:
    from fdn.config import load_config
    from fdn.train import build_networks

    cfg = load_config("paper", [f"data.width={width}", f"data.height={height}",
                                f"model.deformable={str(deformable).lower()}"])  # fmt: skip
    net, _ = build_networks(cfg)
    net.eval()
    _perturb_offsets(net)
    image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0))
    precision = "auto" if fast else "float32"

    def run() -> None:
        with autocast("cpu", precision):
            net(image)

    with _path(fast):
        timing = time_repeats(run, repeats)
    timing["precision"] = str(resolve_precision(precision, "cpu")).replace("torch.", "")
    timing["frames_per_s"] = 1.0 / timing["median_s"]
    return timing


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--paper-size", action="store_true", help="also time training at 512x256 (slow)")
    parser.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0 = default)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    info = {"commit": commit(), "machine": machine(), "batch": args.batch,
            "cpp_kernel": _ext.available(), "cpp_kernel_why_not": _ext.why_unavailable()}
    results: dict[str, Any] = {}
    sizes = ((256, 128), (512, 256)) if args.paper_size else ((256, 128),)
    for width, height in sizes:
        for deformable in (False, True):
            kind = "deformable" if deformable else "plain"
            for fast in (False, True):
                key = f"train_{width}x{height}_{kind}_{'fast' if fast else 'baseline'}"
                results[key] = bench_train_step(width, height, args.batch, deformable, args.repeats, fast)
                print(f"{key}: {results[key]['samples_per_s']:.3f} samples/s "
                      f"(median {results[key]['median_s']:.2f} s/step)", flush=True)  # fmt: skip
            base, new = results[f"train_{width}x{height}_{kind}_baseline"], results[f"train_{width}x{height}_{kind}_fast"]
            results[f"train_{width}x{height}_{kind}_speedup"] = base["median_s"] / new["median_s"]
        results[f"train_{width}x{height}_deformable_over_plain_fast"] = (
            results[f"train_{width}x{height}_deformable_fast"]["median_s"]
            / results[f"train_{width}x{height}_plain_fast"]["median_s"])
        results[f"train_{width}x{height}_deformable_over_plain_baseline"] = (
            results[f"train_{width}x{height}_deformable_baseline"]["median_s"]
            / results[f"train_{width}x{height}_plain_baseline"]["median_s"])
    for deformable in (False, True):
        kind = "deformable" if deformable else "plain"
        for fast in (False, True):
            key = f"inference_512x256_{kind}_{'fast' if fast else 'baseline'}"
            results[key] = bench_inference(512, 256, deformable, args.repeats, fast)
            print(f"{key}: {results[key]['frames_per_s']:.2f} frames/s", flush=True)
        results[f"inference_512x256_{kind}_speedup"] = (results[f"inference_512x256_{kind}_baseline"]["median_s"]
                                                        / results[f"inference_512x256_{kind}_fast"]["median_s"])
    path = write_json(RESULTS / "train_speed.json", {**info, "results": results})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
