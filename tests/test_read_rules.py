"""The read side of issue 22: one validity rule for the readers (train, eval) and ``fdn doctor``.

Manifests (duplicated, absolute, escaping entries, a folder in two splits) and dataset
configs (one scene under two spellings), FIFOs named like a frame, truncated and grey
frames, images too small to train on, and the wording of errors that named the wrong
fault. Each test builds its own tiny sequence folders (random pixels, no rendering) and
asserts that the reader and the doctor give the same one line. The catalogue is
docs/FAULTS.md.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fdn.config import DataConfig, load_config
from fdn.data.preprocessing import DataError
from fdn.data.snippets import FrameDataset, SnippetDataset, sequences_for_split
from fdn.errors import UserError
from fdn.geometry.camera import CalibrationError, FisheyeCamera
from fdn.sources.base import MIN_IMAGE_SIDE, FormatError, load_calibration, read_rgb
from fdn.sources.dataset import DatasetFolder
from fdn.sources.doctor import diagnose
from fdn.sources.woodscape import SequenceFolder
from test_data import write_sequence

W, H = 64, 48


@pytest.fixture(scope="module")
def calib64(front_json_path) -> dict:
    """The real front camera at 64x48, as a WoodScape dict."""
    return FisheyeCamera.from_woodscape(front_json_path).resized(W, H).to_woodscape()


def _seq(folder: Path, calib: dict, frames: int = 4) -> Path:
    return write_sequence(folder, calib, [20.0] * frames, seed=3)


def _errors(report) -> list[str]:
    return [p.message for p in report.errors]


def _cli(argv: list[str], capsys) -> tuple[int, str, str]:
    import fdn_cli

    try:
        code = fdn_cli.main(argv)
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return int(code or 0), out.out, out.err


def _within(seconds: float, fn):
    """fn() in a daemon thread; fails the test (instead of hanging it) when it does not return in time."""
    result: dict = {}

    def run() -> None:
        try:
            result["value"] = fn()
        except BaseException as e:  # noqa: BLE001 (re-raised below, in the test's thread)
            result["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"still running after {seconds} s (blocked opening a FIFO?)"
    if "error" in result:
        raise result["error"]
    return result["value"]


# ============================================================================ manifests


@pytest.mark.parametrize(
    "splits, field, needle",
    [
        ({"train": ["ABS"]}, "splits.train[0]", "is an absolute path"),
        ({"train": ["../outside/a"]}, "splits.train[0]", "leaves the dataset folder"),
        ({"train": ["train/../train/a"]}, "splits.train[0]", "without '..' components"),  # inside, but still refused
        ({"train": ["."]}, "splits.train[0]", "names it itself"),
        ({"train": ["train/a", "./train//a/"]}, "splits.train[1]", "is listed twice: 'splits.train[0]' is the same folder 'train/a'"),
        ({"train": ["train/a"], "test": ["train/a/."]}, "splits.test[0]",
         "is also in 'splits.train[0]' (the same folder 'train/a'): a sequence in two splits, a test-set leak"),
    ],
)
def test_manifest_entries_absolute_escaping_duplicated_or_in_two_splits(tmp_path, capsys, calib64, splits, field,
                                                                         needle) -> None:  # fmt: skip
    """Refused after os.path.normpath, in one line naming manifest.json and the entry: by the reader
    (DatasetFolder.splits: train, eval and score go through it), by `fdn train` / `fdn eval` before any
    work, and reported by `fdn doctor`, which still checks the manifest's other folders."""
    ds = tmp_path / "ds"
    _seq(ds / "train" / "a", calib64)
    _seq(ds / "val" / "b", calib64)
    splits = {k: [str(ds / "train" / "a") if e == "ABS" else e for e in v] for k, v in splits.items()}
    splits["val"] = ["val/b"]
    (ds / "manifest.json").write_text(json.dumps({"splits": splits}))
    with pytest.raises(FormatError) as info:
        DatasetFolder(ds).sequences("val")  # any split: the manifest is read whole
    message = str(info.value)
    assert message.startswith(f"{ds / 'manifest.json'}: field '{field}'") and needle in message, message
    assert "\n" not in message
    with pytest.raises(DataError, match="^" + message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")
                       .replace("]", r"\]").replace(".", r"\.") + "$"):  # fmt: skip
        sequences_for_split(DataConfig(dataset=str(ds)), "val")
    for argv in (["eval", "--checkpoint", "published", "--data", str(ds), "--out", str(tmp_path / "e")],
                 ["train", "--config", "smoke", "--data", str(ds), "--out", str(tmp_path / "t")]):  # fmt: skip
        code, _, err = _cli(argv, capsys)
        assert (code, err.strip()) == (2, f"fdn {argv[0]}: error: {message}"), err
        assert not {"metrics.json", "checkpoints"} & {q.name for q in (tmp_path / argv[0][0]).glob("*")}
    rep = diagnose(ds)
    assert message in _errors(rep) and len(rep.errors) == 1, _errors(rep)
    assert "val/b" in [r[0] for r in rep.rows]  # the other folders are still checked
    code, out, err = _cli(["doctor", str(ds)], capsys)
    assert code == 1 and f"error: {message}" in out and "Traceback" not in err


def test_a_symbolic_link_to_a_sequence_outside_is_allowed_and_every_problem_is_reported(tmp_path, calib64) -> None:
    """A link inside the dataset folder may point anywhere (the way to share a sequence); the doctor
    lists every manifest problem, not only the first one the readers stop at."""
    outside = _seq(tmp_path / "elsewhere" / "a", calib64)
    ds = tmp_path / "ds"
    (ds / "train").mkdir(parents=True)
    os.symlink(outside, ds / "train" / "a")
    (ds / "manifest.json").write_text(json.dumps({"splits": {"train": ["train/a"]}}))
    assert DatasetFolder(ds).sequences("train") == [ds / "train" / "a"]
    DatasetFolder(ds).validate()
    assert diagnose(ds).problems == []
    (ds / "manifest.json").write_text(json.dumps({"splits": {"train": ["train/a", "/abs"], "test": ["train/a", 5]}}))
    problems = DatasetFolder(ds).problems()
    assert [p.split("'")[1] for p in problems] == ["splits.train[1]", "splits.test[0]", "splits.test[1]"], problems
    assert _errors(diagnose(ds)) == problems


def test_a_file_where_a_folder_is_expected_says_so(tmp_path, calib64, capsys) -> None:
    """A plain file given as a data or sequence folder is "a file, not a folder", not "not found"."""
    f = tmp_path / "notes.txt"
    f.write_text("x")
    code, _, err = _cli(["doctor", str(f)], capsys)
    assert (code, err.strip()) == (2, f"fdn doctor: error: {f}: is a file, not a folder (expected a data folder)")
    for argv in (["train", "--config", "smoke", "--data", str(f), "--out", str(tmp_path / "t")],
                 ["eval", "--checkpoint", "published", "--data", str(f), "--out", str(tmp_path / "e")]):  # fmt: skip
        code, _, err = _cli(argv, capsys)
        assert code == 2 and err.count("\n") == 1 and f"{f.name}: is a file, not a folder" in err, err
    with pytest.raises(FormatError, match=f"^{f}: is a file, not a folder"):
        SequenceFolder(f)
    with pytest.raises(DataError, match=f"^data: {f}: is a file, not a folder"):
        sequences_for_split(DataConfig(sequences=[str(f)]), "train")
    ds = tmp_path / "ds"
    _seq(ds / "train" / "a", calib64)
    (ds / "train" / "b").write_text("not a sequence")
    (ds / "manifest.json").write_text(json.dumps({"splits": {"train": ["train/a", "train/b"]}}))
    line = f"{ds / 'manifest.json'}: field 'splits.train[1]': {ds / 'train' / 'b'}: is a file, not a folder"
    with pytest.raises(FormatError, match="^" + line.replace("[", r"\[").replace("]", r"\]")):
        DatasetFolder(ds).validate()
    assert any(m.startswith(line) for m in _errors(diagnose(ds))), _errors(diagnose(ds))


def test_data_sequences_a_string_is_not_read_character_by_character() -> None:
    """DataConfig(sequences="m_str/t") listed "missing: m, _, s, t, r"."""
    with pytest.raises(DataError, match=r"^data\.sequences: must be a list of sequence folder names, got a string 'm_str/t'"):
        sequences_for_split(DataConfig(sequences="m_str/t"), "train")  # type: ignore[arg-type]


# ============================================================================ dataset configs


def test_one_scene_under_two_spellings_or_two_presets_in_one_folder_are_refused(tmp_path) -> None:
    """The preset+seed check of synth.dataset.load_config runs on the preset *file*: `city` and a path to
    scenes/city.toml are one scene (before: accepted, the same scene rendered into train and test);
    two preset files with one name would render into one sequence folder."""
    from synth import dataset as synth_dataset
    from synth.presets import SCENES_DIR

    city = SCENES_DIR / "city.toml"
    alias = f"{SCENES_DIR}/../scenes/city.toml"
    bad = tmp_path / "bad.toml"
    cases = {
        f'[splits.train]\ncity = [1]\n[splits.test]\n"{alias}" = [2, 1]':
            f"splits.test.{alias}: scene {alias} seed 1 is also in split 'train' as city (the same preset file "
            f"{city}; splits are by scene, a scene may be in one split only)",
        f'[splits.train]\ncity = [1]\n"{city}" = [1]':
            f"splits.train.{city}: scene {city} seed 1 is listed twice in split 'train' as city (the same preset "
            f"file {city})",
    }
    other = tmp_path / "mine" / "city.toml"
    other.parent.mkdir()
    other.write_text('extends = "city"\n')
    cases[f'[splits.train]\ncity = [1]\n"{other}" = [1]'] = (
        f"splits.train.{other}: seed 1 would render into train/city_0001, the folder of preset city "
        "(two preset files named city.toml; rename one)")  # fmt: skip
    for body, message in cases.items():
        bad.write_text('frames = 2\nsize = "32x24"\n' + body + "\n")
        with pytest.raises(UserError) as err:
            synth_dataset.load_config(bad)
        assert str(err.value) == f"{bad}: {message}"
    bad.write_text(f'frames = 2\nsize = "32x24"\n[splits.train]\ncity = [1]\n"{other}" = [2]\n')
    assert synth_dataset.load_config(bad)["splits"]["train"] == {"city": [1], str(other): [2]}  # distinct: fine


# ============================================================================ frames: FIFOs, truncation, grey


def test_a_fifo_named_like_a_frame_is_reported_not_opened(tmp_path, calib64) -> None:
    """`fdn doctor` blocked for ever opening a FIFO named rgb/000001.png (or a vehicle_data JSON, or the
    calibration); now every reader stats first and names it; the doctor reports the readers' line."""
    seq = _seq(tmp_path / "seq", calib64)
    for rel in ("rgb/000001.png", "vehicle_data/000002.json"):
        (seq / rel).unlink()
        os.mkfifo(seq / rel)
    lines = _errors(_within(60, lambda: diagnose(seq)))
    for rel in ("rgb/000001.png", "vehicle_data/000002.json"):
        assert any(m.startswith(f"{seq / rel}: is a named pipe (FIFO), not a regular file") for m in lines), lines
    with pytest.raises(FormatError, match=r"rgb/000001\.png: is a named pipe \(FIFO\), not a regular file"):
        _within(60, lambda: SequenceFolder(seq).validate())
    with pytest.raises(FormatError, match=r"vehicle_data/000002\.json: is a named pipe"):
        _within(60, lambda: SequenceFolder(seq).vehicle(2))
    (seq / "calibration.json").unlink()
    os.mkfifo(seq / "calibration.json")
    lines = _errors(_within(60, lambda: diagnose(seq, quick=True)))
    assert any(m.startswith(f"{seq / 'calibration.json'}: is a named pipe (FIFO)") for m in lines), lines
    with pytest.raises(CalibrationError, match=r"calibration\.json: is a named pipe"):
        _within(60, lambda: load_calibration(seq / "calibration.json"))
    release = tmp_path / "release"  # a WoodScape release's split file given as --split
    for sub in ("rgb_images", "previous_images", "calibration_data/calibration"):
        (release / sub).mkdir(parents=True)
    os.mkfifo(tmp_path / "train.txt")
    lines = _errors(_within(60, lambda: diagnose(release, split=tmp_path / "train.txt")))
    assert lines[0].startswith(f"{tmp_path / 'train.txt'}: is a named pipe (FIFO), not a regular file"), lines


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_a_truncated_frame_fails_the_doctor_with_the_readers_message(tmp_path, calib64, ext) -> None:
    """A frame cut half-way: the doctor decodes every frame with the readers' read_rgb and reports the
    line training stops with (before: headers only, "0 errors", then training failed at step 1; for a
    JPEG OpenCV even returned a half-grey picture without an error). --quick keeps headers only."""
    seq = _seq(tmp_path / "seq", calib64)
    frame = seq / "rgb" / f"000001{ext}"
    if ext == ".jpg":
        Image.open(seq / "rgb" / "000001.png").save(frame, quality=95)
        (seq / "rgb" / "000001.png").unlink()
    data = frame.read_bytes()
    frame.write_bytes(data[: len(data) // 2])
    SequenceFolder(seq).validate()  # headers only: what the readers check before work starts
    with pytest.raises(FormatError) as info:
        SequenceFolder(seq).rgb(1)
    message = str(info.value)
    assert message.startswith(f"{frame}: truncated or corrupt image") and "\n" not in message, message
    assert _errors(diagnose(seq)) == [message]
    assert diagnose(seq, quick=True).errors == []
    with pytest.raises(FormatError) as info:  # the training reader's own path: the same line
        SnippetDataset([seq], load_config("smoke").data, load_distance=False)[0]
    assert str(info.value) == message
    assert read_rgb(seq / "rgb" / "000000.png").shape == (H, W, 3)


def test_a_grey_frame_in_a_colour_sequence_is_refused_by_readers_and_doctor(tmp_path, calib64) -> None:
    """Refused, not converted: the network and its photometric loss take RGB, and one grey frame among
    colour ones is another camera's or a mask. The header says so, so validate() (before work), the
    frame reader and the doctor (also with --quick) give the same line."""
    seq = _seq(tmp_path / "seq", calib64)
    Image.fromarray(np.full((H, W), 128, np.uint8), mode="L").save(seq / "rgb" / "000002.png")
    with pytest.raises(FormatError) as info:
        SequenceFolder(seq).validate()
    message = str(info.value)
    assert message.startswith(f"{seq / 'rgb' / '000002.png'}: image is grey (single-channel) (PIL mode L); "
                              "expected an 8-bit colour (RGB) image"), message  # fmt: skip
    with pytest.raises(FormatError, match="^" + message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        SequenceFolder(seq).rgb(2)
    assert _errors(diagnose(seq)) == [message] == _errors(diagnose(seq, quick=True))
    # RGBA and palette frames are colour: converted to RGB as OpenCV's IMREAD_COLOR did
    rgb = read_rgb(seq / "rgb" / "000001.png")
    Image.fromarray(np.dstack([rgb, np.full((H, W), 7, np.uint8)]), mode="RGBA").save(seq / "rgb" / "000002.png")
    assert np.array_equal(SequenceFolder(seq).rgb(2), rgb)
    assert diagnose(seq).errors == []


# ============================================================================ too small to train on


def test_an_image_too_small_to_train_on_is_refused_at_render_and_train_time(tmp_path, calib64, front_json_path,
                                                                            capsys) -> None:  # fmt: skip
    """A 1x1 sequence rendered and trained without a word; now `fdn synth render --size` and the dataset
    config refuse sides under MIN_IMAGE_SIDE (16 px) before anything is written, and training,
    evaluation and the doctor refuse a recording (after data.crop) under it, stating the minimum."""
    from synth.sequence import SequenceError, parse_size

    assert MIN_IMAGE_SIDE == 16
    assert parse_size("16x16") == (16, 16)
    for size in ("1x1", "15x16", "640x15"):
        with pytest.raises(SequenceError, match=r"at least 16x16 px"):
            parse_size(size)
        out = tmp_path / f"render_{size}"
        code, _, err = _cli(["synth", "render", "--preset", "city", "--seed", "1", "--frames", "1", "--size", size,
                             "--shading", "albedo", "--out", str(out)], capsys)  # fmt: skip
        assert code == 2 and "--size" in err and "at least 16x16 px" in err and "Traceback" not in err, err
        assert not out.exists()
    tiny = FisheyeCamera.from_woodscape(front_json_path).resized(12, 9).to_woodscape()
    seq = write_sequence(tmp_path / "tiny", tiny, [20.0] * 3)
    cfg = load_config("smoke")
    with pytest.raises(DataError, match=r"tiny: data\.crop: the image is 10x5 px \(the crop of a 12x9 recording\), "
                                        r"smaller than the minimum 16x16 px to train or evaluate on$"):
        FrameDataset([seq], cfg.data)
    cfg.data.crop = []
    with pytest.raises(DataError, match=r"the image is 12x9 px, smaller than the minimum 16x16 px"):
        SnippetDataset([seq], cfg.data)
    code, _, err = _cli(["train", "--config", "smoke", f'data.sequences=["{seq}"]', "--out", str(tmp_path / "t")], capsys)
    assert code == 2 and err.count("\n") == 1 and "smaller than the minimum 16x16 px" in err, err
    assert any("'intrinsic.width', 'intrinsic.height' say 12x9: smaller than the minimum 16x16 px" in m
               for m in _errors(diagnose(seq))), _errors(diagnose(seq))  # fmt: skip
    FrameDataset([_seq(tmp_path / "ok", calib64)], cfg.data)  # 64x48 uncropped: fine


# ============================================================================ wording


def test_intrinsic_or_extrinsic_not_an_object_is_named_as_such(tmp_path, front_calibration) -> None:
    """A list where the calibration has an object said "field 'intrinsic.model' is None" (or "missing
    field 'extrinsic.quaternion'"); now the field itself, for every camera model."""
    for model in ("radial_poly", "kannala_brandt"):
        for key in ("intrinsic", "extrinsic"):
            calib = dict(front_calibration)
            if model != "radial_poly":
                calib["intrinsic"] = {"model": model, "width": 64, "height": 48, "fx": 30.0, "fy": 30.0, "cx": 32.0,
                                      "cy": 24.0, "k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0}  # fmt: skip
            calib[key] = [1, 2, 3]
            path = tmp_path / f"{model}_{key}.json"
            path.write_text(json.dumps(calib))
            with pytest.raises(CalibrationError) as info:
                load_calibration(path)
            assert str(info.value) == f"{path}: field '{key}' must be an object (a JSON mapping of named values), got list"


def test_huge_timestamps_are_out_of_range_not_repeats(tmp_path, calib64, capsys) -> None:
    """Time stamps of 1e20 us: float64 cannot tell 100 ms apart there, so consecutive frames read as
    "repeats" (a duplicate timestamp); now "out of range" (< 2^53 us), from the readers and the doctor
    alike, with no second line about duplicates; an integer beyond float64 is one line, not a traceback."""
    stamps = [int(1e20) + 100_000 * i for i in range(4)]
    seq = write_sequence(tmp_path / "seq", calib64, [20.0] * 4, timestamps_us=stamps)
    first = seq / "vehicle_data" / "000000.json"
    line = (f"{first}: field 'timestamp' is 1e+20 us: out of range (microseconds must be < 2^53 = 9.007e+15, 285 "
            "years; beyond it consecutive microseconds are not representable and frames would read as the same instant)")  # fmt: skip
    with pytest.raises(FormatError) as info:
        SequenceFolder(seq).validate()
    assert str(info.value) == line
    lines = _errors(diagnose(seq))
    assert lines[0] == line and len(lines) == 4 and not any("repeat" in m or "duplicate" in m for m in lines), lines
    first.write_text(json.dumps({"timestamp": 10**400, "ego_speed": 20.0}).replace("1" + "0" * 400, "1" + "0" * 400))
    with pytest.raises(FormatError, match=r"000000\.json: field 'timestamp' is out of range: an integer of 401 digits$"):
        SequenceFolder(seq).vehicle(0)
    code, out, err = _cli(["doctor", str(seq)], capsys)
    assert code == 1 and "an integer of 401 digits" in out and "Traceback" not in err
