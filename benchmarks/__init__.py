"""Regression benchmarks; each module writes benchmarks/results/<name>.json."""

import fdn  # noqa: F401  first, before any benchmark imports torch: fdn sets torch's allocator environment
