"""``fdn doctor``: layout detection and the preflight checks, on rendered folders with
planted faults (each fault must be reported naming its file and field, and turn the exit
status non-zero; the clean folders must pass with no problem at all)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fdn.errors import UserError
from fdn.sources.doctor import detect_layout, diagnose
from fdn_cli.doctor import main


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> dict[str, Path]:
    """A tiny release (FV + MVL, 4 pairs), its sequence folders, and a dataset with a manifest."""
    from synth.release import render_release_dataset

    tmp = tmp_path_factory.mktemp("doctor")
    cfg = tmp / "tiny.toml"
    cfg.write_text('frames = 3\nsize = "32x24"\nfps = 10\nshading = "albedo"\n[splits.train]\ncity = [1]\n')
    release = tmp / "release"
    render_release_dataset(cfg, release, cameras=("FV", "MVL"), progress=False, albedo_samples=1)
    seqs = release / "synthetic" / "sequences"
    dataset = tmp / "dataset"
    shutil.copytree(seqs, dataset)
    (dataset / "manifest.json").write_text(json.dumps({"splits": {"train": ["train/city_0001_FV", "train/city_0001_MVL"]}}))
    return {"release": release, "sequence": seqs / "train" / "city_0001_FV", "dataset": dataset}


def _copy(src: Path, tmp: Path) -> Path:
    dst = tmp / src.name
    shutil.copytree(src, dst)
    return dst


def _edit(path: Path, **fields) -> None:
    data = json.loads(path.read_text())
    data.update(fields)
    path.write_text(json.dumps(data))


def _lines(report) -> list[str]:
    return [p.line() for p in report.problems]


@pytest.mark.slow
def test_layouts_are_detected_and_clean_folders_pass(rendered, capsys) -> None:
    assert detect_layout(rendered["release"]) == "woodscape-release"
    assert detect_layout(rendered["sequence"]) == "sequence"
    assert detect_layout(rendered["dataset"]) == "dataset"
    for key in ("release", "sequence", "dataset"):
        rep = diagnose(rendered[key])
        assert rep.problems == [], (key, _lines(rep))
    rep = diagnose(rendered["release"])
    assert rep.samples == 4 and rep.static == 0
    assert [r[0] for r in rep.rows] == ["FV", "MVL"]
    assert main([str(rendered["release"])]) == 0
    out = capsys.readouterr().out
    assert "woodscape" in out.lower() and "0 errors" in out


def test_unknown_layout_names_what_was_expected(tmp_path) -> None:
    (tmp_path / "images").mkdir()
    with pytest.raises(UserError, match="manifest.json.*calibration.json|calibration.json.*manifest.json"):
        detect_layout(tmp_path)


@pytest.mark.slow
def test_release_faults_are_reported_by_file_and_field(rendered, tmp_path) -> None:
    ws = _copy(rendered["release"], tmp_path)
    ids = sorted(p.stem for p in (ws / "rgb_images").iterdir())
    a, b, c, d = ids
    vd = ws / "vehicle_data"
    _edit(vd / "rgb_images" / f"{a}.json", ego_speed="fast")  # non-numeric
    (vd / "previous_images" / f"{b}.json").unlink()  # missing
    _edit(vd / "rgb_images" / f"{c}.json", timestamp=json.loads((vd / "previous_images" / f"{c}.json").read_text())["timestamp"])  # repeats
    _edit(vd / "previous_images" / f"{d}.json", ego_speed=1.0)  # static, not an error
    # an image of another size than its calibration
    img = cv2.imread(str(ws / "previous_images" / f"{d}_prev.png"))
    cv2.imwrite(str(ws / "previous_images" / f"{d}_prev.png"), cv2.resize(img, (16, 12)))
    rep = diagnose(ws)
    lines = _lines(rep)
    assert any(f"rgb_images/{a}.json: field 'ego_speed' is not a number" in s for s in lines), lines
    assert any(f"previous_images/{b}.json: file not found" in s for s in lines), lines
    assert any(f"rgb_images/{c}.json: field 'timestamp' repeats" in s for s in lines), lines
    assert any(f"{d}_prev.png: image is 16x12" in s for s in lines), lines
    assert rep.static == 1 and len(rep.errors) == 4, lines
    assert main([str(ws)]) == 1


@pytest.mark.slow
def test_unrelated_frames_and_bad_calibrations(rendered, tmp_path) -> None:
    ws = _copy(rendered["release"], tmp_path)
    ids = sorted(p.stem for p in (ws / "rgb_images").iterdir())
    # a previous image 40 s before its current one: the dx of unrelated frames
    prev = ws / "vehicle_data" / "previous_images" / f"{ids[0]}.json"
    _edit(prev, timestamp=json.loads(prev.read_text())["timestamp"] - 40_000_000)
    # negative speed; a calibration of another camera; a polynomial that turns over in the image
    _edit(ws / "vehicle_data" / "rgb_images" / f"{ids[1]}.json", ego_speed=-5.0)
    _edit(ws / "calibration_data" / "calibration" / f"{ids[2]}.json", name="RV")
    cal = ws / "calibration_data" / "calibration" / f"{ids[3]}.json"
    data = json.loads(cal.read_text())
    data["intrinsic"]["k2"] = -40.0
    cal.write_text(json.dumps(data))
    lines = _lines(diagnose(ws))
    assert any(f"rgb_images/{ids[0]}.json: field 'timestamp'" in s and "not a neighbouring frame" in s for s in lines), lines
    # the readers' message (fdn.sources.vehicle.check_speed), which the doctor now shares
    assert any(f"{ids[1]}.json: field 'ego_speed' is -5.0 km/h: negative" in s for s in lines), lines
    assert any(f"{ids[2]}.json: field 'name' is 'RV'" in s for s in lines), lines
    assert any(f"{ids[3]}.json" in s and "intrinsic.k" in s for s in lines), lines


@pytest.mark.slow
def test_sequence_time_going_backwards_and_speed_units(rendered, tmp_path) -> None:
    seq = _copy(rendered["sequence"], tmp_path)
    _edit(seq / "vehicle_data" / "000002.json", timestamp=0)  # before frame 1
    _edit(seq / "vehicle_data" / "000001.json", ego_speed=27.0 * 3600)  # m/h instead of km/h
    lines = _lines(diagnose(seq))
    assert any("000002.json: field 'timestamp' 0 us goes backwards" in s for s in lines), lines
    assert any("000001.json: field 'ego_speed': implausible speed" in s for s in lines), lines
    # what only the reader's own validate() checks: a distance map of another size
    seq3 = tmp_path / "distance"
    shutil.copytree(rendered["sequence"], seq3)
    np.save(seq3 / "distance" / "000001.npy", np.ones((5, 7), np.float32))
    lines = _lines(diagnose(seq3))
    assert len(lines) == 1 and "000001.npy" in lines[0], lines
    seq2 = tmp_path / "seconds"
    shutil.copytree(rendered["sequence"], seq2)
    for k in range(3):  # timestamps written in seconds
        _edit(seq2 / "vehicle_data" / f"{k:06d}.json", timestamp=0.1 * k)
    lines = _lines(diagnose(seq2))
    assert any("000001.json: field 'timestamp'" in s and "must be microseconds" in s for s in lines), lines
    ds = _copy(rendered["dataset"], tmp_path)
    # the static count is what training drops: checked against SnippetDataset itself
    _edit(ds / "train" / "city_0001_MVL" / "vehicle_data" / "000001.json", ego_speed=1.5)
    rep = diagnose(ds)
    from fdn.config import DataConfig
    from fdn.data.snippets import SnippetDataset

    snippets = SnippetDataset([ds / "train" / "city_0001_FV", ds / "train" / "city_0001_MVL"],
                              DataConfig(crop=[], width=32, height=32, snippet_length=3))  # fmt: skip
    assert (rep.samples, rep.static) == (len(snippets) + snippets.num_static_dropped, snippets.num_static_dropped) == (2, 1)
    shutil.rmtree(ds / "train" / "city_0001_MVL")
    lines = _lines(diagnose(ds))
    assert any("manifest.json: field 'splits.train[1]'" in s and "city_0001_MVL" in s for s in lines), lines


def test_kitti_drive(tmp_path) -> None:
    from test_kitti import write_drive

    drive = write_drive(tmp_path, depth_gt=False)
    assert detect_layout(tmp_path) == "kitti-raw" and detect_layout(drive) == "kitti-drive"
    rep = diagnose(tmp_path)
    assert rep.problems == [], _lines(rep)
    first = sorted((drive / "oxts" / "data").iterdir())[0]
    values = first.read_text().split()
    values[8] = "nan?"
    first.write_text(" ".join(values) + "\n")
    lines = _lines(diagnose(drive))
    assert any(first.name in s for s in lines) and len(lines) >= 1, lines
    assert main([str(drive)]) == 1
