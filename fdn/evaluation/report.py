"""The evaluation reports: the metric columns, the paper's rows, the baselines' rows and every Markdown table.

One home for what the reports print: :data:`COLUMN_TITLES` (the paper's column
order, the keys of fdn.evaluation.metrics.METRIC_NAMES), :data:`PAPER_WOODSCAPE`
(paper Table 1) and :data:`PAPER_KITTI` (the pinhole variant on the Eigen split),
the rows of the image-blind baselines (fdn.evaluation.baselines), and the tables:

* :func:`metrics_markdown`: ``fdn eval`` (and its release variant), our rows per
  cap beside the paper's WoodScape rows and the baselines;
* :func:`kitti_markdown`: a KITTI test split, the paper's row beside ``eigen`` only;
* :func:`accumulator_markdown`: one MetricAccumulator, per cap and aggregate;
* :func:`comparison_markdown`: several methods at one cap (the demo, the benchmarks).
"""

from __future__ import annotations

from typing import Any, Iterable

from fdn.evaluation.bands import BAND_FAMILIES, band_label, band_verdicts
from fdn.evaluation.baselines import BASELINE_NAMES
from fdn.evaluation.kitti_eigen import MAX_DEPTH, MIN_DEPTH
from fdn.evaluation.metrics import METRIC_NAMES, MetricAccumulator

__all__ = [
    "COLUMN_TITLES",
    "PAPER_KITTI",
    "PAPER_WOODSCAPE",
    "accumulator_markdown",
    "bands_markdown",
    "baseline_rows",
    "comparison_markdown",
    "kitti_markdown",
    "metrics_markdown",
]

#: Column titles of METRIC_NAMES, the paper's order.
COLUMN_TITLES: tuple[str, ...] = ("Abs Rel", "Sq Rel", "RMSE", "RMSE log", "δ<1.25", "δ<1.25²", "δ<1.25³")
#: FisheyeDistanceNet on WoodScape, paper Table 1 (for reference in reports).
PAPER_WOODSCAPE: dict[str, dict[str, float]] = {
    "80": {"abs_rel": 0.167, "sq_rel": 1.108, "rmse": 3.814, "rmse_log": 0.216, "a1": 0.794, "a2": 0.953, "a3": 0.972},
    "40": {"abs_rel": 0.152, "sq_rel": 0.768, "rmse": 2.723, "rmse_log": 0.210, "a1": 0.812, "a2": 0.954, "a3": 0.974},
    "30": {"abs_rel": 0.149, "sq_rel": 0.613, "rmse": 2.402, "rmse_log": 0.204, "a1": 0.810, "a2": 0.957, "a3": 0.976},
}
#: The pinhole variant on KITTI: Eigen split, 697 images, Velodyne ground truth, 640x192,
#: median scaling, 80 m cap (no other metric is quoted).
PAPER_KITTI: dict[str, Any] = {"split": "eigen", "images": 697, "80": {"abs_rel": 0.117, "rmse": 4.739}}


def _cells(m: dict[str, float] | None, digits: int = 3) -> list[str]:
    """The metric cells of a row, a dash for a missing row or metric."""
    if m is None:
        return ["–"] * len(METRIC_NAMES)
    return [f"{m[k]:.{digits}f}" if k in m else "–" for k in METRIC_NAMES]


def _header(*first: str) -> list[str]:
    head = [*first, *COLUMN_TITLES]
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]


def baseline_rows(baselines: dict[str, Any], images: int | str = "") -> list[str]:
    """Rows ``| name | cap m | images | metrics... |`` (:func:`metrics_markdown`'s layout) for both baselines."""
    rows = []
    for key, title in BASELINE_NAMES.items():
        for cap, m in baselines[key]["metrics"].items():
            rows.append(f"| {title} | {cap} m | {baselines[key]['frames'] if images == '' else images} | "
                        + " | ".join(_cells(m)) + " |")  # fmt: skip
    return rows


def metrics_markdown(results: dict[str, Any], title: str = "This checkpoint", curve: bool = True) -> str:
    """A Markdown table in the paper's column order: our rows per cap beside the paper's WoodScape rows.

    ``curve``: end with the learning-curve picture (a link relative to the evaluation folder).
    """
    lines = _header("Method", "Cap", "Images")
    for cap, entry in results["caps"].items():
        lines.append(f"| {title} | {cap} m | {entry['images']} | " + " | ".join(_cells(entry.get("mean"))) + " |")
    if results.get("quantity") == "depth":
        # The paper's KITTI row is the eigen split (697 images, Velodyne): comparable only there (fdn.evaluation.kitti_eigen).
        lines.append("\nThe paper's KITTI figures (eigen split, 697 images, Velodyne ground truth) are not comparable "
                     "with these folders; evaluate that split with `fdn eval --kitti-split eigen` (fdn/evaluation/kitti_eigen.py).")
    else:
        for cap, m in PAPER_WOODSCAPE.items():
            lines.append(f"| Paper (WoodScape) | {cap} m | 697 | " + " | ".join(_cells(m)) + " |")
    if results.get("baselines"):  # image-blind rows (fdn.evaluation.baselines): what a model must beat
        lines += baseline_rows(results["baselines"])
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
    if results.get("bands"):
        extra += "\n" + bands_markdown(results["bands"], base, title)
    if curve and results.get("curve_png"):
        extra += f"\n![learning curve]({results['curve_png']})\n"
    return "\n".join(lines) + "\n" + extra


def bands_markdown(bands: dict[str, Any], baselines: dict[str, Any] | None = None, title: str = "This checkpoint") -> str:
    """The error per band (fdn.evaluation.bands): pooled Abs Rel, d<1.25 and bias (geometric mean of pred / gt)
    of the model and Abs Rel of each baseline, with the verdict "beats the prior" per band (bands without
    pixels are left out)."""
    names = [key for key in BASELINE_NAMES if baselines and baselines.get(key, {}).get("bands")]
    head = ["Band", "Pixels", f"{title} Abs Rel", "δ<1.25", "pred/gt", *(f"{BASELINE_NAMES[k]} Abs Rel" for k in names)]
    verdicts = band_verdicts(bands, baselines["prior"]["bands"]) if "prior" in names else None
    if verdicts is not None:
        head.append("Beats the prior")
    lines = [f"Error by band at {bands['cap']:g} m (pooled over the band's pixels):", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]  # fmt: skip
    for kind, key in BAND_FAMILIES.items():
        for k, b in enumerate(bands.get(kind, [])):
            if not b["pixels"]:
                continue
            bias = b.get("bias")  # None: a record from before bands had it
            cells = [band_label(kind, b[key]), f"{100 * b['fraction']:.0f}%", f"{b['abs_rel']:.3f}", f"{b['a1']:.3f}",
                     "–" if bias is None else f"{bias:.2f}"]  # fmt: skip
            for name in names:
                refs = baselines[name]["bands"].get(kind, [])  # a baseline from before the kind existed: none
                ref = refs[k] if k < len(refs) else {"abs_rel": None}
                cells.append("–" if ref["abs_rel"] is None else f"{ref['abs_rel']:.3f}")
            if verdicts is not None:
                v = verdicts[kind][k] if k < len(verdicts[kind]) else None
                cells.append("–" if v is None else ("yes" if v else "no"))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def kitti_markdown(results: dict[str, Any], title: str = "This checkpoint") -> str:
    """The table of a KITTI test split (fdn.evaluation.kitti_eigen); the paper's row only beside ``eigen``."""
    split, n, std = results["split"], results["images"], results["standard_images"]
    lines = _header("Method", "Split (ground truth)", "Images")
    lines.append(f"| {title} | {split} ({results['ground_truth']}) | {n} | " + " | ".join(_cells(results["metrics"])) + " |")
    notes = [f"Split `{split}`: {n} images evaluated of {results['listed']} listed (standard size {std}); "
             f"per-image median scaling (median ratio {results['scale_median']:.3f}, std {results['scale_std']:.3f}), "
             f"depth clamped to [{MIN_DEPTH:g}, {MAX_DEPTH:g}] m, means over images."]  # fmt: skip
    if split == PAPER_KITTI["split"]:
        p = PAPER_KITTI
        lines.append(f"| Paper (FisheyeDistanceNet, pinhole) | eigen (Velodyne) | {p['images']} | "
                     + " | ".join(_cells(p["80"])) + " |")  # fmt: skip
        if n != p["images"]:
            notes.append(f"The paper's row is on all {p['images']} images; this result is on {n}: not the same set.")
    else:
        notes.append("The paper reports KITTI only on the eigen split (697 images, Velodyne ground truth); "
                     "no paper figure is comparable to this split.")  # fmt: skip
    return "\n".join(lines) + "\n\n" + "\n".join(notes) + "\n"


def accumulator_markdown(acc: MetricAccumulator, aggregates: Iterable[str] = ("mean", "pooled"), digits: int = 3) -> str:
    """One row per cap and aggregate of ``acc``, the paper's column order."""
    aggregates = tuple(aggregates)
    for agg in aggregates:
        if agg not in ("mean", "pooled"):
            raise ValueError(f"fdn.evaluation.report.accumulator_markdown: aggregate must be 'mean' or 'pooled', got {agg!r}")
    res = acc.results()
    lines = _header("Cap", "Aggregate", "Images")
    for cap in acc.caps:
        for agg in aggregates:
            lines.append(f"| {cap:g} m | {agg} | {res[cap]['images']} | " + " | ".join(_cells(res[cap][agg], digits)) + " |")
    return "\n".join(lines) + "\n"


def comparison_markdown(
    rows: "dict[str, dict[str, float] | None]",
    reference: str | None = None,
    extra: "dict[str, dict[str, str]] | None" = None,
    digits: int = 3,
) -> str:
    """Markdown table of several methods at one cap, the paper's column order.

    rows: {method: metrics (``distance_metrics`` keys) or None (a dash row)}, in order.
    reference: the row others are compared with (the image-blind prior): a last
    column says whether each row's Abs Rel beats it ("yes" / "no"; "reference").
    extra: {method: {column: text}} for additional columns (e.g. steps, scale ratio),
    columns in first-seen order.
    """
    extra = extra or {}
    columns: list[str] = []
    for cells in extra.values():
        columns += [c for c in cells if c not in columns]
    head = ["Method", *COLUMN_TITLES, *columns]
    ref = rows.get(reference) if reference is not None else None
    if reference is not None:
        head.append("Beats the prior")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in rows.items():
        cells = [name, *_cells(m, digits), *(extra.get(name, {}).get(c, "") for c in columns)]
        if reference is not None:
            if name == reference:
                cells.append("(reference)")
            elif m is None or ref is None:
                cells.append("–")
            else:
                cells.append("yes" if m["abs_rel"] < ref["abs_rel"] else "no")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
