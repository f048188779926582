"""Pictures: colour maps, distance and error colourisation, panels, fisheye isolines.

All functions take and return numpy arrays; colour images are uint8 RGB [H, W, 3].
Distances are in metres with 0 (or non-finite) = no value, drawn black.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import cv2
import numpy as np
import torch

from fdn.atomic import write_png

__all__ = [
    "apply_colormap",
    "colorize_distance",
    "colorize_error",
    "to_uint8_rgb",
    "side_by_side",
    "stack_rows",
    "label",
    "theta_map",
    "draw_theta_isolines",
    "valid_boundary_mask",
    "draw_valid_boundary",
    "save_png",
    "distance_colorbar",
    "with_colorbar",
    "draw_curves",
]

_CV2_MAPS = {"turbo": cv2.COLORMAP_TURBO, "magma": cv2.COLORMAP_MAGMA, "viridis": cv2.COLORMAP_VIRIDIS,
             "inferno": cv2.COLORMAP_INFERNO, "jet": cv2.COLORMAP_JET}  # fmt: skip


def apply_colormap(values: np.ndarray, cmap: str = "turbo") -> np.ndarray:
    """values [H, W] in [0, 1] (clipped; NaN -> 0) -> uint8 RGB [H, W, 3] via OpenCV's colour maps."""
    if cmap not in _CV2_MAPS:
        raise ValueError(f"fdn.viz: unknown colour map {cmap!r} (have {sorted(_CV2_MAPS)})")
    v = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=0.0)
    v8 = np.round(np.clip(v, 0.0, 1.0) * 255.0).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(v8, _CV2_MAPS[cmap]), cv2.COLOR_BGR2RGB)


def colorize_distance(
    distance: Any,
    max_distance: float | None = None,
    min_distance: float | None = None,
    cmap: str = "turbo",
) -> np.ndarray:
    """Distance [H, W] (metres) -> uint8 RGB: near is warm, far is cool, 0 / non-finite black.

    Log scale between ``min_distance`` (default: 1st percentile of the valid values,
    at least 0.1 m) and ``max_distance`` (default: their 99th percentile), so that
    near and far structure are both visible. Pass the same limits to compare maps.
    """
    d = np.asarray(_numpy(distance), dtype=np.float64)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise ValueError(f"fdn.viz.colorize_distance: expected [H, W], got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = min_distance if min_distance is not None else max(float(np.percentile(d[valid], 1)), 0.1)
    hi = max_distance if max_distance is not None else float(np.percentile(d[valid], 99))
    hi = max(hi, lo * 1.0001)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = 1.0 - (np.log(np.clip(d, lo, hi)) - np.log(lo)) / (np.log(hi) - np.log(lo))
    rgb = apply_colormap(np.where(valid, v, 0.0), cmap)
    rgb[~valid] = 0
    return rgb


def colorize_error(pred: Any, gt: Any, max_relative_error: float = 0.5, cmap: str = "magma") -> np.ndarray:
    """Relative error |pred - gt| / gt -> uint8 RGB (bright = large), black where gt has no value."""
    p = np.asarray(_numpy(pred), dtype=np.float64).squeeze()
    g = np.asarray(_numpy(gt), dtype=np.float64).squeeze()
    if p.shape != g.shape:
        raise ValueError(f"fdn.viz.colorize_error: pred {p.shape} and gt {g.shape} differ")
    valid = np.isfinite(g) & (g > 0) & np.isfinite(p)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(valid, np.abs(p - g) / np.where(valid, g, 1.0), 0.0)
    rgb = apply_colormap(rel / max_relative_error, cmap)
    rgb[~valid] = 0
    return rgb


def _numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def to_uint8_rgb(image: Any) -> np.ndarray:
    """[H, W], [H, W, 1|3], [3, H, W] (float in [0, 1] or uint8) -> uint8 RGB [H, W, 3]."""
    a = _numpy(image)
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.transpose(a, (1, 2, 0))
    if a.ndim == 2:
        a = a[..., None]
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    if a.dtype != np.uint8:
        a = np.round(np.clip(np.nan_to_num(a.astype(np.float64)), 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.ascontiguousarray(a[..., :3])


def label(image: np.ndarray, text: str, scale: float | None = None) -> np.ndarray:
    """A copy of ``image`` with ``text`` in the upper-left corner (white on a dark box)."""
    img = to_uint8_rgb(image).copy()
    h = img.shape[0]
    scale = scale if scale is not None else max(0.3, min(1.0, h / 400.0))
    thickness = 1 if scale < 0.8 else 2
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    cv2.rectangle(img, (0, 0), (tw + 6, th + base + 6), (0, 0, 0), -1)
    cv2.putText(img, text, (3, th + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness, cv2.LINE_AA)
    return img


def side_by_side(images: Sequence[Any], labels: Sequence[str] | None = None, gap: int = 2) -> np.ndarray:
    """Panels next to each other at the first one's height (others resized, aspect kept)."""
    if not images:
        raise ValueError("fdn.viz.side_by_side: no images")
    tiles = [to_uint8_rgb(im) for im in images]
    h = tiles[0].shape[0]
    out = []
    for k, tile in enumerate(tiles):
        if tile.shape[0] != h:
            w = max(1, int(round(tile.shape[1] * h / tile.shape[0])))
            tile = cv2.resize(tile, (w, h), interpolation=cv2.INTER_NEAREST)
        if labels is not None and k < len(labels) and labels[k]:
            tile = label(tile, labels[k])
        out.append(tile)
        if gap and k < len(tiles) - 1:
            out.append(np.zeros((h, gap, 3), np.uint8))
    return np.concatenate(out, axis=1)


def stack_rows(rows: Sequence[np.ndarray], gap: int = 2) -> np.ndarray:
    """Rows on top of each other, padded with black to the widest."""
    width = max(r.shape[1] for r in rows)
    out = []
    for k, r in enumerate(rows):
        r = to_uint8_rgb(r)
        if r.shape[1] < width:
            r = np.concatenate([r, np.zeros((r.shape[0], width - r.shape[1], 3), np.uint8)], axis=1)
        out.append(r)
        if gap and k < len(rows) - 1:
            out.append(np.zeros((gap, width, 3), np.uint8))
    return np.concatenate(out, axis=0)


def _camera_for(image: np.ndarray, camera: Any) -> Any:
    h, w = image.shape[:2]
    if (camera.width, camera.height) != (w, h):
        camera = camera.resized(w, h)
    return camera


def theta_map(camera: Any) -> tuple[np.ndarray, np.ndarray]:
    """Angle of incidence [H, W] in degrees of every pixel centre, and the valid mask [H, W]."""
    rays, valid = camera.pixel_rays("cpu", dtype=torch.float64)
    z = np.clip(rays[..., 2].numpy(), -1.0, 1.0)
    return np.degrees(np.arccos(z)), valid.numpy().astype(bool)


def _crossings(level: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels where ``level`` [H, W] changes towards the right or lower neighbour, both valid.

    Returns (line [H, W], du [H, W-1]): the crossing mask and its horizontal part
    (du[v, u] is True where the level changes between columns u and u + 1).
    """
    line = np.zeros(level.shape, bool)
    du = (level[:, 1:] != level[:, :-1]) & valid[:, 1:] & valid[:, :-1]
    dv = (level[1:, :] != level[:-1, :]) & valid[1:, :] & valid[:-1, :]
    line[:, 1:] |= du
    line[1:, :] |= dv
    return line, du


def _thicken(mask: np.ndarray, thickness: int) -> np.ndarray:
    if thickness <= 1:
        return mask
    return cv2.dilate(mask.astype(np.uint8), np.ones((thickness, thickness), np.uint8)) > 0


def _boundary(valid: np.ndarray) -> np.ndarray:
    """Bool [H, W]: valid pixels with an invalid (or out-of-image) 4-neighbour."""
    padded = np.pad(valid, 1, constant_values=False)
    interior = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return valid & ~interior


def draw_theta_isolines(
    image: Any,
    camera: Any,
    step_deg: float = 15.0,
    color: tuple[int, int, int] = (255, 220, 0),
    thickness: int = 2,
    labels: bool = True,
    hemisphere_color: tuple[int, int, int] | None = (255, 255, 255),
    boundary_color: tuple[int, int, int] | None = (255, 40, 40),
) -> np.ndarray:
    """Isolines of the incidence angle theta every ``step_deg`` degrees over an image.

    image: anything :func:`to_uint8_rgb` takes, [H, W] or [H, W, 3] -> a new uint8 RGB
    [H, W, 3]. ``camera`` is resized to the image if their sizes differ. A pixel is on
    the isoline k * step when theta crosses it between the pixel and its right or lower
    neighbour (both valid); lines are ``thickness`` pixels wide, in ``color``. The
    90-degree isoline (the hemisphere, whatever the step) is drawn one pixel wider in
    ``hemisphere_color``, the valid-pixel boundary (field of view / image circle) in
    ``boundary_color``; None leaves either out. Labels (degrees) go where each isoline
    crosses the principal row, right of the principal point.
    """
    if step_deg <= 0:
        raise ValueError(f"fdn.viz.draw_theta_isolines: step_deg must be > 0, got {step_deg}")
    img = to_uint8_rgb(image).copy()
    cam = _camera_for(img, camera)
    theta, valid = theta_map(cam)
    band = np.floor(theta / step_deg)
    line, du = _crossings(band, valid)
    img[_thicken(line, thickness)] = color
    if hemisphere_color is not None:
        hemisphere, _ = _crossings(theta >= 90.0, valid)
        img[_thicken(hemisphere, thickness + 1)] = hemisphere_color
    if boundary_color is not None:
        img[_thicken(_boundary(valid), thickness)] = boundary_color
    if labels:
        row = int(np.clip(round(getattr(cam, "cy", img.shape[0] / 2)), 0, img.shape[0] - 1))
        cols = np.nonzero(du[row])[0]
        scale = max(0.3, min(0.8, img.shape[0] / 800.0))
        for col in cols:
            if col <= getattr(cam, "cx", img.shape[1] / 2):
                continue
            value = max(band[row, col], band[row, col + 1]) * step_deg  # the isoline crossed here
            text_color = hemisphere_color if hemisphere_color is not None and value == 90.0 else color
            cv2.putText(img, f"{value:g}", (int(col) + 2 + thickness, row - 3 - thickness), cv2.FONT_HERSHEY_SIMPLEX,
                        scale, text_color, 1, cv2.LINE_AA)  # fmt: skip
    return img


def valid_boundary_mask(camera: Any) -> np.ndarray:
    """Bool [H, W]: valid pixels with an invalid (or out-of-image) 4-neighbour."""
    _, valid = camera.pixel_rays("cpu")
    return _boundary(valid.numpy().astype(bool))


def draw_valid_boundary(
    image: Any, camera: Any, color: tuple[int, int, int] = (255, 64, 64), thickness: int = 1
) -> np.ndarray:
    """Draw the boundary of the camera's valid pixels (field of view / image circle) over an image."""
    img = to_uint8_rgb(image).copy()
    img[_thicken(valid_boundary_mask(_camera_for(img, camera)), thickness)] = color
    return img


def save_png(path: Any, image: Any) -> None:
    """Write an image (anything :func:`to_uint8_rgb` takes) as an RGB PNG atomically."""
    write_png(path, to_uint8_rgb(image))


# ----------------------------------------------------------------------------- colour bar, learning curves

_PALETTE = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207),
            (140, 86, 75), (227, 119, 194)]  # fmt: skip


def distance_colorbar(height: int, min_distance: float, max_distance: float, width: int = 70,
                      cmap: str = "turbo", ticks: Sequence[float] | None = None) -> np.ndarray:  # fmt: skip
    """A vertical colour bar [height, width, 3] uint8 for ``colorize_distance(d, max, min)``, labelled in metres.

    Near (min) at the bottom, far (max) at the top, on the same log scale as
    ``colorize_distance``; ticks default to 1-2-5 steps inside the range.
    """
    if not 0 < min_distance < max_distance:
        raise ValueError(f"fdn.viz.distance_colorbar: need 0 < min < max, got {min_distance}, {max_distance}")
    height = max(int(height), 24)
    lo, hi = math.log(min_distance), math.log(max_distance)
    rows = np.linspace(hi, lo, height)  # top = far
    v = 1.0 - (rows - lo) / (hi - lo)
    bar_w = max(8, width // 4)
    bar = apply_colormap(np.repeat(v[:, None], bar_w, axis=1), cmap)
    out = np.zeros((height, width, 3), np.uint8)
    out[:, :bar_w] = bar
    if ticks is None:
        ticks = [m * 10**e for e in range(-1, 4) for m in (1, 2, 5) if min_distance <= m * 10**e <= max_distance]
    far_first = sorted(ticks, reverse=True)
    _draw_ticks(out, bar_w, [(int(round((hi - math.log(t)) / (hi - lo) * (height - 1))), f"{t:g} m") for t in far_first])
    return out


def _draw_ticks(out: np.ndarray, bar_w: int, ticks: Sequence[tuple[int, str]]) -> None:
    """Tick marks and labels right of a colour bar, from the top; labels that would overlap are skipped."""
    height = out.shape[0]
    scale = max(0.3, min(0.5, height / 300.0))
    last_y = -1000
    for y, text in sorted(ticks):
        if y - last_y < 12:
            continue
        last_y = y
        cv2.line(out, (bar_w, y), (bar_w + 4, y), (255, 255, 255), 1)
        (_, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        yy = min(max(y + th // 2, th), height - 1)
        cv2.putText(out, text, (bar_w + 6, yy), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def error_colorbar(height: int, max_relative_error: float = 0.5, width: int = 70, cmap: str = "magma") -> np.ndarray:
    """A vertical colour bar [height, width, 3] uint8 for :func:`colorize_error`: Abs Rel 0 (bottom) to the maximum (top)."""
    if not max_relative_error > 0:
        raise ValueError(f"fdn.viz.error_colorbar: need max_relative_error > 0, got {max_relative_error}")
    height = max(int(height), 24)
    v = np.linspace(1.0, 0.0, height)  # top = large error
    bar_w = max(8, width // 4)
    out = np.zeros((height, width, 3), np.uint8)
    out[:, :bar_w] = apply_colormap(np.repeat(v[:, None], bar_w, axis=1), cmap)
    ticks = _nice_ticks(0.0, max_relative_error, 5)
    _draw_ticks(out, bar_w, [(int(round((1.0 - t / max_relative_error) * (height - 1))), f"{t:.2g}") for t in ticks])
    return out


def with_colorbar(panel: np.ndarray, min_distance: float, max_distance: float, cmap: str = "turbo") -> np.ndarray:
    """``panel`` with a distance colour bar (metres) appended on the right."""
    panel = to_uint8_rgb(panel)
    bar = distance_colorbar(panel.shape[0], min_distance, max_distance, cmap=cmap)
    return np.concatenate([panel, np.zeros((panel.shape[0], 2, 3), np.uint8), bar], axis=1)


def _enlarged(image: np.ndarray, min_width: int, nearest: bool) -> np.ndarray:
    """``image`` scaled up by a whole factor until it is at least ``min_width`` wide (never down)."""
    factor = max(1, -(-min_width // image.shape[1]))
    if factor == 1:
        return image
    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.resize(image, (image.shape[1] * factor, image.shape[0] * factor), interpolation=interpolation)


def error_panel(rgb: Any, pred: Any, gt: Any, valid: Any = None, max_distance: float = 40.0, cap: float = 40.0,
                max_relative_error: float = 0.5, min_width: int = 384) -> np.ndarray:  # fmt: skip
    """The picture of one evaluated frame: input | prediction over ground truth | Abs Rel per pixel, with colour bars.

    rgb [H, W, 3] (or anything :func:`to_uint8_rgb` takes), pred and gt [H, W] metres at
    the same size; ``valid`` [H, W] the scored pixels (others black in the error map),
    the error shown where gt is in (0, cap]. Each panel is enlarged by a whole factor
    to at least ``min_width`` pixels wide (nearest for the maps, so pixels stay pixels).
    Row 1: input | prediction | distance bar; row 2: ground truth | Abs Rel | error bar.
    """
    p = np.asarray(_numpy(pred), dtype=np.float64)
    g = np.asarray(_numpy(gt), dtype=np.float64)
    scored = np.isfinite(g) & (g > 0) & (g <= cap)
    if valid is not None:
        scored &= np.asarray(_numpy(valid), dtype=bool)
    err = colorize_error(np.where(scored, np.clip(p, 1e-3, cap), 0.0), np.where(scored, g, 0.0), max_relative_error)
    image = _enlarged(to_uint8_rgb(rgb), min_width, nearest=False)
    maps = [_enlarged(m, min_width, nearest=True) for m in (colorize_distance(p, max_distance, 0.5),
                                                            colorize_distance(g, max_distance, 0.5), err)]  # fmt: skip
    top = side_by_side([image, maps[0]], ["input", "prediction"])
    bottom = side_by_side([maps[1], maps[2]], ["ground truth", f"Abs Rel (<= {cap:g} m)"])
    gap = np.zeros((top.shape[0], 2, 3), np.uint8)
    top = np.concatenate([top, gap, distance_colorbar(top.shape[0], 0.5, max_distance)], axis=1)
    bottom = np.concatenate([bottom, gap[: bottom.shape[0]], error_colorbar(bottom.shape[0], max_relative_error)], axis=1)
    return stack_rows([top, bottom])


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not hi > lo:
        hi = lo + 1.0
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 5, 10) if m * mag >= raw), default=10 * mag)
    first = math.ceil(lo / step) * step
    return [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]


def draw_curves(
    curves: dict[str, tuple[Sequence[float], Sequence[float]]],
    hlines: dict[str, float] | None = None,
    xlabel: str = "step",
    ylabel: str = "Abs Rel (40 m)",
    title: str = "",
    size: tuple[int, int] = (720, 420),
    ymin: float | None = 0.0,
    ymax: float | None = None,
) -> np.ndarray:
    """A line plot as uint8 RGB [H, W, 3] (OpenCV only, no plotting dependency).

    curves: {name: (x values, y values)}, drawn as lines with markers;
    hlines: {name: y}, horizontal dashed lines (e.g. the image-blind baselines);
    both named in a legend. The y range covers every value (from ``ymin`` when given).
    """
    hlines = hlines or {}
    width, height = size
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 64, 16, 40 if title else 24, 44
    xs = [x for xv, _ in curves.values() for x in xv]
    ys = [y for _, yv in curves.values() for y in yv if math.isfinite(y)] + [v for v in hlines.values() if math.isfinite(v)]
    x0, x1 = (min(xs), max(xs)) if xs else (0.0, 1.0)
    if x1 <= x0:
        x1 = x0 + 1.0
    y0 = ymin if ymin is not None else (min(ys) if ys else 0.0)
    y1 = ymax if ymax is not None else (max(ys) * 1.05 if ys else 1.0)
    if y1 <= y0:
        y1 = y0 + 1.0
    pw, ph = width - left - right, height - top - bottom

    def px(x: float, y: float) -> tuple[int, int]:
        y = min(max(y, y0), y1)
        return int(round(left + (x - x0) / (x1 - x0) * pw)), int(round(top + (1 - (y - y0) / (y1 - y0)) * ph))

    font, grey, black = cv2.FONT_HERSHEY_SIMPLEX, (200, 200, 200), (0, 0, 0)
    for t in _nice_ticks(y0, y1):
        _, yy = px(x0, t)
        cv2.line(img, (left, yy), (left + pw, yy), grey, 1)
        cv2.putText(img, f"{t:g}", (4, yy + 4), font, 0.4, black, 1, cv2.LINE_AA)
    for t in _nice_ticks(x0, x1):
        xx, _ = px(t, y0)
        cv2.line(img, (xx, top + ph), (xx, top + ph + 4), black, 1)
        cv2.putText(img, f"{t:g}", (xx - 12, top + ph + 18), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), black, 1)
    cv2.putText(img, xlabel, (left + pw // 2 - 20, height - 6), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (4, top - 8), font, 0.4, black, 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (left, 16), font, 0.5, black, 1, cv2.LINE_AA)
    legend: list[tuple[str, tuple[int, int, int], bool]] = []
    for k, (name, (xv, yv)) in enumerate(curves.items()):
        colour = _PALETTE[k % len(_PALETTE)]
        pts = [px(x, y) for x, y in zip(xv, yv) if math.isfinite(y)]
        if len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 3, colour, -1, cv2.LINE_AA)
        legend.append((name, colour, False))
    for k, (name, value) in enumerate(hlines.items()):
        colour = _PALETTE[(len(curves) + k) % len(_PALETTE)]
        _, yy = px(x0, value)
        for xx in range(left, left + pw, 12):  # dashed
            cv2.line(img, (xx, yy), (min(xx + 6, left + pw), yy), colour, 2)
        legend.append((f"{name} ({value:.3f})", colour, True))
    for k, (name, colour, dashed) in enumerate(legend):
        yy = top + 14 + 16 * k
        xx = left + pw - 250
        cv2.rectangle(img, (xx - 4, yy - 11), (left + pw - 4, yy + 5), (255, 255, 255), -1)
        cv2.line(img, (xx, yy - 3), (xx + 20, yy - 3), colour, 1 if dashed else 2)
        cv2.putText(img, name[:36], (xx + 26, yy), font, 0.4, black, 1, cv2.LINE_AA)
    return img
