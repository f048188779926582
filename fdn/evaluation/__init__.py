"""Measurement: metrics, baselines, held-out validation, learning curves and the evaluation protocols."""
