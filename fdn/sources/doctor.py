"""``fdn doctor DATA``: a preflight of a data folder before training on it.

Detects the layout (a WoodScape-schema sequence folder, a dataset with
manifest.json, the WoodScape release's pairs, a raw KITTI drive or a KITTI raw
root of date folders) and reads, without decoding any image:

* every calibration: field of view, the 90-degree image circle, the range where
  rho(theta) is monotonic (a calibration that turns over inside the image fails);
* every vehicle-data record: missing or non-numeric ``ego_speed`` / ``timestamp``
  (KITTI: oxts ``vf`` and the timestamps files), negative or implausible speed,
  time going backwards or repeating, and a displacement dx = 0.5 (v_a + v_b)
  |t_b - t_a| implausible for the frame interval (the signature of unrelated
  images taken as consecutive frames);
* every image header: it opens, and its size is its calibration's;
* how many training samples would be dropped as static (a frame under ``--static-kmh``,
  paper: 2 km/h): pairs of a release, N-frame snippets (``--snippet-length``, paper: 3)
  of a sequence.

Unlike the readers, which stop at their first problem, it reports every problem
it finds; on a sequence folder or KITTI drive where it found none it then runs the
reader's own ``validate()`` (what training runs first), which also checks the sizes
of distance maps and masks. It prints a short table and one line per problem naming
the file and the field,
and exits with status 1 when there is an error (0 with warnings only).
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from fdn.errors import UserError
from fdn.geometry.camera import CalibrationError, FisheyeCamera
from fdn.geometry.camera_info import describe
from fdn.sources.base import image_size, is_woodscape_release, load_calibration, read_json
from fdn.sources.kitti import CALIB_FILE, OXTS_FIELDS, KittiDrive, is_kitti_drive, read_calib_cam_to_cam, read_oxts, read_timestamps
from fdn.sources.woodscape import MIN_FRAME_INTERVAL_US, SequenceFolder
from fdn.sources.woodscape_release import (
    RELEASE_LAYOUT,
    ReleaseSample,
    parse_sample_name,
    read_split_file,
    sample_paths,
)

__all__ = ["LAYOUTS", "Problem", "Report", "detect_layout", "diagnose", "format_report"]

LAYOUTS = {
    "woodscape-release": f"a WoodScape release ({RELEASE_LAYOUT})",
    "dataset": "a dataset folder with manifest.json {\"splits\": {...}} (fdn synth dataset)",
    "sequence": "a sequence folder (calibration.json, rgb/ or rgb_images/, vehicle_data/)",
    "kitti-drive": "a raw KITTI drive (image_02/data, oxts/data, ../calib_cam_to_cam.txt)",
    "kitti-raw": "a KITTI raw root (<date>/calib_cam_to_cam.txt, <date>/<date>_drive_<id>_sync/)",
}
_IMAGE_EXT = (".png", ".jpg", ".jpeg")


@dataclass
class Problem:
    severity: str  # "error" | "warning"
    message: str  # names the file and the field

    def line(self) -> str:
        return f"{self.severity}: {self.message}"


@dataclass
class Report:
    layout: str
    root: Path
    columns: list[str] = field(default_factory=list)
    rows: list[list[str]] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    samples: int = 0  # training samples: pairs of a release, N-frame snippets of sequences
    static: int = 0  # of those, dropped as static (a frame under the threshold)
    notes: list[str] = field(default_factory=list)

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]

    @property
    def warnings(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "warning"]


def detect_layout(path: str | os.PathLike) -> str:
    """The layout of ``path`` (a key of LAYOUTS); UserError naming every layout it expected."""
    p = Path(path)
    if not p.is_dir():
        raise UserError(f"{p}: folder not found")
    if is_woodscape_release(p):
        return "woodscape-release"
    if (p / "manifest.json").is_file():
        return "dataset"
    if is_kitti_drive(p):
        return "kitti-drive"
    if any((d / CALIB_FILE).is_file() for d in p.iterdir() if d.is_dir()) or (p / CALIB_FILE).is_file():
        return "kitti-raw"
    if any((p / d).is_dir() for d in ("rgb", "rgb_images")) and (
        (p / "calibration.json").is_file() or (p / "calibration").is_dir()
    ):
        return "sequence"
    raise UserError(f"{p}: layout not recognised; expected " + "; or ".join(LAYOUTS.values()))


# ----------------------------------------------------------------------------- the checks


class _Checker:
    def __init__(self, report: Report, static_kmh: float, max_speed_kmh: float, max_gap: float, max_interval_s: float,
                 snippet_length: int = 3):  # fmt: skip
        self.report = report
        self.snippet_length = snippet_length
        self.static_kmh = static_kmh
        self.max_speed_kmh = max_speed_kmh
        self.max_gap = max_gap
        self.max_interval_s = max_interval_s
        self._calib: dict[str, Any] = {}  # file content -> camera (or None when broken)
        self._folder_start = 0  # index of the first problem of the folder being checked

    def error(self, message: str) -> None:
        self.report.problems.append(Problem("error", message))

    def warning(self, message: str) -> None:
        self.report.problems.append(Problem("warning", message))

    def reader_validate(self, check: Any) -> None:
        """The reader's own preflight (``validate()``, what training runs first), when the checks
        above found no error in this folder: it also covers what they do not (distance and
        mask sizes); it stops at its first problem, so it adds at most one line."""
        before = len(self.report.errors)
        if any(p.severity == "error" for p in self.report.problems[self._folder_start :]):
            return
        try:
            check()
        except UserError as e:
            if len(self.report.errors) == before:
                self.error(str(e))

    def start_folder(self) -> None:
        self._folder_start = len(self.report.problems)

    # -- calibration
    def calibration(self, path: Path) -> FisheyeCamera | None:
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            self.error(f"{path}: calibration file not found")
            return None
        except OSError as e:
            self.error(f"{path}: cannot read ({e.strerror})")
            return None
        if text in self._calib:
            return self._calib[text]
        try:
            cam = load_calibration(path)
        except UserError as e:
            self.error(str(e))
            cam = None
        self._calib[text] = cam
        return cam

    # -- images (headers only)
    def image(self, path: Path, size: tuple[int, int] | None, calib: Path | str) -> None:
        try:
            got = image_size(path)  # the header only; pixels are not decoded
        except UserError as e:
            self.error(str(e))
            return
        if size is not None and got != size:
            self.error(f"{path}: image is {got[0]}x{got[1]} but {calib} (fields 'intrinsic.width/height' or "
                       f"S_rect_02) is {size[0]}x{size[1]}")  # fmt: skip

    # -- vehicle data
    def vehicle(self, path: Path) -> dict[str, float] | None:
        try:
            data = read_json(path)
        except UserError as e:
            self.error(str(e))
            return None
        if not isinstance(data, dict):
            self.error(f"{path}: expected a JSON object with 'timestamp' and 'ego_speed'")
            return None
        out: dict[str, float] = {}
        for key in ("timestamp", "ego_speed"):
            if key not in data:
                self.error(f"{path}: field '{key}' missing")
                continue
            v = data[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                self.error(f"{path}: field '{key}' is not a number: {v!r}")
                continue
            out[key] = float(v)
        if len(out) < 2:
            return None
        self.speed(out["ego_speed"], f"{path}: field 'ego_speed'")  # reported; the timestamp is still checked
        return out

    def speed(self, kmh: float, where: str) -> bool:
        if kmh < 0:
            self.error(f"{where}: negative speed {kmh:g} km/h")
            return False
        if kmh > self.max_speed_kmh:
            self.error(f"{where}: implausible speed {kmh:g} km/h (> {self.max_speed_kmh:g}; km/h expected)")
            return False
        return True

    def interval(self, a: dict[str, float], b: dict[str, float], where_a: str, where_b: str,
                 typical_s: float | None) -> None:  # fmt: skip
        """Time must go forward from record a to record b; dx must fit the frame interval."""
        dt = (b["timestamp"] - a["timestamp"]) * 1e-6
        if dt == 0:
            self.error(f"{where_b}: field 'timestamp' repeats {where_a}'s ({b['timestamp']:.0f} us)")
            return
        if dt < 0:
            self.error(f"{where_b}: field 'timestamp' {b['timestamp']:.0f} us goes backwards from {where_a}'s "
                       f"{a['timestamp']:.0f} us")  # fmt: skip
            return
        if dt * 1e6 < MIN_FRAME_INTERVAL_US:
            self.error(f"{where_b}: field 'timestamp': {dt * 1e6:g} us after {where_a}: timestamps must be "
                       "microseconds (these look like seconds or milliseconds)")  # fmt: skip
            return
        dx = 0.5 * (a["ego_speed"] + b["ego_speed"]) / 3.6 * dt
        limit = self.max_interval_s if typical_s is None else min(self.max_interval_s, self.max_gap * typical_s)
        if dt > limit:
            typ = "" if typical_s is None else f", typical frame interval {typical_s * 1e3:.0f} ms"
            self.error(f"{where_b}: field 'timestamp': {dt:.3f} s after {where_a} (dx = {dx:.2f} m{typ}): "
                       "not a neighbouring frame")  # fmt: skip
        accel = abs(b["ego_speed"] - a["ego_speed"]) / 3.6 / dt
        if accel > 15.0:
            self.warning(f"{where_b}: field 'ego_speed' changes by {accel:.1f} m/s^2 from {where_a} (> 1.5 g)")


def _typical_interval_s(records: Sequence[tuple[str, dict]]) -> float | None:
    """Median positive frame interval in seconds of (where, vehicle record) pairs, or None."""
    dts = [(b["timestamp"] - a["timestamp"]) * 1e-6 for (_, a), (_, b) in zip(records, records[1:])]
    positive = [d for d in dts if d > 0]
    return float(np.median(positive)) if positive else None


def _check_intervals(ck: Any, records: Sequence[tuple[str, dict]]) -> None:
    """Every consecutive pair of a series against the series' typical frame interval."""
    typical = _typical_interval_s(records)
    for (wa, a), (wb, b) in zip(records, records[1:]):
        ck.interval(a, b, wa, wb, typical)


def _report_series(rep: Any, ck: Any, kind: str, label: str, frames: int, cam: Any,
                   records: Sequence[tuple[str, dict]], static_flags: Sequence[bool]) -> None:
    """One table row for a sequence or a drive; its snippet counts added to the report's totals."""
    typical = _typical_interval_s(records)
    n, dropped = _snippets(static_flags, ck.snippet_length)
    rep.samples += n
    rep.static += dropped
    rep.columns = [kind, "frames", *_CAMERA_COLUMNS, "frame interval ms", "static frames",
                   f"snippets (N={ck.snippet_length})", "static snippets"]  # fmt: skip
    rep.rows.append([label, str(frames), *_camera_cells(cam), f"{typical * 1e3:.1f}" if typical else "?",
                     str(sum(static_flags)), str(n), str(dropped)])  # fmt: skip


def _snippets(static: Sequence[bool], n: int) -> tuple[int, int]:
    """(N-frame snippets of a sequence, those with a static frame): what SnippetDataset keeps and drops."""
    flags = np.asarray(static, dtype=np.int64)
    if len(flags) < n:
        return 0, 0
    per_window = np.convolve(flags, np.ones(n, dtype=np.int64), mode="valid")
    return int(per_window.size), int((per_window > 0).sum())


def _camera_cells(cam: Any) -> list[str]:
    if cam is None:
        return ["?", "?", "?", "?"]
    if isinstance(cam, FisheyeCamera):
        info = describe(cam)
        return [f"{cam.width}x{cam.height}", f"{info['fov_horizontal_deg']:.0f}x{info['fov_vertical_deg']:.0f}",
                f"{info['image_circle_90deg_radius_px']:.0f}", f"{info['theta_max_deg']:.0f}"]  # fmt: skip
    fov_h = 2 * math.degrees(math.atan2(cam.width / 2, cam.fx))
    fov_v = 2 * math.degrees(math.atan2(cam.height / 2, cam.fy))
    return [f"{cam.width}x{cam.height}", f"{fov_h:.0f}x{fov_v:.0f}", "-", "-"]


_CAMERA_COLUMNS = ["size", "fov deg (h x v)", "90deg circle px", "monotonic to deg"]


def _release(ck: _Checker, root: Path, split: Path | None) -> None:
    rep = ck.report
    if split is not None:
        try:
            samples = read_split_file(split)
        except UserError as e:
            ck.error(str(e))
            return
    else:
        samples = []
        for p in sorted((root / "rgb_images").iterdir()) if (root / "rgb_images").is_dir() else []:
            if p.suffix.lower() in _IMAGE_EXT and not p.name.startswith("."):
                try:
                    samples.append(parse_sample_name(p.name, str(p)))
                except UserError as e:
                    ck.error(str(e))
    for folder in ("previous_images", "vehicle_data/rgb_images", "vehicle_data/previous_images",
                   "calibration_data/calibration"):  # fmt: skip
        if not (root / folder).is_dir():
            ck.error(f"{root / folder}: folder missing (expected {RELEASE_LAYOUT})")
    listed = {s.id for s in samples}
    if (root / "previous_images").is_dir():
        for p in sorted((root / "previous_images").glob("*_prev.png")):
            if p.name[: -len("_prev.png")] not in listed and split is None:
                ck.warning(f"{p}: previous image without rgb_images/{p.name[: -len('_prev.png')]}.png")
    per_cam: dict[str, dict[str, Any]] = defaultdict(lambda: {"n": 0, "static": 0, "calibs": set(), "cam": None})
    records: list[tuple[ReleaseSample, dict, dict]] = []
    for s in samples:
        paths = sample_paths(root, s)
        row = per_cam[s.camera]
        row["n"] += 1
        cam = ck.calibration(paths["calibration"])
        if cam is not None:
            row["calibs"].add(json.dumps(cam.to_woodscape(), sort_keys=True))
            row["cam"] = row["cam"] or cam
            if cam.name and cam.name != s.camera:
                ck.error(f"{paths['calibration']}: field 'name' is {cam.name!r} but the sample is of camera {s.camera}")
        size = (cam.width, cam.height) if cam is not None else None
        ck.image(paths["image"], size, paths["calibration"])
        ck.image(paths["previous_image"], size, paths["calibration"])
        prev, cur = ck.vehicle(paths["previous_vehicle"]), ck.vehicle(paths["vehicle"])
        if prev is not None and cur is not None:
            records.append((s, prev, cur))
            if min(prev["ego_speed"], cur["ego_speed"]) < ck.static_kmh:
                row["static"] += 1
                rep.static += 1
    dts = [(c["timestamp"] - p["timestamp"]) * 1e-6 for _, p, c in records]
    positive = [d for d in dts if d > 0]
    typical = float(np.median(positive)) if positive else None
    for s, prev, cur in records:
        paths = sample_paths(root, s)
        ck.interval(prev, cur, str(paths["previous_vehicle"]), str(paths["vehicle"]), typical)
    rep.samples = len(samples)
    rep.columns = ["camera", "pairs", "calibrations", *_CAMERA_COLUMNS, "static"]
    for name in sorted(per_cam):
        row = per_cam[name]
        rep.rows.append([name, str(row["n"]), str(len(row["calibs"])), *_camera_cells(row["cam"]), str(row["static"])])
    if typical is not None:
        rep.notes.append(f"typical interval previous -> current: {typical * 1e3:.1f} ms")


def _sequence(ck: _Checker, path: Path, label: str) -> None:
    rep = ck.report
    ck.start_folder()
    rgb_dir = next((path / d for d in ("rgb", "rgb_images") if (path / d).is_dir()), None)
    calib = path / "calibration.json"
    if not calib.is_file() and (path / "calibration").is_dir():
        files = sorted((path / "calibration").glob("*.json"))
        if len(files) != 1:
            ck.error(f"{path / 'calibration'}: {len(files)} calibration files, a sequence folder has one")
            return
        calib = files[0]
    cam = ck.calibration(calib)
    if rgb_dir is None:
        ck.error(f"{path}: no rgb/ folder (expected {LAYOUTS['sequence']})")
        return
    images = sorted(p for p in rgb_dir.iterdir() if p.suffix.lower() in _IMAGE_EXT and not p.name.startswith("."))
    if not images:
        ck.error(f"{rgb_dir}: no images")
    records: list[tuple[str, dict]] = []
    static_flags = []
    for p in images:
        ck.image(p, (cam.width, cam.height) if cam is not None else None, calib)
        vpath = path / "vehicle_data" / f"{p.stem}.json"
        v = ck.vehicle(vpath)
        if v is not None:
            records.append((str(vpath), v))
        static_flags.append(v is not None and v["ego_speed"] < ck.static_kmh)
    _check_intervals(ck, records)
    ck.reader_validate(lambda: SequenceFolder(path).validate())
    _report_series(rep, ck, "sequence", label, len(images), cam, records, static_flags)


def _dataset(ck: _Checker, root: Path) -> None:
    manifest = root / "manifest.json"
    try:
        splits = read_json(manifest)["splits"]
        assert isinstance(splits, dict)
    except UserError as e:
        ck.error(str(e))
        return
    except (KeyError, TypeError, AssertionError):
        ck.error(f"{manifest}: field 'splits' missing or not an object")
        return
    for split, seqs in splits.items():
        for rel in seqs:
            p = Path(rel) if os.path.isabs(rel) else root / rel
            if not p.is_dir():
                ck.error(f"{manifest}: field 'splits.{split}': sequence folder {p} missing")
                continue
            _sequence(ck, p, f"{split}/{Path(rel).name}")
    ck.report.columns[0] = "split/sequence"


def _kitti_drive(ck: _Checker, drive: Path) -> None:
    rep = ck.report
    ck.start_folder()
    calib = next((p for p in (drive.parent / CALIB_FILE, drive / CALIB_FILE) if p.is_file()), None)
    cam = None
    if calib is None:
        ck.error(f"{drive.parent / CALIB_FILE}: calibration file not found")
    else:
        try:
            cam = read_calib_cam_to_cam(calib, "02")
        except (UserError, CalibrationError) as e:
            ck.error(str(e))
    images = sorted((drive / "image_02" / "data").glob("*.png"))
    stamps = None
    for sensor in ("image_02", "oxts"):
        f = drive / sensor / "timestamps.txt"
        if f.is_file():
            try:
                stamps, stamp_file = read_timestamps(f), f
            except UserError as e:
                ck.error(str(e))
            break
    if stamps is None:
        ck.error(f"{drive}: no image_02/timestamps.txt or oxts/timestamps.txt (field 'timestamp')")
    elif len(stamps) < len(images):
        ck.error(f"{stamp_file}: {len(stamps)} lines for {len(images)} images")
    records, static_flags = [], []
    vf = OXTS_FIELDS.index("vf")
    for k, p in enumerate(images):
        ck.image(p, (cam.width, cam.height) if cam is not None else None, calib or "calib_cam_to_cam.txt")
        oxts = drive / "oxts" / "data" / f"{p.stem}.txt"
        try:
            o = read_oxts(oxts)
        except UserError as e:
            ck.error(str(e))
            continue
        kmh = 3.6 * float(o[vf])
        # vf is signed (reversing): the paper's speed is its magnitude
        if not ck.speed(abs(kmh), f"{oxts}: field 'vf'"):
            continue
        static_flags.append(abs(kmh) < ck.static_kmh)
        if stamps is not None and int(p.stem) < len(stamps):
            records.append((f"{stamp_file}: line {int(p.stem) + 1}", {"timestamp": stamps[int(p.stem)], "ego_speed": abs(kmh)}))
    _check_intervals(ck, records)
    ck.reader_validate(lambda: KittiDrive(drive).validate())
    _report_series(rep, ck, "drive", drive.name, len(images), cam, records, static_flags)


def diagnose(
    data: str | os.PathLike,
    static_kmh: float = 2.0,
    max_speed_kmh: float = 250.0,
    max_gap: float = 3.0,
    max_interval_s: float = 1.0,
    split: str | os.PathLike | None = None,
    snippet_length: int = 3,
) -> Report:
    """Check a data folder (see the module docstring); the Report lists the problems."""
    root = Path(data)
    layout = detect_layout(root)
    report = Report(layout, root)
    if snippet_length < 2:
        raise UserError(f"--snippet-length must be >= 2, got {snippet_length}")
    ck = _Checker(report, static_kmh, max_speed_kmh, max_gap, max_interval_s, snippet_length)
    if split is not None and layout != "woodscape-release":
        raise UserError(f"--split: only a WoodScape release has split files, {root} is {LAYOUTS[layout]}")
    if layout == "woodscape-release":
        _release(ck, root, Path(split) if split is not None else None)
    elif layout == "dataset":
        _dataset(ck, root)
    elif layout == "sequence":
        _sequence(ck, root, root.name)
    elif layout == "kitti-drive":
        _kitti_drive(ck, root)
    else:
        drives = sorted(d for date in root.iterdir() if date.is_dir() for d in date.iterdir() if is_kitti_drive(d))
        if (root / CALIB_FILE).is_file():
            drives += sorted(d for d in root.iterdir() if is_kitti_drive(d))
        if not drives:
            ck.error(f"{root}: no drive folders (<date>_drive_<id>_sync with image_02/data and oxts/data)")
        for d in drives:
            _kitti_drive(ck, d)
    return report


def format_report(report: Report, max_problems: int = 200) -> str:
    """The table and one line per problem (at most ``max_problems``, then a count)."""
    lines = [f"{report.root}: {LAYOUTS[report.layout]}"]
    if report.rows:
        table = [report.columns, *report.rows]
        widths = [max(len(r[i]) for r in table) for i in range(len(report.columns))]
        for k, r in enumerate(table):
            lines.append("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
            if k == 0:
                lines.append("  " + "  ".join("-" * w for w in widths))
    lines += report.notes
    lines.append(f"{report.samples} training samples, {report.static} would be dropped as static; "
                 f"{len(report.errors)} errors, {len(report.warnings)} warnings")  # fmt: skip
    for p in report.problems[:max_problems]:
        lines.append(p.line())
    if len(report.problems) > max_problems:
        lines.append(f"... and {len(report.problems) - max_problems} more problems")
    return "\n".join(lines)
