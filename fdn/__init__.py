"""FisheyeDistanceNet: self-supervised scale-aware distance estimation on fisheye cameras.

The method lives here (camera models, poses, view synthesis, losses, networks,
training, evaluation, inference); the rendered ground-truth harness lives in the
``synth`` package, which imports ``fdn`` and never the reverse.
"""

import os as _os

__version__ = "0.1.0"

# Transparent huge pages for torch's CPU tensors of 2 MB and more (torch's own switch,
# c10's THP_MEM_ALLOC_ENABLE): a training step allocates gigabytes of fresh activations
# and deformable-convolution columns, and with 4 KB pages the kernel's page faults cost
# as much as some of the matrix products that fill them (benchmarks/bench_train.py:
# 13% off the deformable training step, 3% off the plain one, on a 2-core EPYC). Torch
# reads it once, at its first allocation, so this only takes effect when fdn is imported
# before torch (the fdn command and every fdn module are); a value the user set is kept.
HUGE_PAGES_DEFAULTED = "THP_MEM_ALLOC_ENABLE" not in _os.environ
_os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
