"""Training and inference speed on this machine: training samples/s (one optimiser
step of fdn.train.Trainer on a batch of N=3 snippets, the full objective) at 256x128
and 512x256, and DistanceNet inference frames/s at 512x256; medians.

Run: .venv/bin/python -m benchmarks.bench_train [--repeats 3] [--batch 2] [--quick]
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
import sys
from typing import Any

import torch

from benchmarks.common import RESULTS, commit, machine, time_repeats, write_json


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


def bench_train_step(width: int, height: int, batch: int, deformable: bool, repeats: int) -> dict[str, Any]:
    from fdn.config import load_config
    from fdn.train import Trainer

    cfg = load_config("paper", [f"data.width={width}", f"data.height={height}", f"train.batch_size={batch}",
                                f"model.deformable={str(deformable).lower()}", "train.device=cpu"])  # fmt: skip
    ds = _FixedDataset()
    ds.num_static_dropped = 0
    trainer = Trainer(cfg, out_dir=None, dataset=ds)  # type: ignore[arg-type]
    b = _batch(width, height, batch)
    timing = time_repeats(lambda: trainer.train_step(b), repeats)
    timing["samples_per_s"] = batch / timing["median_s"]
    timing["samples_per_cpu_s"] = batch / timing["median_cpu_s"]
    return timing


@torch.no_grad()
def bench_inference(width: int, height: int, deformable: bool, repeats: int) -> dict[str, Any]:
    from fdn.config import load_config
    from fdn.train import build_networks

    cfg = load_config("paper", [f"data.width={width}", f"data.height={height}",
                                f"model.deformable={str(deformable).lower()}"])  # fmt: skip
    net, _ = build_networks(cfg)
    net.eval()
    image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0))
    timing = time_repeats(lambda: net(image), repeats)
    timing["frames_per_s"] = 1.0 / timing["median_s"]
    return timing


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="skip the slow 512x256 deformable training step")
    parser.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0 = default)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    info = {"commit": commit(), "machine": machine(), "batch": args.batch}
    results: dict[str, Any] = {}
    for width, height in ((256, 128), (512, 256)):
        for deformable in (False, True):
            if args.quick and deformable and width == 512:
                continue
            key = f"train_{width}x{height}_{'deformable' if deformable else 'plain'}"
            results[key] = bench_train_step(width, height, args.batch, deformable, args.repeats)
            print(f"{key}: {results[key]['samples_per_s']:.3f} samples/s (median {results[key]['median_s']:.2f} s/step)",
                  flush=True)  # fmt: skip
    for deformable in (False, True):
        key = f"inference_512x256_{'deformable' if deformable else 'plain'}"
        results[key] = bench_inference(512, 256, deformable, args.repeats)
        print(f"{key}: {results[key]['frames_per_s']:.2f} frames/s", flush=True)
    write_json(RESULTS / "train_speed.json", {**info, "results": results})
    print(f"wrote {RESULTS / 'train_speed.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
