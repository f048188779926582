"""Training and inference speed on this machine: training samples/s (one optimiser
step of fdn.training.train.Trainer on a batch of snippets of 3 frames, the full objective) at
256x128 (and 512x256 with --paper-size), and DistanceNet inference frames/s at 512x256;
medians, with the roofline of each.

Timed in the same run, so that their ratios mean something on a shared box:

- "baseline" (float32, pure-torch deformable convolution) and "fast"
  (``train.precision=auto``: bfloat16 autocast where the CPU has AMX/AVX512-BF16, the
  C++ deformable kernel) of today's code, in this process;
- the objective alone (Eq. 13, forward and backward on the step's network outputs) against
  the whole plain step at 128x64 and 256x128, with the fused photometric kernel and with
  the torch chain (``objective_share_*``: its share of the step);
- where ``auto`` resolves to a reduced precision (bfloat16 on a CPU with AVX512-BF16 or AMX),
  the fast path in float32 and in that precision alternated in this process
  (``precision_pair_*``: what the reduced precision buys here);
- with ``--against REV``: today's tree and the tree of commit REV (exported with
  ``git archive``, its C++ kernels built if it has any), each in its own subprocess
  (benchmarks/step_timer.py), alternated round after round. ``--against 1b9a203`` is
  the code as it was when the throughput issue was filed.

The roofline: the step's floating-point operations are counted
(torch.utils.flop_counter: convolutions forward and backward, matrix products) and
divided by this machine's matrix-product speed in the dtype the case ran in, measured in
the same run (``gemm_peak``, by dtype: the faster of MKL's ``torch.mm`` and oneDNN's 3x3
convolution, common.gemm_peak; the fastest of the samples taken at the start, between the
cases and at the end, all kept in ``gemm_samples``: on a shared VM the product's speed moved
between 56 and 88 GFLOP/s within minutes, and a single sample taken in a slow minute would
inflate every fraction). That is a lower bound on the step's time for any implementation of
the same network in that dtype on this CPU, so ``ceiling_samples_per_s`` (and
``ceiling_speedup`` against the old code) say how far a speed-up can go here at all.
``--fast-precision float32`` times the fast path (the C++ kernels) in float32 on a CPU where
``auto`` would choose bfloat16, for figures comparable with an AVX2 CPU's.

On a GPU (``--device cuda``) every timed call ends with a CUDA synchronisation, the
"fast" path is CUDA autocast (bfloat16 where supported, float16 otherwise) and the C++
kernel plays no part (it is the CPU's); the roofline is then a reference, not a bound
(common.gemm_peak).

Run: .venv/bin/python -m benchmarks.bench_train [--repeats 3] [--batch 2] [--threads 1]
     [--paper-size] [--against REV] [--rounds 3] [--device cpu|cuda]
     [--fast-precision auto|float32|bfloat16] [--out PATH]
Writes benchmarks/results/train_speed.json atomically:
{"commit", "machine", "gemm_peak", "results": {...}, "against": {...}}.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import torch

import fdn
from benchmarks.common import (RESULTS, ROOT, commit, count_flops, gemm_peak, machine, time_alternating,
                               time_repeats, timing_record, write_json)  # fmt: skip
from benchmarks.step_timer import make_trainer, perturb_offsets, synced
from fdn.nn import _ext
from fdn.nn.precision import autocast, resolve_precision

OUT = RESULTS / "train_speed.json"
STEP_TIMER = Path(__file__).resolve().parent / "step_timer.py"


def _path(fast: bool) -> Any:
    return contextlib.nullcontext() if fast else _ext.disabled()


def _roofline(timing: dict[str, Any], gflop: float, peak: float, per_call: int, unit: str) -> None:
    """Add the counted work and the float32 ceiling (``ceiling_{unit}_per_s``) to a timing record, in place."""
    timing["gflop"] = gflop
    timing["achieved_gflop_per_s"] = gflop / timing["median_s"]
    timing["roofline_s"] = gflop / peak
    timing["fraction_of_roofline"] = timing["roofline_s"] / timing["median_s"]
    timing[f"ceiling_{unit}_per_s"] = per_call / timing["roofline_s"]


def apply_peak(results: dict[str, Any], against: dict[str, Any] | None, peaks: Mapping[str, float],
               batch: int) -> None:  # fmt: skip
    """Every roofline figure of ``results`` (training and inference cases) and of ``against``
    recomputed, in place, for the matrix-product speeds ``peaks`` (GFLOP/s by dtype name): each
    case against the speed of the dtype it ran in (its ``precision``; float32 where unnamed),
    as a bfloat16 step measured against the float32 ceiling would read faster than possible."""
    for key, r in results.items():
        if isinstance(r, dict) and "gflop" in r:
            per_call, unit = (batch, "samples") if key.startswith("train_") else (1, "frames")
            _roofline(r, r["gflop"], peaks[r.get("precision", "float32")], per_call, unit)
    for key, a in (against or {}).items():
        if isinstance(a, dict) and "gflop_now" in a:
            a["roofline_s"] = a["gflop_now"] / peaks[a.get("precision", "float32")]
            a["ceiling_speedup"] = a["before"]["median_s"] / a["roofline_s"]


def bench_train_step(width: int, height: int, batch: int, deformable: bool, repeats: int,
                     fast: bool = True, peak: float | None = None, device: str = "cpu",
                     fast_precision: str = "auto") -> dict[str, Any]:  # fmt: skip
    """Median train_step of the paper preset; with ``peak`` (GFLOP/s) also its roofline. The
    fast path runs in ``fast_precision`` (a ``train.precision`` value), the baseline in float32."""
    precision = fast_precision if fast else "float32"
    trainer, b = make_trainer(width, height, batch, deformable, [f"train.precision={precision}"], device)
    step = synced(lambda: trainer.train_step(b), device)
    with _path(fast):
        timing = time_repeats(step, repeats)
        if peak:
            work = count_flops(step)
            _roofline(timing, work["gflop"], peak, batch, "samples")
            timing["gflop_by_op"] = work["by_op"]
    timing["precision"] = str(resolve_precision(precision, device)).replace("torch.", "")
    timing["samples_per_s"] = batch / timing["median_s"]
    timing["samples_per_cpu_s"] = batch / timing["median_cpu_s"]
    return timing


def inference_call(width: int, height: int, deformable: bool, precision: str,
                   device: str = "cpu") -> Callable[[], None]:  # fmt: skip
    """One DistanceNet forward (the paper preset's network, deformable offsets of about a pixel) on one
    image under ``precision`` (a ``train.precision`` value), synchronised on a GPU."""
    from fdn.checkpoint import build_networks
    from fdn.config import load_config

    cfg = load_config("paper", [f"data.width={width}", f"data.height={height}",
                                f"model.deformable={str(deformable).lower()}"])  # fmt: skip
    net, _ = build_networks(cfg)
    net.eval()
    perturb_offsets(net)
    net.to(device)
    image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0)).to(device)

    def forward() -> None:
        with torch.no_grad(), autocast(device, precision):
            net(image)

    return synced(forward, device)


def bench_inference(width: int, height: int, deformable: bool, repeats: int, fast: bool = True,
                    peak: float | None = None, device: str = "cpu",
                    fast_precision: str = "auto") -> dict[str, Any]:  # fmt: skip
    """Median DistanceNet forward (the paper preset's network) on one image; the fast path in
    ``fast_precision``, the baseline in float32."""
    precision = fast_precision if fast else "float32"
    run = inference_call(width, height, deformable, precision, device)
    with _path(fast):
        timing = time_repeats(run, repeats)
        if peak:
            _roofline(timing, count_flops(run)["gflop"], peak, 1, "frames")
    timing["precision"] = str(resolve_precision(precision, device)).replace("torch.", "")
    timing["frames_per_s"] = 1.0 / timing["median_s"]
    return timing


def bench_precision_pair(width: int, height: int, batch: int, deformable: bool, repeats: int, precision: str,
                         device: str = "cpu") -> dict[str, Any]:  # fmt: skip
    """The fast path's training step and inference in float32 and in ``precision`` (a dtype name),
    alternated round after round in this process (``repeats`` rounds): what the reduced precision
    buys on this machine, with the load of a shared box falling on both alike.

    Returns {"train_<w>x<h>": {"float32": timing, precision: timing, "speedup"},
    "inference_<2w>x<2h>": the same for DistanceNet on one image at twice the size}.
    """
    out: dict[str, Any] = {}
    pairs = ("float32", precision)
    steps = {}
    for p in pairs:
        trainer, b = make_trainer(width, height, batch, deformable, [f"train.precision={p}"], device)
        steps[p] = synced(lambda trainer=trainer, b=b: trainer.train_step(b), device)
    forwards = {p: inference_call(2 * width, 2 * height, deformable, p, device) for p in pairs}
    for what, fns, warmup in ((f"train_{width}x{height}", steps, 1),
                              (f"inference_{2 * width}x{2 * height}", forwards, 2)):  # fmt: skip
        timed = time_alternating(fns, repeats, warmup=warmup)
        out[what] = {**timed, "speedup": timed["float32"]["median_s"] / timed[precision]["median_s"]}
    return out


def objective_inputs(trainer: Any, batch: dict[str, Any]) -> Callable[[], None]:
    """One forward and backward pass of the objective (Eq. 13) alone, on the trainer's
    network outputs and poses for ``batch`` held as leaves: the part of a step that the
    fused photometric kernel (fdn/nn/csrc/photometric.cpp) serves."""
    from fdn.objective import objective

    images, camera = batch["images"], batch["camera"]
    b, n, _, h, w = images.shape
    with torch.no_grad():
        out = trainer.distance_net(batch["images_aug"].reshape(b * n, 3, h, w))
        poses, _ = trainer.predict_poses(batch["images_aug"], batch["dx"])
    leaves = {s: o.detach().clone().requires_grad_(True) for s, o in out.items()}
    poses = {k: v.detach() for k, v in poses.items()}

    def run() -> None:
        maps = {s: {f: d.reshape(b, n, 1, *d.shape[-2:])[:, f] for f in range(n)} for s, d in leaves.items()}
        objective.objective(images, maps, poses, camera, trainer.objective_options).total.backward()

    return run


def bench_objective_share(width: int, height: int, batch: int, repeats: int) -> dict[str, Any]:
    """The objective's share of the plain training step (issue 21's target: <= 15%).

    Alternated in one process, round after round: the whole step, the objective alone
    with the fused photometric kernel (today's default) and with the torch chain
    (``fdn.nn._ext.disabled()``). ``share`` = objective / step; ``share_torch`` the share
    the torch chain would have in a step that is otherwise the same
    (objective_torch / (step - objective + objective_torch)).
    """
    trainer, b = make_trainer(width, height, batch, False, ["train.precision=float32"])
    objective_call = objective_inputs(trainer, b)

    def objective_torch() -> None:
        with _ext.disabled():
            objective_call()

    timings = time_alternating({"step": lambda: trainer.train_step(b), "objective": objective_call,
                                "objective_torch": objective_torch}, repeats)  # fmt: skip
    step, fused, torch_chain = (timings[k]["median_s"] for k in ("step", "objective", "objective_torch"))
    return {**timings, "share": fused / step, "share_torch": torch_chain / (step - fused + torch_chain),
            "objective_speedup": torch_chain / fused}  # fmt: skip


# ----------------------------------------------------------------------------- against an older commit


@contextlib.contextmanager
def exported_tree(rev: str) -> Iterator[tuple[Path, str]]:
    """``git archive REV`` unpacked into a temporary folder (its C++ kernels built); yields (folder, sha)."""
    sha = subprocess.run(["git", "rev-parse", "--verify", f"{rev}^{{commit}}"], cwd=ROOT, capture_output=True,
                         text=True)  # fmt: skip
    if sha.returncode != 0:
        raise SystemExit(f"bench_train: --against {rev!r}: not a commit of this repository ({sha.stderr.strip()})")
    folder = Path(tempfile.mkdtemp(prefix="fdn-against-"))
    try:
        archive = subprocess.run(["git", "archive", "--format=tar", sha.stdout.strip()], cwd=ROOT,
                                 capture_output=True, check=True)  # fmt: skip
        subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
        if (folder / "fdn" / "nn" / "build.py").exists():  # that commit has C++ kernels: time them built
            subprocess.run([sys.executable, "-m", "fdn.nn.build"], cwd=folder, env=_env(folder), check=True,
                           capture_output=True)  # fmt: skip
        yield folder, sha.stdout.strip()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _env(tree: Path) -> dict[str, str]:
    """The environment of a step_timer run in ``tree``: as this process's, less what today's fdn
    defaulted (fdn/__init__.py) when ``tree`` is another commit's, so old code runs as it did."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    if tree.resolve() != ROOT.resolve() and fdn.HUGE_PAGES_DEFAULTED:
        env.pop("THP_MEM_ALLOC_ENABLE", None)
    return env


def run_step_timer(tree: Path, what: str, width: int, height: int, batch: int, deformable: bool, steps: int,
                   threads: int, device: str = "cpu") -> dict[str, list[float]]:  # fmt: skip
    """benchmarks/step_timer.py in a subprocess with ``tree`` first on sys.path; its JSON result."""
    cmd = [sys.executable, str(STEP_TIMER), what, "--width", str(width), "--height", str(height),
           "--batch", str(batch), "--steps", str(steps), "--threads", str(threads), "--device", device]  # fmt: skip
    if deformable:
        cmd.append("--deformable")
    proc = subprocess.run(cmd, cwd=tree, env=_env(tree), capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"bench_train: step_timer in {tree.name} failed ({' '.join(cmd[2:])}):\n"
                           f"{proc.stderr[-2000:]}")  # fmt: skip
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_against(rev: str, cases: list[dict[str, Any]], rounds: int, steps: int, threads: int,
                  peak: float, gflop: dict[str, float], device: str = "cpu",
                  precision: str = "float32") -> dict[str, Any]:  # fmt: skip
    """Today's tree against REV's, alternated over ``rounds`` rounds of ``steps`` timed calls each.

    ``cases``: [{"key", "what", "width", "height", "batch", "deformable"}]; today's tree
    runs with ``train.precision=auto`` (its default, which resolves to ``precision`` here;
    ``peak`` is that dtype's matrix-product speed), the old one with its defaults.
    Returns {"commit": sha, key: {"before", "now", "speedup", "ceiling_speedup", "precision"}}.
    """
    out: dict[str, Any] = {}
    with exported_tree(rev) as (old_tree, sha):
        out["commit"] = sha
        samples = {c["key"]: {side: {"times": [], "cpu_times": []} for side in ("before", "now")} for c in cases}
        for r in range(rounds):
            for case in cases:
                for side, tree in (("before", old_tree), ("now", ROOT)):
                    args = {k: case[k] for k in ("what", "width", "height", "batch", "deformable")}
                    got = run_step_timer(tree, **args, steps=steps, threads=threads, device=device)
                    for k in ("times", "cpu_times"):
                        samples[case["key"]][side][k] += got[k]
                print(f"against {sha[:7]} round {r + 1}/{rounds} {case['key']}: before "
                      f"{samples[case['key']]['before']['times'][-1]:.2f} s, now "
                      f"{samples[case['key']]['now']['times'][-1]:.2f} s", flush=True)  # fmt: skip
        for case in cases:
            key = case["key"]
            before, now = (timing_record(samples[key][side]["times"], samples[key][side]["cpu_times"])
                           for side in ("before", "now"))  # fmt: skip
            roofline_s = gflop[key] / peak
            out[key] = {"before": before, "now": now, "speedup": before["median_s"] / now["median_s"],
                        "speedup_cpu": before["median_cpu_s"] / now["median_cpu_s"],
                        "gflop_now": gflop[key], "roofline_s": roofline_s, "precision": precision,
                        "ceiling_speedup": before["median_s"] / roofline_s}  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--paper-size", action="store_true", help="also time training at 512x256 (slow)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default 1: stable medians on a shared box; 0: torch default)")
    parser.add_argument("--against", metavar="REV", help="also time the code of commit REV, alternated with today's")
    parser.add_argument("--rounds", type=int, default=3, help="alternated rounds of --against (2 timed calls each)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="where the networks run")
    parser.add_argument("--fast-precision", default="auto", choices=("auto", "float32", "bfloat16"),
                        help="train.precision of the fast path (default auto: bfloat16 where the CPU runs it "
                             "natively); float32 times the C++ kernels alone, as on an AVX2 CPU")
    parser.add_argument("--out", type=Path, default=OUT, help="output JSON path")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.rounds < 1:
        parser.error("--repeats and --rounds must be >= 1")
    if args.against and args.fast_precision != "auto":
        parser.error("--against times both trees at their default precision (auto): leave --fast-precision out")
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available on this machine")
    if args.threads:
        torch.set_num_threads(args.threads)
    samples: list[dict[str, Any]] = []
    # the baseline cases run in float32, the fast ones in what train.precision=auto resolves to here
    fast_dtype = str(resolve_precision(args.fast_precision, args.device)).replace("torch.", "")
    dtypes = ["float32"] + ([fast_dtype] if fast_dtype != "float32" else [])

    def sample_peak(when: str) -> dict[str, dict[str, Any]]:
        """Another matrix-product sample of each dtype; returns the fastest so far of each (the
        rooflines' denominators), by dtype name."""
        for dtype in dtypes:
            samples.append({**gemm_peak(device=args.device, dtype=dtype), "when": when})
            p = samples[-1]
            print(f"{dtype} matrix products ({when}): torch.mm {p['mm_gflop_per_s']:.1f}, 3x3 convolution "
                  f"{p['conv_gflop_per_s']:.1f} GFLOP/s with {p['threads']} thread(s)", flush=True)  # fmt: skip
        return {d: max((p for p in samples if p["dtype"] == d), key=lambda p: p["gflop_per_s"]) for d in dtypes}

    def speed(peaks: dict[str, dict[str, Any]], fast: bool) -> float:
        return peaks[fast_dtype if fast else "float32"]["gflop_per_s"]

    peak = sample_peak("start")
    info = {"commit": commit(), "machine": machine(), "device": args.device, "batch": args.batch,
            "cpp_kernel": _ext.available(), "cpp_kernel_why_not": _ext.why_unavailable()}  # fmt: skip
    results: dict[str, Any] = {}
    sizes = ((256, 128), (512, 256)) if args.paper_size else ((256, 128),)
    for width, height in sizes:
        for deformable in (False, True):
            kind = "deformable" if deformable else "plain"
            for fast in (False, True):
                key = f"train_{width}x{height}_{kind}_{'fast' if fast else 'baseline'}"
                results[key] = bench_train_step(width, height, args.batch, deformable, args.repeats, fast,
                                                peak=speed(peak, fast), device=args.device,
                                                fast_precision=args.fast_precision)  # fmt: skip
                r = results[key]
                print(f"{key}: {r['samples_per_s']:.3f} samples/s (median {r['median_s']:.2f} s/step; "
                      f"{r['gflop']:.1f} GFLOP, roofline {r['roofline_s']:.2f} s)", flush=True)  # fmt: skip
            base, new = results[f"train_{width}x{height}_{kind}_baseline"], results[f"train_{width}x{height}_{kind}_fast"]
            results[f"train_{width}x{height}_{kind}_speedup"] = base["median_s"] / new["median_s"]
        peak = sample_peak(f"after training {width}x{height}")
        for path in ("fast", "baseline"):
            results[f"train_{width}x{height}_deformable_over_plain_{path}"] = (
                results[f"train_{width}x{height}_deformable_{path}"]["median_s"]
                / results[f"train_{width}x{height}_plain_{path}"]["median_s"])
    for width, height in ((128, 64), (256, 128)):
        key = f"objective_share_{width}x{height}"
        results[key] = r = bench_objective_share(width, height, args.batch, max(args.repeats, 5))
        print(f"{key}: objective {r['objective']['median_s'] * 1e3:.0f} ms of a {r['step']['median_s'] * 1e3:.0f} ms "
              f"step ({r['share']:.0%}; the torch chain {r['objective_torch']['median_s'] * 1e3:.0f} ms, "
              f"{r['share_torch']:.0%})", flush=True)  # fmt: skip
    for deformable in (False, True):
        kind = "deformable" if deformable else "plain"
        for fast in (False, True):
            key = f"inference_512x256_{kind}_{'fast' if fast else 'baseline'}"
            results[key] = bench_inference(512, 256, deformable, args.repeats, fast, peak=speed(peak, fast),
                                           device=args.device, fast_precision=args.fast_precision)  # fmt: skip
            r = results[key]
            print(f"{key}: {r['frames_per_s']:.2f} frames/s ({r['gflop']:.1f} GFLOP, ceiling "
                  f"{r['ceiling_frames_per_s']:.1f} frames/s)", flush=True)  # fmt: skip
        results[f"inference_512x256_{kind}_speedup"] = (results[f"inference_512x256_{kind}_baseline"]["median_s"]
                                                        / results[f"inference_512x256_{kind}_fast"]["median_s"])
    if fast_dtype != "float32":
        for deformable in (False, True):
            kind = "deformable" if deformable else "plain"
            pair = bench_precision_pair(256, 128, args.batch, deformable, max(args.repeats, 5), fast_dtype, args.device)
            for what, r in pair.items():
                results[f"precision_pair_{what}_{kind}"] = r
                print(f"precision_pair_{what}_{kind}: float32 {r['float32']['median_s']:.3f} s, {fast_dtype} "
                      f"{r[fast_dtype]['median_s']:.3f} s ({r['speedup']:.2f}x, alternated)", flush=True)  # fmt: skip
    peak = sample_peak("after inference")
    payload: dict[str, Any] = {**info, "results": results}
    if args.against:
        cases = [{"key": f"train_{w}x{h}_{'deformable' if d else 'plain'}", "what": "train", "width": w,
                  "height": h, "batch": args.batch, "deformable": d} for w, h in sizes for d in (False, True)]
        cases += [{"key": f"inference_512x256_{'deformable' if d else 'plain'}", "what": "inference", "width": 512,
                   "height": 256, "batch": 1, "deformable": d} for d in (False, True)]  # fmt: skip
        gflop = {c["key"]: results[f"{c['key']}_fast"]["gflop"] for c in cases}
        payload["against"] = bench_against(args.against, cases, args.rounds, 2, torch.get_num_threads(),
                                           speed(peak, True), gflop, args.device, fast_dtype)  # fmt: skip
        peak = sample_peak("end")
    apply_peak(results, payload.get("against"), {d: p["gflop_per_s"] for d, p in peak.items()}, args.batch)
    payload["gemm_peak"], payload["gemm_samples"] = peak, samples
    for dtype, p in peak.items():
        print(f"{dtype} roofline at the run's fastest matrix product: {p['gflop_per_s']:.1f} GFLOP/s ({p['when']}; "
              f"torch.mm {p['mm_gflop_per_s']:.1f}, 3x3 convolution {p['conv_gflop_per_s']:.1f})")
    if args.against:
        for c in cases:
            a = payload["against"][c["key"]]
            print(f"{c['key']}: {a['speedup']:.2f}x the code of {payload['against']['commit'][:7]} "
                  f"(at most {a['ceiling_speedup']:.2f}x for any {a['precision']} implementation here)", flush=True)
    path = write_json(args.out, payload)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
