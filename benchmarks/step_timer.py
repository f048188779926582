"""Time one training step or one DistanceNet inference of whichever ``fdn`` is first on sys.path.

The shared measuring code of bench_train (in process) and of its ``--against REV``
comparison, which runs this file as a script in a subprocess with ``PYTHONPATH`` set
to an exported tree of an older commit, so that today's code and the old code are
timed in the same run on the same inputs. It therefore imports nothing from
``benchmarks`` and uses only fdn APIs that have been stable since the first
training code: :data:`FDN_API` (load_config, Trainer(config, out_dir, dataset),
Trainer.train_step, network_camera / scaled_crop, load_calibration, DistanceNet,
DeformConv2d.offset_conv). Those are frozen for ``--against``: renaming one or changing
how it is called breaks the timing of older commits. One that moves (issue 18:
fdn.train -> fdn.training.train, ...) is looked up at today's path first, then at the
old ones (:func:`_moved`), so a move adds its new home in front in :data:`FDN_API`;
tests/test_bench_train.py fails when a name is not at its first home or no longer
takes the call made here.

The batch is synthetic (random images, 0.5 m per frame, the real WoodScape front
camera cropped and resized exactly as in training), so only compute is measured.
Deformable networks get non-zero offsets (a trained network's, about a pixel) so
the gathers are not the trivial zero-offset case.

Script use (prints one JSON object {"times": [...], "cpu_times": [...]} on stdout)::

    PYTHONPATH=TREE python benchmarks/step_timer.py train --width 256 --height 128 \
        --batch 2 [--deformable] [--steps 2] [--warmup 1] [--set train.precision=auto ...]
    PYTHONPATH=TREE python benchmarks/step_timer.py inference --width 512 --height 256 [--deformable]
    (both take --device cuda: the work is then synchronised before each timer stops)
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import fdn  # before torch: fdn sets the allocator's environment (fdn/__init__.py)
import torch

__all__ = ["FDN_API", "FixedDataset", "synthetic_batch", "perturb_offsets", "make_trainer", "make_inference",
           "synced", "measure"]

#: Every fdn name step_timer uses -> the modules that hold it, today's first, then older trees' homes.
FDN_API: dict[str, tuple[str, ...]] = {
    "load_config": ("fdn.config",),
    "default_calibration": ("fdn.paths",),
    "network_camera": ("fdn.data.preprocessing", "fdn.data.snippets", "fdn.data"),
    "scaled_crop": ("fdn.data.preprocessing", "fdn.data.snippets", "fdn.data"),
    "load_calibration": ("fdn.sources.base", "fdn.sources.woodscape", "fdn.io_woodscape"),
    "Trainer": ("fdn.training.train", "fdn.train"),
    "DistanceNet": ("fdn.nn",),
    "DeformConv2d": ("fdn.nn",),
}


class FixedDataset(torch.utils.data.Dataset):
    """A stand-in for the training set: the Trainer reads its size and cameras, never its items."""

    cameras: list = []  # no extrinsics: PoseNet keeps its default initial translation
    num_static_dropped = 0

    def __len__(self) -> int:
        return 1

    def __getitem__(self, i: int) -> dict:  # pragma: no cover - never iterated here
        raise IndexError(i)


def _moved(name: str) -> Any:
    """``name`` from the first of its :data:`FDN_API` modules that the timed tree has: today's path
    first, then older ones.

    Decided by the files of the ``fdn`` first on sys.path, not by trying the import: the
    editable install's finder would supply a module the older tree lacks from today's tree.
    """
    modules = FDN_API[name]
    tree = Path(fdn.__file__).resolve().parent.parent
    for module in modules:
        path = tree / module.replace(".", "/")
        if path.with_suffix(".py").is_file() or (path / "__init__.py").is_file():
            return getattr(importlib.import_module(module), name)
    raise ImportError(f"step_timer: none of {', '.join(modules)} in {tree}")


def synthetic_batch(config: Any, batch: int) -> dict[str, Any]:
    """A batch of ``batch`` 3-frame snippets at the config's size: random images, 0.5 m per frame."""
    default_calibration = _moved("default_calibration")
    network_camera = _moved("network_camera")
    scaled_crop = _moved("scaled_crop")
    load_calibration = _moved("load_calibration")

    width, height = config.data.width, config.data.height
    cam = load_calibration(default_calibration())
    camera = network_camera(cam, scaled_crop(config.data, cam.width, cam.height), width, height)
    g = torch.Generator().manual_seed(0)
    images = torch.rand(batch, 3, 3, height, width, generator=g)
    dx = torch.full((batch, 3, 3), 0.5)
    dx[:, [0, 1, 2], [0, 1, 2]] = 0.0
    dx[:, 0, 2] = dx[:, 2, 0] = 1.0
    return {"images": images, "images_aug": images, "dx": dx, "camera": camera,
            "sequence": ["synthetic"] * batch, "frames": torch.zeros(batch, 3, dtype=torch.int64)}  # fmt: skip


def perturb_offsets(*nets: torch.nn.Module) -> None:
    """Offsets of about a pixel and masks around 1, as a trained DCN has (zero offsets at init)."""
    DeformConv2d = _moved("DeformConv2d")
    g = torch.Generator().manual_seed(1)
    for net in nets:
        for m in net.modules():
            if isinstance(m, DeformConv2d):
                with torch.no_grad():
                    m.offset_conv.weight.normal_(0.0, 0.002, generator=g)
                    m.offset_conv.bias.normal_(0.0, 0.5, generator=g)


def _config(width: int, height: int, overrides: Sequence[str]) -> Any:
    return _moved("load_config")("paper", [f"data.width={width}", f"data.height={height}", *overrides])


def make_trainer(width: int, height: int, batch: int, deformable: bool, overrides: Sequence[str] = (),
                 device: str = "cpu") -> tuple[Any, dict[str, Any]]:  # fmt: skip
    """(Trainer of the paper preset at width x height on ``device``, a synthetic batch on the CPU:
    the trainer moves it, as it moves a loader's)."""
    Trainer = _moved("Trainer")
    cfg = _config(width, height, [f"train.batch_size={batch}", f"model.deformable={str(deformable).lower()}",
                                  f"train.device={device}", *overrides])  # fmt: skip
    trainer = Trainer(cfg, out_dir=None, dataset=FixedDataset())  # type: ignore[arg-type]
    perturb_offsets(trainer.distance_net, trainer.pose_net)
    return trainer, synthetic_batch(cfg, batch)


def make_inference(width: int, height: int, deformable: bool, device: str = "cpu") -> Callable[[], Any]:
    """A call of the paper's DistanceNet (ResNet18, group norm) on one image, eval mode, no grad."""
    DistanceNet = _moved("DistanceNet")
    torch.manual_seed(0)
    net = DistanceNet(18, deformable=deformable).eval()
    perturb_offsets(net)
    net.to(device)
    image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0)).to(device)

    def run() -> None:
        with torch.no_grad():
            net(image)

    return run


def synced(fn: Callable[[], Any], device: str) -> Callable[[], None]:
    """``fn`` followed by a CUDA synchronisation on a CUDA device (kernels run asynchronously:
    without it a timer measures the launches, not the work); ``fn`` itself on the CPU."""
    if torch.device(device).type != "cuda":
        return fn

    def run() -> None:
        fn()
        torch.cuda.synchronize(device)

    return run


def measure(fn: Callable[[], Any], steps: int, warmup: int = 1) -> dict[str, list[float]]:
    """{"times": wall seconds, "cpu_times": process-CPU seconds} of ``steps`` calls after ``warmup``."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"times": wall, "cpu_times": cpu}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("train", "inference"))
    parser.add_argument("--width", type=int, required=True)
    parser.add_argument("--height", type=int, required=True)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--deformable", action="store_true")
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (train)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.what == "train":
        trainer, batch = make_trainer(args.width, args.height, args.batch, args.deformable, args.set, args.device)
        result = measure(synced(lambda: trainer.train_step(batch), args.device), args.steps, args.warmup)
    else:
        run = make_inference(args.width, args.height, args.deformable, args.device)
        result = measure(synced(run, args.device), args.steps, args.warmup)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
