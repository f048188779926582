"""FisheyeDistanceNet: self-supervised scale-aware distance estimation on fisheye cameras.

The method lives here (camera models, poses, view synthesis, losses, networks,
training, evaluation, inference); the rendered ground-truth harness lives in the
``synth`` package, which imports ``fdn`` and never the reverse.
"""

__version__ = "0.1.0"
