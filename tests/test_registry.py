"""fdn.sources.registry (the one table of layouts) and fdn.sources.vehicle (the one vehicle-data validator).

The layouts are built by hand here (the files each layout is recognised by), and the
validator's thresholds are checked against an independent table of intervals and speeds,
in both modes: the readers' (FormatError at the first error) and the doctor's (collected).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fdn.config import RULES, load_config
from fdn.errors import UserError
from fdn.geometry.camera import FisheyeCamera
from fdn.sources import registry
from fdn.sources.base import FormatError
from fdn.sources.dataset import DatasetFolder
from fdn.sources.kitti import KittiDrive, KittiRaw
from fdn.sources.registry import DATA_FORMATS, LAYOUTS, Layout, detect_layout, open_source, register
from fdn.sources.vehicle import check_interval, check_speed, check_vehicle_series
from fdn.sources.woodscape import SequenceFolder
from fdn.sources.woodscape_release import WoodScapeRelease


@pytest.fixture(scope="module")
def calibration(front_json_path) -> dict:
    return FisheyeCamera.from_woodscape(front_json_path).resized(32, 24).to_woodscape()


def _sequence(folder: Path, calibration: dict, stamps: list[int], speeds: list[float]) -> Path:
    from test_data import write_sequence

    return write_sequence(folder, calibration, speeds, stamps)


def _release_skeleton(root: Path) -> Path:
    for d in ("rgb_images", "previous_images", "vehicle_data/rgb_images", "vehicle_data/previous_images",
              "calibration_data/calibration"):  # fmt: skip
        (root / d).mkdir(parents=True)
    return root


# ----------------------------------------------------------------------------- the table


def test_every_layout_is_detected_and_opened_by_its_reader(tmp_path, calibration) -> None:
    from test_kitti import write_drive

    seq = _sequence(tmp_path / "ds" / "seq", calibration, [0, 100_000, 200_000], [10.0] * 3)
    (tmp_path / "ds" / "manifest.json").write_text(json.dumps({"splits": {"train": ["seq"]}}))
    drive = write_drive(tmp_path / "kitti", depth_gt=False)
    release = _release_skeleton(tmp_path / "release")
    expected = {seq: ("sequence", SequenceFolder), tmp_path / "ds": ("dataset", DatasetFolder),
                drive: ("kitti-drive", KittiDrive), tmp_path / "kitti": ("kitti-raw", KittiRaw),
                release: ("woodscape-release", WoodScapeRelease)}  # fmt: skip
    assert sorted(name for name, _ in expected.values()) == sorted(LAYOUTS)
    for path, (name, reader) in expected.items():
        assert detect_layout(path) == name, path
        if name != "woodscape-release":  # the empty release skeleton has no samples to open
            source = open_source(path)
            assert type(source) is reader and isinstance(source, registry.Source) and source.path == path
    assert DatasetFolder(tmp_path / "ds").sequences("train") == [seq]
    assert KittiRaw(tmp_path / "kitti").drives == [drive]
    # the sequence readers have the interface the datasets read
    assert isinstance(open_source(seq), registry.SequenceSource) and isinstance(open_source(drive), registry.SequenceSource)
    # a data.format value opens its layout whatever the folder looks like; the reader names what is missing
    with pytest.raises(UserError, match="image_02/data"):
        open_source(seq, "kitti")


def test_data_format_choices_are_the_table(tmp_path) -> None:
    assert DATA_FORMATS[0] == "auto"
    assert set(DATA_FORMATS[1:]) == {l.data_format for l in LAYOUTS.values() if l.data_format} == {
        "woodscape", "kitti", "woodscape-release"}  # fmt: skip
    assert RULES[("data", "format")].choices == DATA_FORMATS
    for fmt in DATA_FORMATS:
        assert load_config("smoke", [f"data.format={fmt}"]).data.format == fmt


def test_unknown_folder_names_every_layout(tmp_path) -> None:
    with pytest.raises(UserError) as err:
        detect_layout(tmp_path)
    for layout in LAYOUTS.values():
        assert layout.description in str(err.value)
    assert detect_layout(tmp_path, default="sequence") == "sequence"
    assert detect_layout(tmp_path / "nowhere", default="sequence") == "sequence"
    with pytest.raises(UserError, match="folder not found"):
        detect_layout(tmp_path / "nowhere")


def test_a_new_format_is_one_registration(tmp_path, monkeypatch) -> None:
    class Marker:
        def __init__(self, path: Path) -> None:
            self.path = path

        def validate(self) -> None:
            raise FormatError(f"{self.path / 'MARKER'}: field 'x' is bad")

    monkeypatch.setattr(registry, "LAYOUTS", dict(LAYOUTS))
    register(Layout("marker", "a folder with MARKER", "sequence", lambda p: (p / "MARKER").is_file(), Marker, "marker"))
    (tmp_path / "MARKER").write_text("")
    assert detect_layout(tmp_path) == "marker" and isinstance(open_source(tmp_path, "marker"), Marker)
    with pytest.raises(ValueError, match="twice"):
        register(Layout("marker", "again", "sequence", lambda p: False, Marker))
    with pytest.raises(ValueError, match="two layouts"):
        register(Layout("marker2", "again", "sequence", lambda p: False, Marker, "kitti"))
    # the doctor covers it with the reader's own validate()
    from fdn.sources import doctor

    lines = [p.line() for p in doctor.diagnose(tmp_path).problems]
    assert lines == [f"error: {tmp_path / 'MARKER'}: field 'x' is bad"]
    assert "a folder with MARKER" in doctor.format_report(doctor.diagnose(tmp_path))


# ----------------------------------------------------------------------------- the vehicle-data validator


class Collect:
    def __init__(self) -> None:
        self.errors: list[str] = []
        self.warnings: list[str] = []

    def error(self, message: str) -> None:
        self.errors.append(message)

    def warning(self, message: str) -> None:
        self.warnings.append(message)


# (microseconds between two frames, severity): the readers' error limits 1 ms and 10 s, the
# doctor's warning limit 1 s (at a typical interval of 100 ms, 3 x typical = 0.3 s comes first)
INTERVALS = [(0, "error"), (-5, "error"), (999, "error"), (1_000, None), (100_000, None), (250_000, None),
             (300_001, "warning"), (2_000_000, "warning"), (10_000_000, "warning"), (10_000_001, "error")]  # fmt: skip


@pytest.mark.parametrize("dt_us, severity", INTERVALS)
def test_interval_thresholds_in_both_modes(dt_us: int, severity: str | None) -> None:
    a, b = {"timestamp": 1e6, "ego_speed": 36.0}, {"timestamp": 1e6 + dt_us, "ego_speed": 36.0}
    sink = Collect()
    check_interval(a, b, "a.json", "b.json", sink, typical_us=100_000)
    assert (len(sink.errors), len(sink.warnings)) == ((severity == "error"), (severity == "warning"))
    assert all(m.startswith("b.json: field 'timestamp'") for m in sink.errors + sink.warnings)
    if severity == "error":
        with pytest.raises(FormatError) as err:
            check_interval(a, b, "a.json", "b.json", typical_us=100_000)  # the readers' mode
        assert str(err.value) == sink.errors[0]
    else:
        assert check_interval(a, b, "a.json", "b.json", typical_us=100_000)  # warnings are not the readers'
    if severity == "warning":  # dx = v dt (10 m/s), from fdn.geometry.pose.vehicle_displacement
        assert f"dx = {10.0 * dt_us * 1e-6:.2f} m" in sink.warnings[0]


def test_speed_thresholds_in_both_modes() -> None:
    for kmh, severity in [(0.0, None), (249.0, None), (251.0, "warning"), (-0.1, "error"), (float("nan"), "error")]:
        sink = Collect()
        usable = check_speed(kmh, "v.json", sink)
        assert usable == (severity != "error")
        assert (len(sink.errors), len(sink.warnings)) == ((severity == "error"), (severity == "warning"))
        if severity == "error":
            with pytest.raises(FormatError, match=r"^v\.json: field 'ego_speed' is"):
                check_speed(kmh, "v.json")
    sink = Collect()
    check_speed(97_200.0, "v.json", sink, max_kmh=100_000.0)
    assert sink.warnings == []


def test_series_reports_what_the_reader_raises_first() -> None:
    stamps, speeds = [0, 100_000, 100_000, 50_000, 60_000_000], [10.0, -1.0, 10.0, 10.0, 10.0]
    where, frames = [f"{k}.json" for k in range(5)], list(range(5))
    sink = Collect()
    check_vehicle_series(stamps, speeds, where, frames, sink)
    with pytest.raises(FormatError) as err:
        check_vehicle_series(stamps, speeds, where, frames)
    assert str(err.value) == sink.errors[0] and sink.errors[0].startswith("1.json: field 'ego_speed' is -1.0")
    # frame 1 is unusable: 0 -> 2 is checked (100 ms, fine), 2 -> 3 goes backwards, 3 -> 4 is 59.95 s apart
    assert [m.split(":")[0] for m in sink.errors] == ["1.json", "3.json", "4.json"]
    assert "goes backwards" in sink.errors[1] and "not a neighbouring frame" in sink.errors[2]


@pytest.mark.parametrize("entry, shown", [(123, "123"), (None, "None"), ("", "''"), (["a"], "['a']")])
def test_a_manifest_entry_that_is_no_folder_name_is_one_line_everywhere(tmp_path, capsys, entry, shown) -> None:
    """`"test": [123]`: eval, train and the doctor each stop with one line naming manifest.json,
    the split and the entry (before: a list-wide message, and "" read the dataset as a sequence)."""
    import fdn_cli

    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "manifest.json").write_text(json.dumps({"splits": {"train": ["train/a"], "test": ["test/b", entry]}}))
    field = f"{ds / 'manifest.json'}: field 'splits.test[1]' must be a folder name (a non-empty string), got {shown}"
    with pytest.raises(FormatError) as info:
        DatasetFolder(ds).sequences("train")
    assert str(info.value) == field
    for argv in (["eval", "--checkpoint", "published", "--data", str(ds), "--out", str(tmp_path / "e")],
                 ["train", "--config", "smoke", "--data", str(ds), "--out", str(tmp_path / "t")]):  # fmt: skip
        assert fdn_cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err == f"fdn {argv[0]}: error: {field}", err
    fdn_cli.main(["doctor", str(ds)])
    out = capsys.readouterr()
    assert f"error: {field}" in out.out + out.err and "Traceback" not in out.err
