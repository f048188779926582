"""Mixed precision for the networks: which dtype, and an autocast context.

`resolve_precision("auto" | "float32" | "bfloat16" | "float16", device)` gives
the dtype the networks run in:

* "auto" on CPU: bfloat16 when the CPU has AMX-BF16 or AVX512-BF16 (oneDNN
  then runs bfloat16 convolutions and GEMMs natively, 2-3x faster than
  float32 here), float32 otherwise (bfloat16 emulated on older CPUs is slower);
* "auto" on CUDA: bfloat16 where the GPU supports it (Ampere and later),
  float16 otherwise;
* "float32": no autocast; "bfloat16" / "float16": forced (float16 only on CUDA).

`autocast(device, precision)` is the matching `torch.autocast` context (a
no-op for float32). Only the networks run inside it: callers cast the network
outputs to float32 (`to_float32`) before the warp and the losses, where
bfloat16's 8-bit mantissa would cost accuracy (a pixel coordinate of 500 has
a resolution of 2 px in bfloat16).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator, Mapping
from typing import Any, Literal

import torch
from torch import Tensor

__all__ = ["PRECISIONS", "cpu_flags", "cpu_has_bf16", "resolve_precision", "autocast", "to_float32"]

_WHERE = "fdn/nn/precision.py"

Precision = Literal["auto", "float32", "bfloat16", "float16"]
PRECISIONS: tuple[str, ...] = ("auto", "float32", "bfloat16", "float16")


def cpu_flags(cpuinfo: str | None = None) -> frozenset[str]:
    """The flags of the first processor in a /proc/cpuinfo text (this machine's when None; empty where
    there is none, e.g. not Linux)."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8") as f:
                cpuinfo = f.read()
        except OSError:
            return frozenset()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


@functools.lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """True when the CPU executes bfloat16 natively (AMX-BF16 or AVX512-BF16 in /proc/cpuinfo flags);
    False where they cannot be read (float32 is the safe default)."""
    return bool(cpu_flags() & {"amx_bf16", "avx512_bf16"})


def resolve_precision(precision: str, device: torch.device | str) -> torch.dtype:
    """Compute dtype of the networks for `precision` on `device` (see the module docstring).

    Raises ValueError naming the value for an unknown precision or float16 on CPU.
    """
    device = torch.device(device)
    if precision not in PRECISIONS:
        raise ValueError(f"{_WHERE}: precision must be one of {', '.join(PRECISIONS)}; got {precision!r}")
    if precision == "float32":
        return torch.float32
    if device.type == "cuda":
        if precision == "auto":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.bfloat16 if precision == "bfloat16" else torch.float16
    if device.type != "cpu":
        return torch.float32 if precision == "auto" else _dtype(precision)
    if precision == "float16":
        raise ValueError(f"{_WHERE}: precision 'float16' is for CUDA; on CPU use 'bfloat16' or 'auto'")
    if precision == "auto":
        return torch.bfloat16 if cpu_has_bf16() else torch.float32
    return torch.bfloat16


def _dtype(name: str) -> torch.dtype:
    return {"bfloat16": torch.bfloat16, "float16": torch.float16}[name]


@contextlib.contextmanager
def autocast(device: torch.device | str, precision: str | torch.dtype = "auto") -> Iterator[torch.dtype]:
    """`torch.autocast` for the resolved precision (nothing for float32); yields the dtype.

    Usage::

        with autocast(device, cfg.train.precision):
            outputs = net(images)
        outputs = to_float32(outputs)
    """
    device = torch.device(device)
    dtype = precision if isinstance(precision, torch.dtype) else resolve_precision(precision, device)
    if dtype == torch.float32:
        yield dtype
        return
    with torch.autocast(device.type, dtype=dtype):
        yield dtype


def to_float32(value: Any) -> Any:
    """Cast floating tensors (in a tensor, dict, list or tuple, nested) to float32; the rest is returned as is."""
    if isinstance(value, Tensor):
        return value.float() if value.is_floating_point() and value.dtype != torch.float64 else value
    if isinstance(value, Mapping):
        return {k: to_float32(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return tuple(to_float32(v) for v in value)
    if isinstance(value, list):
        return [to_float32(v) for v in value]
    return value
