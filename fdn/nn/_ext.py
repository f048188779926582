"""Build and load fdn's C++ CPU kernels (fdn/nn/csrc).

`python -m fdn.nn.build` compiles fdn/nn/csrc/*.cpp with g++ against the
installed torch into fdn/nn/_build/ (scripts/setup.sh runs it, so `make setup`
builds it); `load()` loads a build that matches the current sources and torch
version and registers ``torch.ops.fdn.deform_conv2d_forward`` (+ backward), the
deformable convolution's gather fused with its GEMM (``deform_im2col``: the gather
alone), ``torch.ops.fdn.fisheye_pixel_rays``,
fdn.geometry.camera's per-pixel ray table, ``torch.ops.fdn.photometric_error``
(+ backward), the objective's per-pixel error of Eq. (8) (fdn.objective.losses), and
``torch.ops.fdn.max_pool3x3s2`` (+ backward), the ResNet stem's pooling (fdn.nn.pool), and
``torch.ops.fdn.elu_``, the decoder's activation (fdn.nn.activation).
Anything missing (no compiler, a stale or absent build, a non-CPU torch
without the headers) leaves the pure-torch path in place: `load()` returns
False and `why_unavailable()` says why, once, in one line.

No ninja or pybind11: the library holds only TORCH_LIBRARY registrations, so a
single g++ command links it against libtorch (about a minute on 2 cores).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import sysconfig
from collections.abc import Iterator
from pathlib import Path

import torch

__all__ = ["SOURCES", "FLAGS", "BUILD_DIR", "library_path", "build", "load", "available", "why_unavailable", "disabled",
           "tracing"]

SOURCES = tuple(Path(__file__).resolve().parent / "csrc" / name
                for name in ("deform_im2col.cpp", "fisheye_rays.cpp", "photometric.cpp", "max_pool.cpp", "elu.cpp"))
BUILD_DIR = Path(__file__).resolve().parent / "_build"
_DISABLE_ENV = "FDN_DISABLE_CPP_EXT"

_state: dict[str, object] = {"loaded": None, "why": ""}


# -fno-math-errno -fno-trapping-math: sqrt need not set errno and floating-point
# operations are not treated as traps (nothing here reads errno or the FP exception
# flags). Neither changes a result (unlike -ffast-math: no reassociation, no FMA
# contraction under -std=c++17, NaN and inf kept), and together they let g++ vectorise
# loops with sqrt and selections (fisheye_rays.cpp's row loops stay scalar without them).
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-fopenmp", "-fno-math-errno", "-fno-trapping-math", "-DNDEBUG")


def library_path() -> Path:
    """The shared library for these sources, flags and torch version (a hash of all three names it)."""
    payload = b"".join(p.read_bytes() for p in SOURCES) + " ".join(FLAGS).encode() + torch.__version__.encode()
    digest = hashlib.sha256(payload).hexdigest()[:12]
    return BUILD_DIR / f"fdn_deform_cpu_{digest}.so"


def _compile_command(out: Path) -> list[str]:
    from torch.utils.cpp_extension import include_paths, library_paths

    cxx = os.environ.get("CXX", "g++")
    if shutil.which(cxx) is None:
        raise RuntimeError(f"no C++ compiler ({cxx!r} not found)")
    abi = int(torch._C._GLIBCXX_USE_CXX11_ABI)
    cmd = [cxx, *FLAGS, f"-D_GLIBCXX_USE_CXX11_ABI={abi}"]
    # -march=native: the library is built on the machine that runs it (setup.sh);
    # it lets g++ vectorise the channel loops with the CPU's widest registers.
    if os.environ.get("FDN_EXT_PORTABLE") != "1":
        cmd.append("-march=native")
    for inc in include_paths():
        cmd += ["-isystem", inc]
    cmd += ["-isystem", sysconfig.get_paths()["include"]]
    cmd += [*map(str, SOURCES), "-o", str(out)]
    for lib in library_paths():
        cmd += [f"-L{lib}", f"-Wl,-rpath,{lib}"]
    cmd += ["-lc10", "-ltorch_cpu"]
    return cmd


def build(verbose: bool = False) -> Path:
    """Compile the kernel into BUILD_DIR (atomically: a failed build leaves nothing). Returns the library path."""
    out = library_path()
    if out.exists():
        return out
    BUILD_DIR.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".tmp{os.getpid()}.so")
    cmd = _compile_command(tmp)
    if verbose:
        print(" ".join(cmd), flush=True)
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tmp.unlink(missing_ok=True)
        tail = "\n".join(proc.stderr.strip().splitlines()[-20:])
        raise RuntimeError(f"compiling {', '.join(p.name for p in SOURCES)} failed:\n{tail}")
    os.replace(tmp, out)
    for stale in BUILD_DIR.glob("fdn_deform_cpu_*.so"):  # earlier sources or torch versions
        if stale != out:
            stale.unlink(missing_ok=True)
    return out


def load() -> bool:
    """Load the built kernel once; False (and `why_unavailable()`) when it is not there."""
    if _state["loaded"] is not None:
        return bool(_state["loaded"])
    if os.environ.get(_DISABLE_ENV) == "1":
        _state.update(loaded=False, why=f"disabled by {_DISABLE_ENV}=1")
        return False
    if hasattr(torch.ops, "fdn") and hasattr(torch.ops.fdn, "deform_im2col"):
        _state.update(loaded=True)
        return True
    try:
        path = library_path()
        if not path.exists():
            raise FileNotFoundError(f"{path.name} is not built (run `make setup` or `python -m fdn.nn.build`)")
        torch.ops.load_library(str(path))
        _state.update(loaded=True)
    except Exception as exc:  # any failure means: use the pure-torch path
        _state.update(loaded=False, why=f"{type(exc).__name__}: {exc}".splitlines()[0])
    return bool(_state["loaded"])


def available() -> bool:
    """Whether torch.ops.fdn.deform_im2col can be used (loads on first call)."""
    return load()


def why_unavailable() -> str:
    """One line: why the C++ kernel is not in use ("" when it is)."""
    load()
    return str(_state["why"])


def tracing() -> bool:
    """Whether torch is tracing, scripting or exporting to ONNX: the networks then take their plain
    torch operations (the C++ kernels and fdn's own autograd functions do not trace)."""
    return torch.jit.is_tracing() or torch.jit.is_scripting() or torch.onnx.is_in_onnx_export()


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within the block fdn uses its pure-torch paths (benchmarks time both in one run)."""
    load()
    saved = dict(_state)
    _state.update(loaded=False, why="disabled by fdn.nn._ext.disabled()")
    try:
        yield
    finally:
        _state.clear()
        _state.update(saved)
