"""The evaluation report: the paper's rows and the Markdown table of fdn eval (and its release variant).

:data:`PAPER_WOODSCAPE` (paper Table 1) and :data:`PAPER_KITTI` are what the reports
put beside a checkpoint's rows; :func:`metrics_markdown` writes the table in the
paper's column order, with the image-blind baselines (fdn.evaluation.baselines).
"""

from __future__ import annotations

from typing import Any

from fdn.evaluation.baselines import markdown_rows
from fdn.evaluation.metrics import METRIC_NAMES

__all__ = ["PAPER_KITTI", "PAPER_WOODSCAPE", "metrics_markdown"]

#: FisheyeDistanceNet on WoodScape, paper Table 1 (for reference in reports).
PAPER_WOODSCAPE: dict[str, dict[str, float]] = {
    "80": {"abs_rel": 0.167, "sq_rel": 1.108, "rmse": 3.814, "rmse_log": 0.216, "a1": 0.794, "a2": 0.953, "a3": 0.972},
    "40": {"abs_rel": 0.152, "sq_rel": 0.768, "rmse": 2.723, "rmse_log": 0.210, "a1": 0.812, "a2": 0.954, "a3": 0.974},
    "30": {"abs_rel": 0.149, "sq_rel": 0.613, "rmse": 2.402, "rmse_log": 0.204, "a1": 0.810, "a2": 0.957, "a3": 0.976},
}
#: The pinhole variant on KITTI Eigen (640x192, median scaling, 80 m cap), as the paper quotes it.
PAPER_KITTI: dict[str, dict[str, float]] = {"80": {"abs_rel": 0.117, "rmse": 4.739}}
_TITLES = ("Abs Rel", "Sq Rel", "RMSE", "RMSE log", "δ<1.25", "δ<1.25²", "δ<1.25³")


def metrics_markdown(results: dict[str, Any], title: str = "This checkpoint", curve: bool = True) -> str:
    """A Markdown table in the paper's column order: our rows per cap beside the paper's WoodScape rows.

    ``curve``: end with the learning-curve picture (a link relative to the evaluation folder).
    """
    lines = [
        "| Method | Cap | Images | " + " | ".join(_TITLES) + " |",
        "|---|---|---|" + "---|" * len(_TITLES),
    ]
    for cap, entry in results["caps"].items():
        m = entry.get("mean")
        values = ["–"] * len(METRIC_NAMES) if m is None else [f"{m[k]:.3f}" for k in METRIC_NAMES]
        lines.append(f"| {title} | {cap} m | {entry['images']} | " + " | ".join(values) + " |")
    if results.get("quantity") == "depth":
        # The paper's KITTI row is the eigen split (697 images, Velodyne): comparable only there (fdn.evaluation.kitti_eigen).
        lines.append("\nThe paper's KITTI figures (eigen split, 697 images, Velodyne ground truth) are not comparable "
                     "with these folders; evaluate that split with `fdn eval --kitti-split eigen` (fdn/evaluation/kitti_eigen.py).")
    else:
        for cap, m in PAPER_WOODSCAPE.items():
            lines.append(f"| Paper (WoodScape) | {cap} m | 697 | " + " | ".join(f"{m[k]:.3f}" for k in METRIC_NAMES) + " |")
    if results.get("baselines"):  # image-blind rows (fdn.evaluation.baselines): what a model must beat
        lines += markdown_rows(results["baselines"])
    scale = "–" if results["scale_ratio"] is None else f"{results['scale_ratio']:.3f}"
    extra = (f"\nScale check median(gt / pred): {scale} "
             f"(1 = metric); {results['frames']} frames, {results.get('quantity', 'distance')} compared at "
             f"{results['compare_at']} resolution"
             f"{', median scaling' if results['median_scaling'] else ', no median scaling'}"
             f"{', Eigen crop' if results.get('eigen_crop') else ''}.\n")  # fmt: skip
    base = results.get("baselines")
    m40 = results["caps"].get("40", {}).get("mean")
    if base and m40 and base["prior"]["metrics"].get("40"):
        prior = base["prior"]["metrics"]["40"]["abs_rel"]
        extra += (f"\nAt 40 m this checkpoint {'beats' if m40['abs_rel'] < prior else 'does not beat'} the "
                  f"image-blind per-pixel prior (Abs Rel {m40['abs_rel']:.3f} vs {prior:.3f}).\n")
    if curve and results.get("curve_png"):
        extra += f"\n![learning curve]({results['curve_png']})\n"
    return "\n".join(lines) + "\n" + extra
