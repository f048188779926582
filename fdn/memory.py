"""Memory estimates before big allocations: refuse in one line what would run the machine out of memory.

A job whose size the user chooses (``fdn synth render --size``, ``fdn camera`` on a
calibration of any size) estimates its peak memory from the size before it allocates
or writes anything and compares it with a limit: ``--max-memory-gb`` where the command
has it, else the environment variable ``FDN_MAX_MEMORY_GB``, else 75 % of the memory
this process may use (the smaller of MemTotal in /proc/meminfo, or
``os.sysconf`` pages elsewhere, and a cgroup v2 ``memory.max``). Above it,
:class:`MemoryLimitError` says the estimate, the limit and how to raise it; the
estimates are per-pixel costs measured on the renderer and fdn camera (their callers
document them), meant to tell 100000x100000 from 4000x3000, not to budget to the byte.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from fdn.errors import UserError

__all__ = ["DEFAULT_FRACTION", "ENV_VAR", "MemoryLimitError", "check_memory", "memory_limit", "physical_memory"]

ENV_VAR = "FDN_MAX_MEMORY_GB"
DEFAULT_FRACTION = 0.75  # of the usable memory: room for the OS, the page cache and the estimate's slack
GB = 1e9


class MemoryLimitError(UserError):
    """A job's estimated memory is above the limit; the message names the size, the estimate and the limit."""


def physical_memory() -> int | None:
    """Bytes of memory this process may use: MemTotal (or sysconf), capped by a cgroup v2 memory.max; None if unknown."""
    total = None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    total = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError):
        pass
    if total is None:
        try:
            total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            total = None
    try:  # a container's limit is what an allocation meets first
        text = Path("/sys/fs/cgroup/memory.max").read_text(encoding="ascii").strip()
        if text.isdigit():
            total = min(total, int(text)) if total is not None else int(text)
    except OSError:
        pass
    return total


def memory_limit(max_memory_gb: float | None = None) -> tuple[float, str]:
    """(limit in bytes, where it comes from): ``max_memory_gb``, else $FDN_MAX_MEMORY_GB, else 75 % of memory.

    A bad value of the variable is a UserError naming it; no known memory size gives no limit (inf).
    """
    if max_memory_gb is not None:
        if not (math.isfinite(max_memory_gb) and max_memory_gb > 0):
            raise UserError(f"--max-memory-gb must be a positive number of GB, got {max_memory_gb}")
        return max_memory_gb * GB, "--max-memory-gb"
    text = os.environ.get(ENV_VAR)
    if text is not None and text.strip():
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"environment variable {ENV_VAR}={text!r}: must be a positive number of GB")
        return value * GB, ENV_VAR
    total = physical_memory()
    if total is None:
        return math.inf, "no memory size known"
    return DEFAULT_FRACTION * total, f"{DEFAULT_FRACTION:.0%} of this machine's {total / GB:.1f} GB"


def check_memory(estimate: float, what: str, max_memory_gb: float | None = None, option: bool = True) -> None:
    """MemoryLimitError when ``estimate`` bytes exceed :func:`memory_limit` ``(max_memory_gb)``.

    ``what`` names the job and its size ("fdn synth render --size 100000x100000"); ``option``:
    whether the command has ``--max-memory-gb`` (the message offers what the user can raise).
    """
    limit, source = memory_limit(max_memory_gb)
    if estimate <= limit:
        return
    raise_it = f"--max-memory-gb or {ENV_VAR}" if option else ENV_VAR
    raise MemoryLimitError(f"{what}: needs about {estimate / GB:.1f} GB of memory, more than the limit of "
                           f"{limit / GB:.1f} GB ({source}); choose a smaller size, or raise the limit with "
                           f"{raise_it} if the machine has the memory")  # fmt: skip
