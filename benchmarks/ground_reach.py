"""How far loss.ground_bound can reach: the road plane's bound against the true distance.

``loss.ground_bound`` (fdn.objective.losses.ground_bound) penalises a prediction beyond
t(p), the distance along pixel p's ray to the plane under the road
(fdn.geometry.ground). It can only correct a pixel whose prediction is farther than t(p), so
its reach on a band is the distribution of t(p) / D(p) there (D the true distance): at or
above the horizon t is infinite and the term says nothing; a pixel predicted k times too far
is corrected only where t / D < k. This measures that ratio on the benchmark's test scenes
(``python -m benchmarks.absrel``'s data, rendered if missing), every frame, for the moving
objects (the renders' motion masks) and the static scene, and records
benchmarks/results/ground_reach.json:

    python -m benchmarks.ground_reach [--margin 0.1] [--data full]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.absrel import DATASETS, render
from benchmarks.common import RESULTS, commit, machine, write_json
from fdn.geometry.ground import ground_distance
from fdn.sources.dataset import DatasetFolder
from fdn.sources.woodscape import SequenceFolder

#: prediction / truth factors whose reach is counted: the moving objects' bias is 1.7-1.9 at 250 steps
FACTORS = (1.25, 1.8, 2.5)


def bound_ratios(limit: np.ndarray, distance: np.ndarray, where: np.ndarray, max_distance: float) -> np.ndarray:
    """t / D of the pixels in ``where`` with ground truth in (0, max_distance]: [N], inf where unbounded.

    limit, distance, where: [H, W] (the bound t, the true distance D, a boolean selection).
    """
    keep = where & (distance > 0) & (distance <= max_distance)
    return limit[keep] / distance[keep]


def summarise(ratios: np.ndarray) -> dict[str, Any]:
    """The reach of the bound over a band's t / D ratios: the unbounded share, the share below each factor of
    FACTORS (the share a prediction that many times too far would be corrected on) and the finite quantiles."""
    if ratios.size == 0:
        return {"pixels": 0}
    finite = ratios[np.isfinite(ratios)]
    quantiles = np.quantile(finite, [0.1, 0.5, 0.9]).round(3).tolist() if finite.size else None
    return {"pixels": int(ratios.size), "unbounded": float(np.isinf(ratios).mean()),
            "below": {str(k): float((ratios < k).mean()) for k in FACTORS},
            "finite_quantiles_10_50_90": quantiles}  # fmt: skip


def measure(dataset: Path, margin_m: float, max_distance: float = 40.0) -> dict[str, Any]:
    """{"moving": summary, "static": summary, "scenes": n, "frames": n} over the test split of ``dataset``."""
    folders = DatasetFolder(dataset).sequences("test")
    bands: dict[str, list[np.ndarray]] = {"moving": [], "static": []}
    frames = 0
    for folder in folders:
        seq = SequenceFolder(folder)
        limit = ground_distance(seq.camera, plane_height_m=-margin_m, dtype=torch.float64).numpy()
        for i in seq.frames:
            distance, moving = seq.distance(i), seq.dynamic(i)
            bands["moving"].append(bound_ratios(limit, distance, moving, max_distance))
            bands["static"].append(bound_ratios(limit, distance, ~moving, max_distance))
            frames += 1
    out: dict[str, Any] = {k: summarise(np.concatenate(v)) for k, v in bands.items()}
    out.update(scenes=len(folders), frames=frames)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--margin", type=float, default=0.1, help="the plane's depth under the road, metres "
                                                                  "(loss.ground_margin_m; default 0.1)")
    parser.add_argument("--data", choices=sorted(DATASETS), default="full", help="the benchmark's data set")
    args = parser.parse_args(argv)
    dataset = render(args.data)
    record = {"commit": commit(), "machine": machine(), "dataset": DATASETS[args.data], "margin_m": args.margin,
              "max_distance_m": 40.0, **measure(dataset, args.margin)}  # fmt: skip
    for band in ("moving", "static"):
        s = record[band]
        print(f"{band}: {s['pixels']} px, unbounded {s['unbounded']:.3f}, "
              + ", ".join(f"t/D < {k}: {v:.3f}" for k, v in s["below"].items()))
    print(f"wrote {write_json(RESULTS / 'ground_reach.json', record)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
