"""Learning curves: validation points written to a JSON file in the run folder while training.

``LearningCurve(path).add(step, elapsed_s, metrics=..., scale=..., pose=...)`` appends
one point and rewrites the file atomically, so a crash or a kill leaves a valid
curve. The file (``<run>/curve.json``)::

    {"version": 1, "meta": {...},
     "points": [{"step": 100, "elapsed_s": 61.2, "wall_s": 64.0,
                 "metrics": {"40": {"abs_rel": ..., "a1": ..., ...}, "80": {...}},
                 "scale": {"40": 1.02, ...},                # median over images of median(gt / pred)
                 "pose": {"rotation_deg": ..., "translation_deg": ...}}, ...]}

A resumed run opens the same file and drops any point beyond the step it resumes
from (those steps are trained again). :func:`series` reads one quantity of every
point for plotting (``fdn.viz.draw_curves``).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from fdn.atomic import write_json
from fdn.errors import UserError

__all__ = ["CURVE_VERSION", "LearningCurve", "load_curve", "series", "draw_run_curve"]

CURVE_VERSION = 1


def _clean(value: Any) -> Any:
    """JSON-able copy: tensors/numpy scalars -> float, non-finite floats -> None (valid JSON)."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return value
    try:
        f = float(value)
    except (TypeError, ValueError):
        return str(value)
    return f if math.isfinite(f) else None


def load_curve(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a curve file; UserError naming the file when it is not one."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: no learning curve (the run had validation off?)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: not a learning curve ({exc})") from exc
    if not isinstance(data, dict) or not isinstance(data.get("points"), list):
        raise UserError(f"{path}: not a learning curve (no 'points' list)")
    return data


class LearningCurve:
    """Append-only list of validation points, mirrored to ``path`` after every point."""

    def __init__(self, path: str | os.PathLike[str], meta: dict[str, Any] | None = None,
                 resume_step: int | None = None) -> None:  # fmt: skip
        self.path = Path(path)
        self.meta: dict[str, Any] = _clean(meta or {})
        self.points: list[dict[str, Any]] = []
        if resume_step is not None and self.path.is_file():
            old = load_curve(self.path)
            self.meta = {**old.get("meta", {}), **self.meta}
            self.points = [p for p in old["points"] if int(p.get("step", 0)) <= resume_step]

    def add(self, step: int, elapsed_s: float, **values: Any) -> dict[str, Any]:
        """Append the point of optimiser step ``step`` (``elapsed_s`` training seconds) and write the file."""
        if self.points and step < int(self.points[-1]["step"]):
            raise ValueError(f"fdn.evaluation.curve: step {step} after step {self.points[-1]['step']}")
        point = {"step": int(step), "elapsed_s": float(elapsed_s), **_clean(values)}
        if self.points and int(self.points[-1]["step"]) == step:
            self.points[-1] = point  # the same step evaluated again (e.g. the final point)
        else:
            self.points.append(point)
        self.write()
        return point

    def write(self) -> None:
        write_json(self.path, self.to_dict())

    def to_dict(self) -> dict[str, Any]:
        return {"version": CURVE_VERSION, "meta": self.meta, "points": self.points}


def series(curve: dict[str, Any] | list[dict[str, Any]], key: str, x: str = "step") -> tuple[list[float], list[float]]:
    """(x values, y values) of one quantity; ``key`` is a dotted path, e.g. "metrics.40.abs_rel".

    ``x`` is "step" or "elapsed_s". Points without the quantity (or with None) are skipped.
    """
    points = curve["points"] if isinstance(curve, dict) else curve
    xs: list[float] = []
    ys: list[float] = []
    for p in points:
        v: Any = p
        for part in key.split("."):
            v = v.get(part) if isinstance(v, dict) else None
            if v is None:
                break
        if v is None or p.get(x) is None:
            continue
        xs.append(float(p[x]))
        ys.append(float(v))
    return xs, ys


def draw_run_curve(curve_path: str | os.PathLike[str], out_png: str | os.PathLike[str], cfg: Any = None,
                   data: str | os.PathLike[str] | None = None) -> Path:  # fmt: skip
    """Draw a run's curve.json: Abs Rel (40 m) against step and against training seconds.

    With ``cfg`` and ``data`` (a dataset with a train split and the curve's validation
    split), the image-blind baselines on the curve's own validation frames are drawn as
    horizontal lines. Returns the PNG path.
    """
    from fdn import viz
    from fdn.evaluation.baselines import BASELINE_NAMES, baselines_if_available

    curve = load_curve(curve_path)
    lines: dict[str, float] = {}
    meta = curve.get("meta", {})
    if cfg is not None and data is not None and meta.get("split"):
        base = baselines_if_available(cfg, data, str(meta["split"]), (40.0,), max_frames=int(meta.get("frames", 0)))
        if base is not None:
            lines = {title: base[key]["metrics"]["40"]["abs_rel"] for key, title in BASELINE_NAMES.items()}
    name = str(meta.get("supervision", "run"))
    top = viz.draw_curves({name: series(curve, "metrics.40.abs_rel")}, lines, xlabel="optimiser step",
                          title=f"Abs Rel at 40 m on {meta.get('frames', '?')} frames of '{meta.get('split', '?')}'")  # fmt: skip
    bottom = viz.draw_curves({name: series(curve, "metrics.40.abs_rel", x="elapsed_s")}, lines,
                             xlabel="training seconds")  # fmt: skip
    out_png = Path(out_png)
    viz.save_png(out_png, viz.stack_rows([top, bottom]))
    return out_png
