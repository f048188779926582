"""``fdn doctor DATA``: a preflight of a data folder before training on it.

Detects the layout (fdn.sources.registry: a WoodScape-schema sequence folder, a
dataset with manifest.json, the WoodScape release's pairs, a raw KITTI drive or a
KITTI raw root of date folders) and reads:

* every calibration: field of view, the 90-degree image circle, the range where
  rho(theta) is monotonic (a calibration that turns over inside the image fails);
* every vehicle-data record, with the readers' own checks (fdn.sources.vehicle:
  errors at the readers' thresholds, warnings at the doctor's): missing or
  non-numeric ``ego_speed`` / ``timestamp`` (KITTI: oxts ``vf`` and the timestamps
  files), negative speed (an error) or implausible speed (a warning), time going
  backwards, repeating, under 1 ms or over 10 s apart (errors), and a frame interval long
  for its series, reported with its displacement dx = 0.5 (v_a + v_b) |t_b - t_a|
  (a warning: the signature of unrelated images taken as consecutive frames);
* every frame, decoded in full by the readers' own :func:`fdn.sources.base.read_rgb` (a
  truncated or corrupt file, a grey frame, a FIFO or device named like a frame are errors
  with the message training would stop with; ``--quick``: headers only, as before), and
  its size is its calibration's; nothing that is not a regular file is opened (a FIFO
  would block the doctor);
* a dataset's manifest.json: every entry a relative folder inside the dataset, listed
  once, in one split only (:meth:`fdn.sources.dataset.DatasetFolder.problems`, the check
  every reader applies), every problem reported, the other folders still checked;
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
from fdn.geometry.central import CentralCamera
from fdn.geometry.camera_info import describe
from fdn.sources.base import (MIN_IMAGE_SIDE, check_regular_file, load_calibration, read_json, read_rgb, require_folder,
                              rgb_size)
from fdn.sources.dataset import DatasetFolder
from fdn.sources.kitti import CALIB_FILE, OXTS_FIELDS, KittiDrive, KittiRaw, kitti_speed_kmh, read_calib_cam_to_cam, read_oxts, read_timestamps
from fdn.sources import registry
from fdn.sources.registry import detect_layout, open_source
from fdn.sources.vehicle import (
    MAX_GAP,
    MAX_SPEED_KMH,
    MAX_TIMESTAMP_US,
    NEIGHBOUR_INTERVAL_S,
    check_interval,
    check_intervals,
    check_speed,
    check_timestamp,
    typical_interval_us,
    vehicle_record,
)
from fdn.sources.woodscape import SequenceFolder
from fdn.sources.woodscape_release import (
    RELEASE_LAYOUT,
    ReleaseSample,
    parse_sample_name,
    read_split_file,
    sample_paths,
)

__all__ = ["LAYOUTS", "Problem", "Report", "detect_layout", "diagnose", "format_report"]

#: layout -> description, of the layouts fdn.sources.registry registered at import (the one table;
#: detect_layout is its); the report reads the table itself.
LAYOUTS = {name: layout.description for name, layout in registry.LAYOUTS.items()}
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


# ----------------------------------------------------------------------------- the checks


class _Checker:
    def __init__(self, report: Report, static_kmh: float, max_speed_kmh: float, max_gap: float, max_interval_s: float,
                 snippet_length: int = 3, quick: bool = False):  # fmt: skip
        self.report = report
        self.quick = quick  # frames: headers only (rgb_size) instead of decoding them (read_rgb)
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
    def calibration(self, path: Path) -> Any:
        try:
            check_regular_file(path, "a calibration file")  # before read_text: a FIFO would block it
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:  # MissingDataError too
            self.error(f"{path}: calibration file not found")
            return None
        except UserError as e:  # a folder, a FIFO, a device
            self.error(str(e))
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
        if cam is not None and min(cam.width, cam.height) < MIN_IMAGE_SIDE:  # what training refuses (scaled_crop)
            self.error(f"{path}: fields 'intrinsic.width', 'intrinsic.height' say {cam.width}x{cam.height}: smaller "
                       f"than the minimum {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE} px to train or evaluate on")  # fmt: skip
        self._calib[text] = cam
        return cam

    # -- frames: decoded as the readers decode them, or headers only (--quick)
    def image(self, path: Path, size: tuple[int, int] | None, calib: Path | str) -> None:
        try:
            if self.quick:
                got = rgb_size(path)  # the header: size and colour mode, a truncated file passes
            else:
                img = read_rgb(path)  # the readers' decode: the same message as training's for a bad file
                got = (img.shape[1], img.shape[0])
        except UserError as e:
            self.error(str(e))
            return
        if size is not None and got != size:
            self.error(f"{path}: image is {got[0]}x{got[1]} but {calib} (fields 'intrinsic.width/height' or "
                       f"S_rect_02) is {size[0]}x{size[1]}")  # fmt: skip

    # -- vehicle data (fdn.sources.vehicle: the readers' checks, collected here)
    def vehicle(self, path: Path) -> dict[str, float] | None:
        """One vehicle_data JSON: fields, speed, time stamp; the record when both fields are numbers."""
        try:
            data = read_json(path)
        except UserError as e:
            self.error(str(e))
            return None
        out = vehicle_record(data, path, self, optional=())
        if out is None:
            return None
        check_speed(out["ego_speed"], str(path), self, max_kmh=self.max_speed_kmh)  # reported; the timestamp is still checked
        check_timestamp(out["timestamp"], str(path), self)
        if out["timestamp"] >= MAX_TIMESTAMP_US:
            return None  # reported above; its intervals are not representable (they read as "duplicates")
        return out

    def intervals(self, records: Sequence[tuple[str, dict]]) -> None:
        """Every consecutive pair of a series, against the series' typical frame interval."""
        check_intervals(records, self, self.max_gap, self.max_interval_s)


def _report_series(rep: Any, ck: Any, kind: str, label: str, frames: int, cam: Any,
                   records: Sequence[tuple[str, dict]], static_flags: Sequence[bool]) -> None:
    """One table row for a sequence or a drive; its snippet counts added to the report's totals."""
    typical = typical_interval_us([r["timestamp"] for _, r in records])
    n, dropped = _snippets(static_flags, ck.snippet_length)
    rep.samples += n
    rep.static += dropped
    rep.columns = [kind, "frames", *_CAMERA_COLUMNS, "frame interval ms", "static frames",
                   f"snippets (N={ck.snippet_length})", "static snippets"]  # fmt: skip
    rep.rows.append([label, str(frames), *_camera_cells(cam), f"{typical * 1e-3:.1f}" if typical else "?",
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
    if isinstance(cam, (FisheyeCamera, CentralCamera)):  # any fisheye model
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
    dts = np.array([c["timestamp"] - p["timestamp"] for _, p, c in records], dtype=np.float64)
    typical = float(np.median(dts[dts > 0])) if (dts > 0).any() else None  # us, previous -> current
    for s, prev, cur in records:
        paths = sample_paths(root, s)
        check_interval(prev, cur, str(paths["previous_vehicle"]), str(paths["vehicle"]), ck, typical, ck.max_gap,
                       ck.max_interval_s)  # fmt: skip
    rep.samples = len(samples)
    rep.columns = ["camera", "pairs", "calibrations", *_CAMERA_COLUMNS, "static"]
    for name in sorted(per_cam):
        row = per_cam[name]
        rep.rows.append([name, str(row["n"]), str(len(row["calibs"])), *_camera_cells(row["cam"]), str(row["static"])])
    if typical is not None:
        rep.notes.append(f"typical interval previous -> current: {typical * 1e-3:.1f} ms")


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
        ck.error(f"{path}: no rgb/ folder (expected {registry.LAYOUTS['sequence'].description})")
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
    ck.intervals(records)
    ck.reader_validate(lambda: SequenceFolder(path).validate())
    _report_series(rep, ck, "sequence", label, len(images), cam, records, static_flags)


def _leaf(ck: _Checker, path: Path, label: str) -> None:
    """One folder of a collection, checked as the readers will open it (fdn.data.snippets.open_sequence)."""
    layout = detect_layout(path, kinds=("sequence",), default="sequence")
    _CHECKS.get(layout, _reader_only)(ck, path, label)


def _dataset(ck: _Checker, root: Path, label: str) -> None:
    try:
        folder = DatasetFolder(root)
        problems = folder.problems()  # the readers' rule (DatasetFolder.splits raises the first of these)
        members = folder.members(skip_bad=True)
    except UserError as e:
        ck.error(str(e))
        return
    for message in problems:
        ck.error(message)
    for m in members:
        try:
            require_folder(m.path, "sequence folder", m.where)  # absent, or a file: named as the readers name it
        except UserError as e:
            ck.error(str(e))
            continue
        _leaf(ck, m.path, m.label)
    if ck.report.columns:
        ck.report.columns[0] = "split/sequence"


def _kitti_raw(ck: _Checker, root: Path, label: str) -> None:
    drives = KittiRaw(root).drives
    if not drives:
        ck.error(f"{root}: no drive folders (<date>_drive_<id>_sync with image_02/data and oxts/data)")
    for d in drives:
        _kitti_drive(ck, d, d.name)


def _kitti_drive(ck: _Checker, drive: Path, label: str) -> None:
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
        kmh = kitti_speed_kmh(float(o[vf]), f"{oxts}: line 1", ck)  # the reader's km/h (backwards: an error)
        if kmh is None or not check_speed(kmh, f"{oxts}: line 1", ck, field="vf", max_kmh=ck.max_speed_kmh):
            continue
        static_flags.append(kmh < ck.static_kmh)
        if stamps is not None and int(p.stem) < len(stamps):
            records.append((f"{stamp_file}: line {int(p.stem) + 1}", {"timestamp": stamps[int(p.stem)], "ego_speed": kmh}))
    ck.intervals(records)
    ck.reader_validate(lambda: KittiDrive(drive).validate())
    _report_series(rep, ck, "drive", label, len(images), cam, records, static_flags)


def _reader_only(ck: _Checker, path: Path, label: str) -> None:
    """A layout with no check of its own here: its reader's validate() (it stops at its first problem)."""
    ck.start_folder()
    ck.reader_validate(lambda: open_source(path).validate())


#: The doctor's own checks, by layout (fdn.sources.registry); any other registered layout gets _reader_only.
_CHECKS = {
    "dataset": _dataset,
    "kitti-drive": _kitti_drive,
    "kitti-raw": _kitti_raw,
    "sequence": _sequence,
}


def diagnose(
    data: str | os.PathLike,
    static_kmh: float = 2.0,
    max_speed_kmh: float = MAX_SPEED_KMH,
    max_gap: float = MAX_GAP,
    max_interval_s: float = NEIGHBOUR_INTERVAL_S,
    split: str | os.PathLike | None = None,
    snippet_length: int = 3,
    quick: bool = False,
) -> Report:
    """Check a data folder (see the module docstring); the Report lists the problems.

    ``max_speed_kmh``, ``max_gap`` and ``max_interval_s`` are the warning thresholds of
    fdn.sources.vehicle (the errors are the readers'); ``static_kmh`` and ``snippet_length``
    count the samples training would drop. ``quick``: frames are checked by their headers
    only (size, colour mode), not decoded: a truncated frame then passes.
    """
    root = Path(data)
    layout = detect_layout(root)
    report = Report(layout, root)
    if snippet_length < 2:
        raise UserError(f"--snippet-length must be >= 2, got {snippet_length}")
    ck = _Checker(report, static_kmh, max_speed_kmh, max_gap, max_interval_s, snippet_length, quick)
    if split is not None and layout != "woodscape-release":
        raise UserError(f"--split: only a WoodScape release has split files, {root} is {registry.LAYOUTS[layout].description}")
    if layout == "woodscape-release":
        _release(ck, root, Path(split) if split is not None else None)
    else:
        _CHECKS.get(layout, _reader_only)(ck, root, root.name)
    return report


def format_report(report: Report, max_problems: int = 200) -> str:
    """The table and one line per problem (at most ``max_problems``, then a count)."""
    lines = [f"{report.root}: {registry.LAYOUTS[report.layout].description}"]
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
