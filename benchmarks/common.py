"""What every benchmark records: the commit, the machine, medians, atomic JSON.

Each benchmark writes ``benchmarks/results/<name>.json`` with at least
``{"commit": commit(), "machine": machine(), "results": {...}}``.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any, Callable

from fdn.atomic import write_json

__all__ = ["ROOT", "RESULTS", "commit", "machine", "write_json", "time_repeats"]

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


def machine() -> dict[str, Any]:
    """Platform, Python, CPU model and count, numpy / torch versions and threads, CUDA device, 1-min load."""
    import numpy as np
    import torch

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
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
    return {"median_s": statistics.median(wall), "min_s": min(wall), "median_cpu_s": statistics.median(cpu),
            "times": wall, "repeats": repeats}  # fmt: skip
