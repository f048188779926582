"""Scoring predictions made by any model: ``fdn score`` and :func:`score`.

``fdn score --data DIR --predictions DIR [--split test] [--kind distance|depth] [--crop ...] [--out DIR]``

The ground truth is a dataset (or sequence folder) in the WoodScape schema, such as the
frozen suites of ``fdn synth suite`` (synth/suite.py); the predictions are one file per
frame, found as ``<predictions>/<sequence>/<name>`` or ``<predictions>/<sequence>_<name>``
where ``<name>`` is the frame's rgb file stem (what ``fdn predict --input <sequence>/rgb``
writes) or its number ``%06d`` (what ``fdn eval --save-predictions`` writes), with the
extension:

* ``.npy``: float [H, W] metres;
* ``.png``: 16-bit, millimetres (the KITTI-style format; at most 65.535 m).

``--kind distance`` (default): Euclidean distance along each pixel's ray, as the harness's
ground truth is; ``--kind depth``: z-depth, converted to distance along each pixel's ray
with the frame's own calibration at the prediction's size (:func:`depth_as_distance`:
distance = z / cos(theta); z is negative beyond 90 degrees of incidence). The scored region is the whole frame, or a crop (``--crop x0,y0,w,h``;
``auto``: the suite's crop when the data is a suite, else the whole frame). A prediction
at the region's size is scored as is, one at the frame's size is cropped to the region,
any other size is taken to cover the region (its aspect ratio must match) and resampled
bilinearly to it (pixel centres, as ``fdn eval`` upsamples a network's output); the
output says which.

The scoring is fdn eval's (one engine, fdn.evaluation.engine): pixels with ground truth
inside the camera's field of view, caps 80 / 40 / 30 m, predictions clamped to
[1e-3, cap], means over images, the error bands of distance, image rows and incidence
angle (fdn.evaluation.bands). Metric, never median-scaled, is the result; per-image
median scaling is reported beside it, separately (``median_scaled``). When the data has
a ``train`` split with ground truth (a suite's fit scenes), the image-blind baselines
fitted there (constant and per-pixel median, at the region's size) are scored beside the
model with the same engine.

Every file problem is one line (missing, extra, unreadable, wrongly sized, NaN / infinite
/ non-positive values); a file with a problem is not scored. A run that scores fewer than
all frames says so in its table and fails (exit 1) unless ``allow_missing``. A suite's
ground truth is checked against the SHA-256 of its manifest (``suite.json``): a
difference is refused in one line, or, with ``allow_suite_mismatch``, flagged in the result.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import torch

from fdn.atomic import atomic_write_text, file_sha256, write_json
from fdn.config import DataConfig
from fdn.data.preprocessing import CropBox
from fdn.data.snippets import open_sequence, sequences_for_split
from fdn.errors import UserError
from fdn.evaluation.baselines import median_maps
from fdn.evaluation.engine import EvalFrame, Protocol, caps_json, crop_view, per_image_json, run
from fdn.evaluation.metrics import MetricAccumulator
from fdn.evaluation.report import metrics_markdown
from fdn.inference import upsample
from fdn.sources.base import read_json

__all__ = ["PREDICTION_EXTENSIONS", "SUITE_FILE", "depth_as_distance", "fit_region_baselines", "read_prediction", "score",
           "score_markdown"]

PREDICTION_EXTENSIONS = (".npy", ".png")
SUITE_FILE = "suite.json"
_ASPECT_TOLERANCE = 0.01


def read_prediction(path: str | os.PathLike) -> np.ndarray:
    """A prediction file -> float32 [H, W] metres (.npy float metres; .png 16-bit millimetres).

    UserError naming the file for an unreadable file, a wrong dtype or shape.
    """
    path = Path(path)
    if path.suffix == ".png":
        import cv2

        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
            what = "not a readable image" if raw is None else f"{raw.dtype} {tuple(raw.shape)}"
            raise UserError(f"{path}: expected a single-channel 16-bit PNG in millimetres, got {what}")
        return raw.astype(np.float32) / 1000.0
    try:
        a = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise UserError(f"{path}: not a readable .npy array ({e})") from None
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2 or a.dtype.kind != "f":
        raise UserError(f"{path}: expected a float [H, W] array in metres, got {a.dtype} {tuple(a.shape)}")
    return a.astype(np.float32, copy=False)


@dataclass
class _Frame:
    """One frame of the scored split: where it is, its camera and its ground truth over the region."""

    sequence: Path
    index: int
    stem: str
    camera: Any
    crop: CropBox
    gt: np.ndarray  # [h, w] of the region, 0 = none
    valid: np.ndarray
    theta: np.ndarray
    gt_file: Path | None

    @property
    def name(self) -> str:
        return f"{self.sequence.name}/{self.index:06d}"

    def candidates(self) -> list[str]:
        seq = self.sequence.name
        names = dict.fromkeys([self.stem, f"{self.index:06d}"])
        return [key for n in names for key in (f"{seq}/{n}", f"{seq}_{n}")]


def _parse_crop(spec: str | Sequence[int] | None, suite: dict[str, Any] | None, width: int, height: int,
                where: str) -> CropBox:  # fmt: skip
    if spec is None or spec == "auto":
        crop = suite.get("crop") if suite else None
        if crop and list(suite.get("size", [])) == [width, height]:
            return CropBox(*(int(v) for v in crop))
        return CropBox(0, 0, width, height)
    if spec in ("none", "full"):
        return CropBox(0, 0, width, height)
    try:
        x0, y0, w, h = (int(v) for v in (spec.split(",") if isinstance(spec, str) else spec))
    except (TypeError, ValueError):
        raise UserError(f"--crop: expected auto, none or x0,y0,width,height, got {spec!r}") from None
    if x0 < 0 or y0 < 0 or w <= 0 or h <= 0 or x0 + w > width or y0 + h > height:
        raise UserError(f"--crop {spec}: does not fit the {width}x{height} frames of {where}")
    return CropBox(x0, y0, w, h)


def _suite(root: Path) -> dict[str, Any] | None:
    p = root / SUITE_FILE
    return read_json(p) if p.is_file() else None


def _check_suite(root: Path, suite: dict[str, Any], files: Sequence[Path], allow_mismatch: bool) -> list[str]:
    """The ground-truth files against the suite's hashes: [] when equal, else one line per file (or UserError)."""
    hashes = suite.get("ground_truth", {})
    bad = []
    for f in files:
        rel = f.relative_to(root).as_posix()
        want = hashes.get(rel)
        if want is None:
            bad.append(f"{rel}: not in {SUITE_FILE}")
        elif file_sha256(f) != want:
            bad.append(f"{rel}: SHA-256 differs from {SUITE_FILE}")
    if bad and not allow_mismatch:
        raise UserError(f"{root}: not suite v{suite.get('version')} as defined: {bad[0]}"
                        f"{f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''}; scores would not be comparable "
                        "(re-render it with fdn synth suite, or pass --allow-suite-mismatch to score it flagged)")
    return bad


def _split_frames(root: Path, split: str, crop_spec: Any, suite: dict[str, Any] | None) -> list[_Frame]:
    frames = []
    fov: dict[tuple[Path, CropBox], tuple[np.ndarray, np.ndarray]] = {}
    for seq_path in sequences_for_split(DataConfig(dataset=str(root)), split):
        reader = open_sequence(seq_path)
        cam = reader.camera
        crop = _parse_crop(crop_spec, suite, cam.width, cam.height, str(seq_path))
        if (seq_path, crop) not in fov:
            fov[seq_path, crop] = crop_view(cam, crop)
        for i in reader.frames:
            try:
                d = reader.distance(i)
            except FileNotFoundError:
                continue  # a frame without ground truth is not scored
            gt = d[crop.y0 : crop.y0 + crop.height, crop.x0 : crop.x0 + crop.width]
            gt = np.where(np.isfinite(gt) & (gt > 0), gt, 0.0).astype(np.float32)
            gt_file = reader.distance_path(i) if hasattr(reader, "distance_path") else None
            stem = reader.rgb_path(i).stem if hasattr(reader, "rgb_path") else f"{int(i):06d}"
            frames.append(_Frame(seq_path, int(i), stem, cam, crop, gt, *fov[seq_path, crop], gt_file))
    return frames


def _index_predictions(predictions: Path) -> dict[str, Path]:
    if not predictions.is_dir():
        raise UserError(f"--predictions {predictions}: folder not found")
    index: dict[str, Path] = {}
    for p in sorted(predictions.rglob("*")):
        if p.suffix in PREDICTION_EXTENSIONS and p.is_file() and not p.name.startswith("."):
            index.setdefault(p.relative_to(predictions).with_suffix("").as_posix(), p)
    return index


def _region_prediction(pred: np.ndarray, frame: _Frame, kind: str, where: str,
                       cameras: dict[tuple, Any]) -> tuple[np.ndarray, str]:  # fmt: skip
    """A prediction -> (distance over the region at the ground truth's size, how it was matched).

    ``cameras`` keeps the camera of each (calibration, covered area, size) a depth prediction is
    converted with, so that its ray table is computed once for all the frames that share it.
    """
    c, cam = frame.crop, frame.camera
    h, w = pred.shape
    if (w, h) == (c.width, c.height):
        mode, covers = "region", (c.x0, c.y0, c.width, c.height)
    elif (w, h) == (cam.width, cam.height):
        mode, covers = "frame, cropped", (0, 0, cam.width, cam.height)
    elif abs(w / h - c.width / c.height) <= _ASPECT_TOLERANCE * c.width / c.height:
        mode, covers = f"{w}x{h} resampled to the region", (c.x0, c.y0, c.width, c.height)
    else:
        raise UserError(f"{where}: wrong size {w}x{h}: the frame is {cam.width}x{cam.height}, the scored region "
                        f"{c.width}x{c.height} (or any size of its aspect ratio)")
    if kind == "depth":  # z-depth -> distance along the rays of the camera the prediction is an image of
        key = (id(cam), covers, w, h)
        if key not in cameras:
            x0, y0, cw, ch = covers
            pcam = cam if covers == (0, 0, cam.width, cam.height) else cam.cropped(x0, y0, cw, ch)
            cameras[key] = pcam.at_size(w, h)
        pred = depth_as_distance(pred, cameras[key])
    if mode == "frame, cropped":
        pred = pred[c.y0 : c.y0 + c.height, c.x0 : c.x0 + c.width]
    elif mode != "region":
        pred = upsample(pred, (c.height, c.width))
    return np.ascontiguousarray(pred, dtype=np.float32), mode


def depth_as_distance(depth: np.ndarray, camera: Any) -> np.ndarray:
    """z-depth [H, W] -> distance along each pixel's ray, distance = z / cos(theta), float32.

    Behind the camera's plane (theta > 90 degrees, a fisheye's rim) z is negative and so is
    cos(theta): the distance is positive. Where cos(theta) vanishes (theta = 90 degrees, or
    outside the model) z says nothing about the distance: NaN, so such a pixel, if scored,
    is reported.
    """
    rays, valid = camera.pixel_rays("cpu", dtype=torch.float64)
    cos = rays[..., 2].numpy()
    ok = valid.numpy().astype(bool) & (np.abs(cos) > 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ok, depth.astype(np.float64) / np.where(ok, cos, 1.0), np.nan).astype(np.float32)


class _MetricAndScaled:
    """The metric accumulator (the result) and a median-scaled one (reported beside it), fed together."""

    def __init__(self, caps: Sequence[float]) -> None:
        self.metric = MetricAccumulator(caps=caps)
        self.scaled = MetricAccumulator(caps=caps, median_scaling=True)

    def add(self, pred: Any, gt: Any, valid: Any = None, name: str | None = None) -> dict[float, Any]:
        try:
            self.scaled.add(pred, gt, valid=valid, name=name)
        except ValueError:  # median scaling needs pred > 0 on the pixels: checked before, so never for a scored file
            pass
        return self.metric.add(pred, gt, valid=valid, name=name)


def fit_region_baselines(data: str | os.PathLike[str], crop: str | Sequence[int] | None = "auto",
                         split: str = "train") -> tuple[float, np.ndarray, int] | None:  # fmt: skip
    """The image-blind baselines of ``split`` (a suite's fit scenes) over the scored region: (the median of all
    its ground truth, the per-pixel median map float32 [h, w], the frames); None without such a split or when
    its regions differ in size."""
    root = Path(data)
    try:
        fit = _split_frames(root, split, crop, _suite(root))
    except UserError:
        return None
    if not fit or len({f.gt.shape for f in fit}) != 1:
        return None
    constant, prior = median_maps(np.stack([f.gt for f in fit]))
    return float(constant), prior.astype(np.float32), len(fit)


def _baselines(root: Path, frames: Sequence[_Frame], crop_spec: Any, caps: tuple[float, ...], protocol: Protocol) -> dict[str, Any] | None:  # fmt: skip
    """The image-blind baselines fitted on the data's train split (at the region's size), scored on ``frames``."""
    fitted = fit_region_baselines(root, crop_spec)
    if fitted is None or {f.gt.shape for f in frames} != {fitted[1].shape}:
        return None  # no fit scenes, or regions of several sizes: one map cannot serve them
    constant, prior, fit_frames = fitted
    maps = {"constant": np.full(prior.shape, constant, np.float32), "prior": prior}
    out: dict[str, Any] = {"fit": {"split": "train", "frames": fit_frames, "constant_m": constant}}
    for name, m in maps.items():
        tally = run(lambda batch, m=m: [m for _ in batch], _eval_frames(frames), protocol)
        res = tally.accumulator.results()
        out[name] = {"metrics": {f"{c:g}": res[c]["mean"] for c in caps},
                     "scale": {f"{c:g}": res[c]["scale_median"] for c in caps},
                     "bands": tally.bands.results() if tally.bands is not None else None, "frames": tally.frames}  # fmt: skip
    return out


def _eval_frames(frames: Sequence[_Frame], predictions: Mapping[str, np.ndarray] | None = None) -> Iterator[EvalFrame]:
    for f in frames:
        if predictions is None or f.name in predictions:
            yield EvalFrame(f.name, None, None, f.gt, f.valid, theta=f.theta,
                            meta=None if predictions is None else predictions[f.name])  # fmt: skip


def score(
    data: str | os.PathLike[str],
    predictions: str | os.PathLike[str] | Mapping[str, np.ndarray] | Callable[[str], np.ndarray | None],
    split: str = "test",
    kind: str = "distance",
    crop: str | Sequence[int] | None = "auto",
    caps: Sequence[float] = (80.0, 40.0, 30.0),
    allow_missing: bool = False,
    allow_suite_mismatch: bool = False,
    baselines: bool = True,
    out_dir: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Score predictions of any model against the ground truth of ``split`` of ``data`` (module docstring).

    ``predictions``: a folder of files, or (from a training loop) a mapping or a function
    from the frame's name ``"<sequence>/<frame:06d>"`` to a float [H, W] array in metres
    (None: missing). Returns the result written to ``out_dir/score.json`` (and
    ``score.md``); raises UserError (after writing them) when a frame was not scored and
    ``allow_missing`` is off.
    """
    if kind not in ("distance", "depth"):
        raise UserError(f"--kind must be 'distance' or 'depth', got {kind!r}")
    root = Path(data)
    suite = _suite(root)
    frames = _split_frames(root, split, crop, suite)
    if not frames:
        raise UserError(f"{root}: split '{split}' has no frame with ground-truth distance")
    mismatch = _check_suite(root, suite, [f.gt_file for f in frames if f.gt_file], allow_suite_mismatch) if suite else []
    problems: list[str] = []
    loaded: dict[str, np.ndarray] = {}
    modes: dict[str, int] = {}
    cameras: dict[tuple, Any] = {}  # the depth conversion's cameras (_region_prediction)
    if isinstance(predictions, (str, os.PathLike)):
        pred_dir = Path(predictions)
        index = _index_predictions(pred_dir)
        used: set[str] = set()

        def lookup(frame: _Frame) -> tuple[np.ndarray | None, str]:
            for key in frame.candidates():
                if key in index:
                    used.add(key)
                    return read_prediction(index[key]), str(index[key])
            return None, f"{pred_dir}/{frame.candidates()[0]}"
    else:
        get = predictions.get if isinstance(predictions, Mapping) else predictions
        index, used = {}, set()

        def lookup(frame: _Frame) -> tuple[np.ndarray | None, str]:
            value = get(frame.name)
            return (None if value is None else np.asarray(value, dtype=np.float32)), frame.name

    top = max(caps)
    for f in frames:
        try:
            pred, where = lookup(f)
            if pred is None:
                problems.append(f"missing: {where}.npy (or .png) for frame {f.name}")
                continue
            if pred.ndim != 2:
                raise UserError(f"{where}: expected [H, W], got shape {tuple(pred.shape)}")
            region, mode = _region_prediction(pred, f, kind, where, cameras)
        except UserError as err:
            problems.append(str(err))
            continue
        scored = f.valid & (f.gt > 1e-3) & (f.gt <= top)
        bad = scored & ~(np.isfinite(region) & (region > 0))
        if bad.any():
            nan = int((scored & ~np.isfinite(region)).sum())
            problems.append(f"{where}: {int(bad.sum())} of {int(scored.sum())} scored pixels are not a positive finite "
                            f"distance ({nan} NaN or infinite, {int(bad.sum()) - nan} zero or negative)")
            continue
        loaded[f.name] = region
        modes[mode] = modes.get(mode, 0) + 1
    extra = sorted(set(index) - used)
    problems += [f"extra: {index[k]} (no frame of split '{split}' has this name)" for k in extra]
    protocol = Protocol("score", caps=tuple(float(c) for c in caps))
    tally = run(lambda batch: [f.meta for f in batch], _eval_frames(frames, loaded), protocol,
                accumulator=lambda: _MetricAndScaled(protocol.caps))  # fmt: skip
    metric, scaled = tally.accumulator.metric, tally.accumulator.scaled
    entries = caps_json(metric)
    result: dict[str, Any] = {
        "data": str(root),
        "predictions": str(predictions) if isinstance(predictions, (str, os.PathLike)) else "(in memory)",
        "split": split,
        "kind": kind,
        "suite": None if suite is None else {"version": suite.get("version"), "verified": not mismatch,
                                             "mismatch": mismatch},  # fmt: skip
        "region": {"crops": sorted({(c.x0, c.y0, c.width, c.height) for c in (f.crop for f in frames)}),
                   "matched": modes},  # fmt: skip
        "expected_frames": len(frames),
        "frames": tally.frames,
        "problems": problems,
        "complete": tally.frames == len(frames),
        "compare_at": "gt",
        "median_scaling": False,
        "quantity": "distance",
        "metrics": {cap: e["mean"] for cap, e in entries.items()},
        "caps": entries,
        "median_scaled": {cap: e["mean"] for cap, e in caps_json(scaled).items()} if len(scaled) else None,
        "scale_ratio": tally.scale_ratio,
        "bands": tally.bands.results() if tally.bands is not None and tally.frames else None,
        "per_image": per_image_json(metric),
    }
    if baselines:
        result["baselines"] = _baselines(root, frames, crop, protocol.caps, protocol)
    if out_dir is not None:
        write_json(Path(out_dir) / "score.json", result)
        atomic_write_text(Path(out_dir) / "score.md", score_markdown(result))
    if not result["complete"] and not allow_missing:
        raise UserError(f"scored {tally.frames} of {len(frames)} frames ({len(problems)} problem(s), listed above"
                        f"{' and in ' + str(Path(out_dir) / 'score.md') if out_dir is not None else ''}); "
                        "pass --allow-missing to accept a partial score")
    return result


def score_markdown(result: dict[str, Any], title: str = "Predictions") -> str:
    """The score's report: its completeness and problems, fdn eval's table, the median-scaled row beside it."""
    n, expected = result["frames"], result["expected_frames"]
    head = [f"# fdn score: {result['predictions']} on {result['data']} (split {result['split']}, {result['kind']})", ""]
    if result.get("suite"):
        s = result["suite"]
        head.append(f"Suite v{s['version']}: ground truth {'verified against suite.json' if s['verified'] else 'DIFFERS from suite.json (flagged)'}.")
    head.append(f"Scored {n} of {expected} frames" + ("." if n == expected else ": INCOMPLETE, not comparable."))
    matched = ", ".join(f"{k}: {v}" for k, v in result["region"]["matched"].items())
    head.append(f"Region {'; '.join(f'{w}x{h} at ({x0}, {y0})' for x0, y0, w, h in result['region']['crops'])}; "
                f"predictions matched as {matched or 'none'}.")
    if result["problems"]:
        head += ["", f"{len(result['problems'])} problem(s):", *(f"- {p}" for p in result["problems"])]
    body = metrics_markdown(result, title=title, curve=False) if n else "No frame was scored.\n"
    scaled = result.get("median_scaled")
    if scaled:
        cells = " | ".join(f"{cap} m: {m['abs_rel']:.3f}" for cap, m in scaled.items() if m)
        body += f"\nWith per-image median scaling (not the result; the scale check is above): Abs Rel {cells}.\n"
    return "\n".join(head) + "\n\n" + body
