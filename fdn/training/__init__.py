"""Training: the scale-aware self-supervised Trainer and its data-parallel variant."""
