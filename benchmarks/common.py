"""What every benchmark records: the commit, the machine, medians, atomic JSON.

Each benchmark writes ``benchmarks/results/<name>.json`` with at least
``{"commit": commit(), "machine": machine(), "results": {...}}`` through
:func:`write_json`, which keeps two promises of a record:

- **a clean, committed tree**: a record whose commit is "+dirty" (or unknown), or
  whose measuring tree was (``made_at``: a re-scoring of runs trained at another
  commit), is not written to benchmarks/results/<name>.json; it goes to
  ``<name>.dirty.json`` beside it (git ignores those) with a warning, so a
  trial run never overwrites a real record and is never mistaken for one;
- **no machine paths**: every string that is an absolute path is written
  relative to the repository when it lies inside it, and as its file name
  otherwise.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from fdn import atomic

__all__ = ["ROOT", "RESULTS", "commit", "machine", "cpu_isa", "ISA_FLAGS", "write_json", "time_repeats",
           "time_alternating", "timing_record", "count_flops", "gemm_peak", "t_interval"]

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _git(*args: str) -> subprocess.CompletedProcess[str]:
    # --no-optional-locks: never take the index lock (other git users may work in this tree).
    return subprocess.run(["git", "--no-optional-locks", *args], cwd=ROOT, capture_output=True, text=True, timeout=10)


def commit() -> str:
    """``git rev-parse HEAD``, with "+dirty" when tracked files have uncommitted changes; "unknown" outside git."""
    try:
        head = _git("rev-parse", "HEAD")
        value = head.stdout.strip()
        if head.returncode != 0 or len(value) != 40:
            return "unknown"
        status = _git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return value + ("+dirty" if status.returncode == 0 and status.stdout.strip() else "")


def scrub_paths(value: Any) -> Any:
    """``value`` with every absolute path string made repository-relative (or reduced to its name)."""
    if isinstance(value, dict):
        return {k: scrub_paths(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [scrub_paths(v) for v in value]
    if isinstance(value, str) and os.path.isabs(value):
        path = Path(value)
        # as written first: a folder linked into the tree (benchmarks/work -> elsewhere) stays in it
        for candidate in (path, path.resolve()):
            try:
                return candidate.relative_to(ROOT).as_posix()
            except ValueError:
                continue
        return path.name
    return value


def write_json(path: str | os.PathLike[str], payload: dict[str, Any], made_at: str | None = None) -> Path:
    """Write a benchmark record atomically: paths scrubbed, dirty trees diverted (module docstring).

    ``made_at``: the commit of the tree that measured the payload where that is not ``payload["commit"]``
    (e.g. ``--rescore``: trained at one commit, scored at this one); either one dirty diverts the record.
    Returns the path actually written.
    """
    path = Path(path)
    payload = scrub_paths(payload)
    commits = [str(payload.get("commit", "unknown")), *([] if made_at is None else [made_at])]
    dirty = next((c for c in commits if c.endswith("+dirty") or c == "unknown"), None)
    if path.resolve().parent == RESULTS.resolve() and dirty is not None:
        diverted = path.with_name(path.stem + ".dirty.json")
        print(f"[bench] commit {dirty!r} is not a clean committed tree: not a record; wrote {diverted.name} "
              "instead (commit, then re-run to record)")  # fmt: skip
        path = diverted
    atomic.write_json(path, payload)
    return path


#: The CPU flags that decide this project's speed and numerics (vector width, native bfloat16, AMX).
ISA_FLAGS: tuple[str, ...] = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16")


def cpu_isa(cpuinfo: str) -> list[str]:
    """The :data:`ISA_FLAGS` present in the first ``flags`` line of a /proc/cpuinfo text, in that order.

    The model name alone does not tell two machines apart: "AMD EPYC" has named both an
    AVX2-only CPU and one with AVX-512 and bfloat16 on this project's machines, and the
    second runs oneDNN's float32 convolutions 2.2x faster and `train.precision = "auto"`
    in bfloat16 (fdn.nn.precision), so every record names its instruction set.
    """
    from fdn.nn.precision import cpu_flags

    flags = cpu_flags(cpuinfo)
    return [f for f in ISA_FLAGS if f in flags]


def machine() -> dict[str, Any]:
    """Platform, Python, CPU model, instruction set and count, numpy / torch versions and threads, the
    precision ``train.precision = "auto"`` resolves to here, CUDA device, 1-min load."""
    import numpy as np
    import torch

    from fdn.nn.precision import resolve_precision

    cpu = platform.processor() or ""
    cpuinfo = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpuinfo = f.read()
    except OSError:
        pass
    for line in cpuinfo.splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "cpu_isa": cpu_isa(cpuinfo),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "auto_precision_cpu": str(resolve_precision("auto", "cpu")).replace("torch.", ""),
    }
    info["thp_mem_alloc"] = os.environ.get("THP_MEM_ALLOC_ENABLE")  # torch's huge pages (fdn/__init__.py)
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled", encoding="utf-8") as f:
            info["transparent_hugepage"] = f.read().strip()
    except OSError:
        pass
    try:
        info["loadavg_at_start"] = os.getloadavg()[0]
    except OSError:
        pass
    return info


def time_repeats(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> dict[str, Any]:
    """Call ``fn`` ``warmup`` times untimed, then ``repeats`` times timed.

    Returns {"median_s", "min_s" (wall, perf_counter), "median_cpu_s" (process CPU
    time, all threads: far less sensitive to other jobs on a shared box), "times"
    (the wall seconds of every repeat), "repeats"}.
    """
    if repeats < 1:
        raise ValueError(f"time_repeats: repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return timing_record(wall, cpu)


def timing_record(wall: list[float], cpu: list[float]) -> dict[str, Any]:
    """The record of timed calls: {"median_s", "min_s", "median_cpu_s", "times", "repeats"}
    from their wall (perf_counter) and process-CPU seconds."""
    return {"median_s": statistics.median(wall), "min_s": min(wall), "median_cpu_s": statistics.median(cpu),
            "times": list(wall), "repeats": len(wall)}  # fmt: skip


def time_alternating(fns: dict[str, Callable[[], Any]], repeats: int, warmup: int = 1) -> dict[str, dict[str, Any]]:
    """Time several functions in turn, round after round, for ratios between them.

    Each gets ``warmup`` untimed calls, then the rounds call every function once in
    the order given, ``repeats`` rounds, so a change of load on a shared machine
    falls on all of them alike. Returns {name: the record of :func:`time_repeats`}.
    """
    if repeats < 1:
        raise ValueError(f"time_alternating: repeats must be >= 1, got {repeats}")
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    wall: dict[str, list[float]] = {name: [] for name in fns}
    cpu: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    return {name: timing_record(wall[name], cpu[name]) for name in fns}


def _register_kernel_flops() -> None:
    """Teach torch's flop counter the fused deformable ops (fdn/nn/csrc/deform_im2col.cpp).

    Their matrix products run inside the C++ kernel, below the dispatcher level the counter
    watches: counted as the GEMMs they do, 2 * pixels * (K*C_in) * C_out each (the same
    work as the pure-torch path's bmm, so the two paths' rooflines agree).
    """
    import torch
    from torch.utils.flop_counter import flop_registry, register_flop_formula

    from fdn.nn import _ext

    if not _ext.available() or torch.ops.fdn.deform_conv2d_forward in flop_registry:
        return

    @register_flop_formula(torch.ops.fdn.deform_conv2d_forward)
    def _forward(input_shape, offset_shape, mask_shape, matrix_shape, *args, out_shape=None, **kwargs) -> int:
        batch, _, out_h, out_w = offset_shape
        out_ch, row = matrix_shape
        return 2 * batch * out_h * out_w * row * out_ch

    @register_flop_formula(torch.ops.fdn.deform_conv2d_backward)
    def _backward(grad_rows_shape, input_shape, offset_shape, mask_shape, matrix_shape, *args, out_shape=None,
                  **kwargs) -> int:
        rows, out_ch = grad_rows_shape
        return 2 * rows * out_ch * matrix_shape[1]


def count_flops(fn: Callable[[], Any]) -> dict[str, Any]:
    """Floating-point operations of one call of ``fn``, counted by torch.utils.flop_counter.

    Returns {"gflop": total, "by_op": {aten op: GFLOP}}: the matrix products (convolutions
    forward and backward, mm, bmm), which bound a network's speed on a CPU; elementwise
    work is not counted (it is memory-bound, not compute-bound).
    """
    from torch.utils.flop_counter import FlopCounterMode

    _register_kernel_flops()
    with FlopCounterMode(display=False) as counter:
        fn()
    by_op = {str(op).removeprefix("aten."): n / 1e9 for op, n in counter.get_flop_counts().get("Global", {}).items()}
    return {"gflop": counter.get_total_flops() / 1e9, "by_op": dict(sorted(by_op.items(), key=lambda kv: -kv[1]))}


def gemm_peak(threads: int | None = None, size: int = 2048, repeats: int = 5, device: str = "cpu",
              dtype: str = "float32") -> dict[str, Any]:  # fmt: skip
    """The machine's matrix-product speed in ``dtype``: the faster of two products, median GFLOP/s each.

    - ``mm``: a size^3 ``torch.mm`` (MKL's GEMM on CPU, cuBLAS on CUDA);
    - ``conv``: a 3x3 convolution, 256 -> 256 channels over 2 x (size/32)^2 pixels (2 x 64 x 64
      at the default size; oneDNN's direct kernel on CPU, cuDNN on CUDA): the network's own
      operation at its best shape.

    Dividing a step's counted GFLOP by the faster bounds the step from below for any
    implementation in that dtype on this CPU with this many threads. Both are needed: MKL
    picks its code path by CPU vendor and runs AVX2 code on an AMD CPU that has AVX-512,
    where oneDNN's convolution uses AVX-512 (2.2x MKL's speed on such an EPYC), so ``mm``
    alone would put the ceiling below what the network's convolutions already achieve.
    On ``device="cuda"`` both are synchronised; cuDNN's convolutions may use TF32 (torch's
    default for cuDNN) while the float32 ``mm`` does not (torch's default for matmul), so
    on a GPU the figure is a reference, not a strict bound.

    Returns {"gflop_per_s" (the faster), "mm_gflop_per_s", "conv_gflop_per_s", "dtype",
    "size", "threads", "device", "median_s" (of the faster)}.
    """
    import torch
    import torch.nn.functional as F

    from benchmarks.step_timer import synced  # the one CUDA-synchronised call of the benchmarks

    torch_dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}.get(dtype)
    if torch_dtype is None:
        raise ValueError(f"gemm_peak: dtype must be float32, bfloat16 or float16, got {dtype!r}")
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        g = torch.Generator().manual_seed(0)

        def make(*shape: int) -> Any:
            return torch.randn(*shape, generator=g).to(device=device, dtype=torch_dtype)

        a, b = make(size, size), make(size, size)
        side = max(size // 32, 4)
        x, w = make(2, 256, side, side), make(256, 256, 3, 3)
        with torch.no_grad():
            mm = time_repeats(synced(lambda: torch.mm(a, b), device), repeats, warmup=2)
            conv = time_repeats(synced(lambda: F.conv2d(x, w, padding=1), device), repeats, warmup=2)
        used = torch.get_num_threads()
    finally:
        torch.set_num_threads(previous)
    mm_speed = 2 * size**3 / mm["median_s"] / 1e9
    conv_speed = 2 * x.shape[0] * 256 * 256 * 9 * side * side / conv["median_s"] / 1e9
    faster = mm if mm_speed >= conv_speed else conv
    return {"gflop_per_s": max(mm_speed, conv_speed), "mm_gflop_per_s": mm_speed, "conv_gflop_per_s": conv_speed,
            "dtype": dtype, "size": size, "threads": used, "device": device, "median_s": faster["median_s"]}


def t_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the two-sided Student t interval of ``values`` (NaN half-width below 2 values).

    Seeds and scenes are few (2 to 6): the normal quantile 1.96 would call a 2-seed
    difference significant that the t quantile (12.7 at one degree of freedom) does not.
    """
    import math

    from scipy.stats import t

    n = len(values)
    if n == 0:
        raise ValueError("t_interval: no values")
    mean = statistics.fmean(values)
    if n < 2:
        return mean, math.nan
    half = float(t.ppf(0.5 + level / 2, n - 1)) * statistics.stdev(values) / math.sqrt(n)
    return mean, half
