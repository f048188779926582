"""Where the error is: Abs Rel and d<1.25 per band of distance, of image rows and of incidence angle.

A fisheye model can beat an image-blind map on average and lose to it where fisheye is
hard: far away, and at large angles of incidence theta near the rim of the image, where
the resolution per degree is lowest and the deformable layers are meant to help. The
bands say where:

* ``by_distance``: ground-truth distance in [edges[i], edges[i+1]) metres (the last band
  closed at the cap), default 0-5, 5-10, 10-20, 20-40 m;
* ``by_rows``: horizontal thirds of the compared image, top to bottom;
* ``by_theta``: the pixel's angle of incidence in [edges[i], edges[i+1]) degrees,
  default 0-30, 30-60, 60-90 and 90-180 (beyond the hemisphere: fisheye only). Frames
  without a theta map (None) do not count in these bands.
* ``by_motion``: the static scene and the moving objects (a sequence's ``dynamic/`` mask,
  the WoodScape schema's motion mask). The method's photometric objective assumes a
  static world; a car moving with the camera explains its pixels best at a far
  distance, so its error is of another kind and the two are reported apart. Frames
  without a motion mask (None) do not count in these bands.
* ``static_by_distance``, ``static_by_theta``: the distance and incidence bands of the static
  scene alone (frames with a motion mask only): the bands where the method's static-world
  assumption holds, so a verdict there is about the method, not about the moving objects.

Every band is pooled over its pixels (a band is a set of pixels, not a mean of
per-image means), with pixels selected as fdn.evaluation.metrics selects them
(ground truth in (min_distance, cap], ``valid``) and predictions clamped to
[min_distance, cap]. ``fraction`` is a band's share of the evaluated pixels; ``bias`` the
geometric mean of prediction / ground truth over the band (1: unbiased, 0.5: predicted at
half the distance on the typical pixel), which says the direction of an error Abs Rel hides.
:func:`band_verdicts` says, per band, whether a model beats a reference (the prior).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from fdn.evaluation.metrics import _match, _to_bool, _to_numpy, evaluation_mask
from fdn.viz import theta_map

__all__ = ["BAND_FAMILIES", "DISTANCE_EDGES", "MOTION_BANDS", "MOTION_LABELS", "THETA_EDGES", "BandAccumulator", "band_label",
           "band_verdicts", "camera_view", "error_breakdown", "theta_degrees"]

#: Default distance bands (metres) and incidence-angle bands (degrees).
DISTANCE_EDGES: tuple[float, ...] = (0.0, 5.0, 10.0, 20.0, 40.0)
THETA_EDGES: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0, 180.0)
#: Every band family of :meth:`BandAccumulator.results`, in report order, with the key of its bands' span.
BAND_FAMILIES: dict[str, str] = {"by_distance": "range", "by_rows": "rows", "by_theta": "theta_deg", "by_motion": "motion",
                                 "static_by_distance": "range", "static_by_theta": "theta_deg"}  # fmt: skip
#: The two bands of ``by_motion``, in order (index 0: not in the motion mask).
MOTION_BANDS: tuple[str, ...] = ("static", "moving")
#: How tables name them (fdn.evaluation.report, benchmarks.absrel).
MOTION_LABELS: dict[str, str] = {"static": "static scene", "moving": "moving objects"}


def band_label(kind: str, span: Any) -> str:
    """How tables name a band of family ``kind`` (:data:`BAND_FAMILIES`): "0-5 m", "θ 30-60°", "rows middle third",
    "static scene", "static 0-5 m", ...; ``span`` as the band records it."""
    if kind.startswith("static_"):
        return "static " + band_label(kind[len("static_"):], span)
    if kind == "by_motion":
        return MOTION_LABELS.get(span, str(span))
    lo, hi = span
    if kind == "by_distance":
        return f"{lo:g}-{hi:g} m"
    if kind == "by_rows":
        names = {(0.0, 1 / 3): "top third", (1 / 3, 2 / 3): "middle third", (2 / 3, 1.0): "bottom third"}
        return "rows " + next((n for (a, b), n in names.items() if abs(a - lo) < 1e-9 and abs(b - hi) < 1e-9),
                              f"{lo:.2f}-{hi:.2f}")  # fmt: skip
    return f"θ {lo:g}-{hi:g}°"


def camera_view(camera: Any) -> tuple[np.ndarray, np.ndarray]:
    """The field of view [H, W] (bool) and the angle of incidence [H, W] (degrees, NaN outside it) of every
    pixel centre of ``camera``, from its one (cached) ray table (fdn.viz.theta_map)."""
    theta, valid = theta_map(camera)
    return valid, np.where(valid, theta, np.nan)


def theta_degrees(camera: Any) -> np.ndarray:
    """Angle of incidence [H, W] (degrees, float64) of every pixel centre of ``camera``; NaN outside the model."""
    return camera_view(camera)[1]


class BandAccumulator:
    """Pooled Abs Rel and d<1.25 per band, over many images (module docstring).

    ``add(pred, gt, valid=None, theta=None, moving=None)``: [H, W] each, the prediction at
    the ground truth's resolution, theta in degrees, moving bool (pixels of moving objects).
    ``results()``: {"cap", "by_distance": [{"range": [lo, hi], "pixels", "fraction",
    "abs_rel", "a1", "bias"}], "by_rows": [{"rows": [r0, r1], ...}], "by_theta": [{"theta_deg": [lo,
    hi], ...}], "by_motion": [{"motion": "static", ...}, {"motion": "moving", ...}],
    "static_by_distance": [...], "static_by_theta": [...]} (the static pixels of frames with a
    motion mask; ``fraction`` is of all evaluated pixels, as for every family); abs_rel / a1 /
    bias None for an empty band.
    """

    def __init__(self, cap: float = 40.0, distance_edges: Sequence[float] = DISTANCE_EDGES, row_bands: int = 3,
                 theta_edges: Sequence[float] = THETA_EDGES, min_distance: float = 1e-3) -> None:  # fmt: skip
        for name, edges in (("distance_edges", distance_edges), ("theta_edges", theta_edges)):
            if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
                raise ValueError(f"fdn.evaluation.bands: {name} must rise strictly, got {tuple(edges)}")
        if row_bands < 1:
            raise ValueError(f"fdn.evaluation.bands: row_bands must be >= 1, got {row_bands}")
        self.cap, self.min_distance, self.row_bands = float(cap), float(min_distance), int(row_bands)
        self.distance_edges = np.asarray(distance_edges, float)
        self.theta_edges = np.asarray(theta_edges, float)
        # per band: pixels, sum of |g - p| / g, count of max ratio < 1.25, sum of log(p / g)
        counts = {"by_distance": len(distance_edges) - 1, "by_rows": row_bands, "by_theta": len(theta_edges) - 1,
                  "by_motion": len(MOTION_BANDS), "static_by_distance": len(distance_edges) - 1,
                  "static_by_theta": len(theta_edges) - 1}  # fmt: skip
        self._sums = {kind: np.zeros((counts[kind], 4)) for kind in BAND_FAMILIES}

    @staticmethod
    def _band_of(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)

    def _pool(self, kind: str, band: np.ndarray, mask: np.ndarray, rel: np.ndarray, good: np.ndarray,
              log_ratio: np.ndarray) -> None:  # fmt: skip
        for k in range(self._sums[kind].shape[0]):  # a handful of bands, vectorised over pixels
            sel = mask & (band == k)
            self._sums[kind][k] += (sel.sum(), rel[sel].sum(), good[sel].sum(), log_ratio[sel].sum())

    def add(self, pred: Any, gt: Any, valid: Any = None, theta: Any = None, moving: Any = None) -> None:
        g = _to_numpy("gt", gt)
        p = _match("pred", _to_numpy("pred", pred), g.shape)
        mask = evaluation_mask(g, self.cap, self.min_distance, valid)
        pc = np.clip(p, self.min_distance, self.cap)
        rel = np.where(mask, np.abs(g - pc) / np.where(mask, g, 1.0), 0.0)
        good = mask & (np.maximum(g / np.where(mask, pc, 1.0), pc / np.where(mask, g, 1.0)) < 1.25)
        log_ratio = np.where(mask, np.log(np.where(mask, pc, 1.0) / np.where(mask, g, 1.0)), 0.0)
        pool = (rel, good, log_ratio)
        m = None
        if moving is not None:  # checked before anything is pooled: a refused frame leaves every band as it was
            m = _to_bool("moving", moving)
            if m.shape != g.shape:  # a mask is not resampled: it must be at the ground truth's resolution
                raise ValueError(f"fdn.evaluation.bands: moving mask {m.shape} does not match the ground truth {g.shape}")
        distance_band = self._band_of(g, self.distance_edges)
        self._pool("by_distance", distance_band, mask, *pool)
        rows = (np.arange(g.shape[0]) * self.row_bands // g.shape[0])[:, None].repeat(g.shape[1], 1)
        self._pool("by_rows", rows, mask, *pool)
        theta_band = known = None
        if theta is not None:
            t = _match("theta", _to_numpy("theta", theta), g.shape)
            known = np.isfinite(t)
            theta_band = self._band_of(np.where(known, t, 0.0), self.theta_edges)
            self._pool("by_theta", theta_band, mask & known, *pool)
        if m is not None:
            self._pool("by_motion", m.astype(np.int64), mask, *pool)
            static = mask & ~m
            self._pool("static_by_distance", distance_band, static, *pool)
            if theta_band is not None:
                self._pool("static_by_theta", theta_band, static & known, *pool)

    def results(self) -> dict[str, Any]:
        total = max(self._sums["by_distance"][:, 0].sum(), 1.0)
        spans = {
            "by_distance": [[float(a), float(b)] for a, b in zip(self.distance_edges, self.distance_edges[1:])],
            "by_rows": [[k / self.row_bands, (k + 1) / self.row_bands] for k in range(self.row_bands)],
            "by_theta": [[float(a), float(b)] for a, b in zip(self.theta_edges, self.theta_edges[1:])],
            "by_motion": list(MOTION_BANDS),
        }
        spans["static_by_distance"], spans["static_by_theta"] = spans["by_distance"], spans["by_theta"]
        out: dict[str, Any] = {"cap": self.cap}
        for kind, key in BAND_FAMILIES.items():
            out[kind] = []
            for span, t in zip(spans[kind], self._sums[kind]):
                n = int(t[0])
                out[kind].append({key: span, "pixels": n, "fraction": n / total, "abs_rel": t[1] / n if n else None,
                                  "a1": t[2] / n if n else None, "bias": float(np.exp(t[3] / n)) if n else None})  # fmt: skip
        return out


def band_verdicts(model: dict[str, Any], reference: dict[str, Any]) -> dict[str, list[bool | None]]:
    """Per band: does ``model`` have a lower Abs Rel than ``reference`` (both :meth:`BandAccumulator.results`)?

    None where either band is empty. Returns {family: [...]} for every family of :data:`BAND_FAMILIES` (a
    family that either side lacks, e.g. a record from before it existed: []).
    """
    out: dict[str, list[bool | None]] = {}
    for kind in BAND_FAMILIES:
        pairs = zip(model.get(kind, []), reference.get(kind, []))
        out[kind] = [None if m["abs_rel"] is None or r["abs_rel"] is None else bool(m["abs_rel"] < r["abs_rel"])
                     for m, r in pairs]  # fmt: skip
    return out


def error_breakdown(
    preds: Sequence[Any],
    gts: Sequence[Any],
    valids: Sequence[Any],
    cap: float = 40.0,
    edges: Sequence[float] = DISTANCE_EDGES,
    row_bands: int = 3,
    min_distance: float = 1e-3,
    thetas: Sequence[Any] | None = None,
    theta_edges: Sequence[float] = THETA_EDGES,
    movings: Sequence[Any] | None = None,
) -> dict[str, Any]:
    """:class:`BandAccumulator` over whole lists: per image [H, W] predictions (at the ground
    truth's resolution), ground truths, valid masks and (optionally) theta maps in degrees and
    motion masks (an entry None: that image has none)."""
    acc = BandAccumulator(cap, edges, row_bands, theta_edges, min_distance)
    for k, (pred, gt, valid) in enumerate(zip(preds, gts, valids)):
        acc.add(pred, gt, valid, None if thetas is None else thetas[k], None if movings is None else movings[k])
    return acc.results()
