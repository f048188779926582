"""Bad inputs, kills and corruptions: every one gives a one-line error naming the
file or the option, or is repaired on resume; nothing is silent, nothing lost.

The catalogue with what the user gets for each is docs/FAULTS.md. The sequences
here are tiny albedo renders (64x48, 3 frames) of the city preset; each test
damages its own copy. CLI tests go through ``fdn_cli.main`` (the ``fdn``
command) and assert the exit status, that the message names the file or the
option, and that no exception escapes (no traceback); a few run the real
command in a subprocess.
"""

from __future__ import annotations

import copy
import fcntl
import json
import math
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fdn.atomic import NonFiniteJSONError, atomic_write_bytes, current_umask, torch_save, write_json, write_npy, write_png
from fdn.geometry.camera import CalibrationError, FisheyeCamera
from fdn.sources.base import FormatError
from fdn.sources.woodscape import SequenceFolder, check_vehicle_series
from synth.sequence import SequenceError, frame_complete, render_sequence

ROOT = Path(__file__).resolve().parents[1]
RENDER = dict(frames=3, size=(64, 48), fps=10.0, shading="albedo", progress=False)
RENDER_ARGV = ["--preset", "city", "--seed", "3", "--frames", "3", "--size", "64x48", "--fps", "10",
               "--shading", "albedo", "--no-progress"]  # fmt: skip
# what a sequence holds apart from meta.json (which records the calibration path and creation time)
CONTENT = ("calibration.json", "poses.json", "scene.ply", "rgb", "distance", "dynamic", "vehicle_data")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """A clean render of the city preset, seed 3 (never modified: tests copy it)."""
    out = tmp_path_factory.mktemp("errors") / "reference"
    render_sequence(out, "city", 3, **RENDER)
    return out


@pytest.fixture()
def seq(reference, tmp_path) -> Path:
    """A private copy of the reference sequence."""
    return Path(shutil.copytree(reference, tmp_path / "seq"))


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    """Run ``fdn ARGV`` in-process: (exit status, stderr). Any other exception fails the test (a traceback)."""
    from fdn_cli import main

    try:
        code = main(argv)
    except SystemExit as e:  # argparse usage errors
        code = e.code
    return int(code or 0), capsys.readouterr().err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]  # argparse prints its usage lines above the error line
    assert ": error: " in last, err
    for needle in needles:
        assert needle in last, (needle, last)


def contents(folder: Path) -> dict[str, bytes]:
    out = {}
    for name in CONTENT:
        p = folder / name
        for f in [p] if p.is_file() else sorted(p.rglob("*")):
            out[str(f.relative_to(folder))] = f.read_bytes()
    return out


def temp_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*.tmp")]


def strict_json(path: Path):
    def refuse(name):
        raise AssertionError(f"{path}: non-standard JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=refuse)


# ============================================================================ 1. validation before work starts


def test_image_size_against_the_calibration(seq, front_json_path, tmp_path, capsys):
    SequenceFolder(seq).validate()  # the rendered sequence is consistent
    shutil.copy(front_json_path, seq / "calibration.json")  # says 1280x966; the images are 64x48
    with pytest.raises(FormatError, match=r"rgb/000000\.png: image is 64x48 but .*calibration\.json: fields 'intrinsic\.width'.* 1280x966"):
        SequenceFolder(seq).validate()
    with pytest.raises(FormatError, match=r"rgb/000001\.png: image is 64x48"):
        SequenceFolder(seq).rgb(1)  # the per-frame reader checks too
    # the training and evaluation datasets validate before any work
    from fdn.config import load_config
    from fdn.data.snippets import FrameDataset

    cfg = load_config("smoke")
    with pytest.raises(FormatError, match=r"rgb/000000\.png"):
        FrameDataset([seq], cfg.data)
    code, err = run_cli(["train", "--config", "smoke", f'data.sequences=["{seq}"]', "--out", str(tmp_path / "run")], capsys)
    assert_one_line_error(code, err, "rgb/000000.png", "intrinsic.width")
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_every_frame_is_checked_and_ground_truth_too(seq):
    import cv2

    cv2.imwrite(str(seq / "rgb" / "000002.png"), np.zeros((48, 60, 3), np.uint8))  # one frame off
    with pytest.raises(FormatError, match=r"rgb/000002\.png: image is 60x48"):
        SequenceFolder(seq).validate()
    shutil.copy(seq / "rgb" / "000001.png", seq / "rgb" / "000002.png")
    np.save(seq / "distance" / "000001.npy", np.ones((24, 32), np.float32))
    with pytest.raises(FormatError, match=r"distance/000001\.npy: distance map is 32x24"):
        SequenceFolder(seq).validate()
    (seq / "distance" / "000001.npy").write_bytes(b"not an array")
    with pytest.raises(FormatError, match=r"distance/000001\.npy: not a readable \.npy"):
        SequenceFolder(seq).validate()
    (seq / "distance" / "000001.npy").unlink()
    (seq / "rgb" / "000001.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(FormatError, match=r"rgb/000001\.png: not a readable image"):
        SequenceFolder(seq).validate()


def _set_vehicle(seq: Path, frame: int, text: str) -> None:
    (seq / "vehicle_data" / f"{frame:06d}.json").write_text(text)


@pytest.mark.parametrize(
    "frame, text, match",
    [
        # seconds written as microseconds: 0.1 "us" apart
        (1, '{"timestamp": 0.1, "ego_speed": 10.0}', r"000001\.json: field 'timestamp'.*0\.1 us between frames.*look like seconds"),
        # nanoseconds: 100 s apart
        (1, '{"timestamp": 100000000, "ego_speed": 10.0}', r"000001\.json: field 'timestamp'.*100 s between frames.*nanoseconds"),
        (1, '{"timestamp": 0, "ego_speed": 10.0}', r"000001\.json: field 'timestamp'.*duplicate timestamp.*dx = 0"),
        (2, '{"timestamp": 50000, "ego_speed": 10.0}', r"000002\.json: field 'timestamp'.*backwards"),
        (1, '{"timestamp": 100000, "ego_speed": -5.0}', r"000001\.json: field 'ego_speed' is -5\.0 km/h: negative"),
        (1, '{"timestamp": 100000, "ego_speed": NaN}', r"000001\.json: field 'ego_speed' must be a finite number, got nan"),
        (1, '{"timestamp": 100000, "ego_speed": Infinity}', r"000001\.json: field 'ego_speed' must be a finite number"),
        (1, '{"timestamp": NaN, "ego_speed": 10.0}', r"000001\.json: field 'timestamp' must be a finite number"),
        (1, '{"timestamp": 100000, "ego_speed": 10.0, "yaw_rate": NaN}', r"000001\.json: field 'yaw_rate' must be a finite"),
        (1, '{"timestamp": -100000, "ego_speed": 10.0}', r"000001\.json: field 'timestamp' is -100000"),
    ],
)
def test_vehicle_data(seq, frame, text, match):
    SequenceFolder(seq).validate()
    _set_vehicle(seq, frame, text)
    with pytest.raises(FormatError, match=match):
        SequenceFolder(seq).validate()


def test_vehicle_series_bounds():
    """The interval limits themselves: 1 ms and 10 s pass, just outside does not (an independent table)."""
    where, frames = ["a", "b", "c"], [0, 1, 2]
    check_vehicle_series([0, 1_000, 10_001_000], [0.0, 0.0, 3.0], where, frames)  # static (0 km/h) is fine
    for stamps in ([0, 999, 2_000], [0, 1_000, 10_001_001]):
        with pytest.raises(FormatError, match=r"field 'timestamp'"):
            check_vehicle_series(stamps, [1.0, 1.0, 1.0], where, frames)
    with pytest.raises(FormatError, match=r"^b: field 'ego_speed' is -0\.5"):
        check_vehicle_series([0, 100_000, 200_000], [1.0, -0.5, 1.0], where, frames)


def test_nan_speed_stops_training_naming_the_file(seq, tmp_path, capsys):
    """Before the fix a NaN speed reached the loss ("non-finite gradient"); now the file is named."""
    _set_vehicle(seq, 2, '{"timestamp": 200000, "ego_speed": NaN, "yaw_rate": 0.0}')
    code, err = run_cli(["train", "--config", "smoke", f'data.sequences=["{seq}"]', "--out", str(tmp_path / "run")], capsys)
    assert_one_line_error(code, err, "vehicle_data/000002.json", "ego_speed")


def _degenerate(calib: dict, **changes: float) -> dict:
    out = copy.deepcopy(calib)
    for k, v in changes.items():
        if k == "scale_k":
            for i in range(1, 5):
                out["intrinsic"][f"k{i}"] *= v
        else:
            out["intrinsic"][k] = v
    return out


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"aspect_ratio": 1e6}, r"'intrinsic\.aspect_ratio' = 1e\+06: no usable field of view: the image spans .* deg"),
        ({"aspect_ratio": 1e-6}, r"'intrinsic\.aspect_ratio' = 1e-06: no usable field of view: 0% of the pixels"),
        ({"cx_offset": 1e9}, r"'intrinsic\.cx_offset': the principal point x = 1e\+09 px lies outside the image"),
        ({"cy_offset": -1e9}, r"'intrinsic\.cy_offset': the principal point y = -1e\+09 px"),
        ({"scale_k": 1e-9}, r"'intrinsic\.k1'\.\.'intrinsic\.k4' \(k1 = 3\.39\d*e-07 px/rad\): no usable field of view: 0%"),
        ({"scale_k": 1e6}, r"'intrinsic\.k1'\.\.'intrinsic\.k4'.*the image spans 0\.000\d+ x"),
        # k1 = 1e-9 with the real k2..k4: rho turns over at once (the existing monotonicity check)
        ({"k1": 1e-9}, r"'intrinsic\.k1'\.\.'intrinsic\.k4'\) is not monotonic"),
    ],
)
def test_degenerate_calibrations(front_calibration, tmp_path, capsys, changes, match):
    calib = _degenerate(front_calibration, **changes)
    with pytest.raises(CalibrationError, match=match):
        FisheyeCamera.from_woodscape(calib)
    path = tmp_path / "degenerate.json"
    path.write_text(json.dumps(calib))
    with pytest.raises(CalibrationError, match=r"degenerate\.json: .*field"):
        FisheyeCamera.from_woodscape(path)
    code, err = run_cli(["camera", "--calib", str(path), "--out", str(tmp_path / "c.png")], capsys)
    assert_one_line_error(code, err, "degenerate.json", "intrinsic.")
    assert not (tmp_path / "c.png").exists()


def test_usable_calibrations_still_load(front_calibration, front_camera, reference_model):
    """The check's thresholds leave real and reasonable cameras alone (an independent count of valid pixels)."""
    ref = reference_model(front_calibration["intrinsic"])
    inside = ref.radius(ref.pixel_grid()) <= ref.rho(ref.theta_limit)
    assert inside.mean() > 0.99  # the real camera sees through all of its image
    for changes in ({"aspect_ratio": 1.3}, {"cx_offset": 600.0}, {"scale_k": 0.2}):
        FisheyeCamera.from_woodscape(_degenerate(front_calibration, **changes))
    front_camera.cropped(100, 150, 1000, 700).resized(64, 48)  # derived cameras are not re-checked


# ============================================================================ 2. nothing lost in rendering


def test_corruption_in_place_is_re_rendered(seq, reference):
    """Same-size corruption (a marker holding byte sizes only missed it) and a truncated scene.ply."""
    for rel, offset in (("rgb/000001.png", 200), ("distance/000002.npy", 2000)):
        p = seq / rel
        data = bytearray(p.read_bytes())
        data[offset : offset + 16] = bytes(b ^ 0xFF for b in data[offset : offset + 16])
        p.write_bytes(bytes(data))
        assert p.stat().st_size == (reference / rel).stat().st_size
    ply = seq / "scene.ply"
    ply.write_bytes(ply.read_bytes()[: ply.stat().st_size // 2])
    assert not frame_complete(seq, 1) and not frame_complete(seq, 2) and frame_complete(seq, 0)
    res = render_sequence(seq, "city", 3, **RENDER)
    assert res["rendered"] == [1, 2] and res["skipped"] == [0]
    assert contents(seq) == contents(reference)  # rendering is deterministic: byte-identical repair


def test_temp_files_of_a_killed_run_do_not_block_resume(reference, tmp_path):
    """The state a SIGKILL during the first meta.json write leaves: a folder holding only a temp file."""
    out = tmp_path / "fresh"
    out.mkdir()
    (out / ".meta.json.k2j4h1x8.tmp").write_text('{"preset": "ci')
    render_sequence(out, "city", 3, **RENDER)
    assert temp_files(out) == [] and contents(out) == contents(reference)
    # and a user's own files still make the folder unusable (nothing of theirs is deleted)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.tmp").write_text("mine")
    with pytest.raises(SequenceError, match=r"other is not empty and holds no sequence"):
        render_sequence(other, "city", 3, **RENDER)
    assert (other / "notes.tmp").read_text() == "mine"


_KILL_SCRIPT = """
import os, signal, sys
out, target, sig = sys.argv[1], sys.argv[2], getattr(signal, sys.argv[3])
real_replace = os.replace

def replace(src, dst, *a, **k):
    if os.path.relpath(dst, out) == target:
        os.kill(os.getpid(), sig)  # the temp file is complete, the rename has not happened
    return real_replace(src, dst, *a, **k)

os.replace = replace
from fdn_cli.synth import main
sys.exit(main(["render", *sys.argv[4:], "--out", out]))
"""


def _killed_render(tmp_path: Path, out: Path, target: str, sig: str) -> subprocess.CompletedProcess:
    script = tmp_path / "kill_render.py"
    script.write_text(_KILL_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, str(script), str(out), target, sig, *RENDER_ARGV],
                          capture_output=True, text=True, env=env, timeout=300)  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("target", ["meta.json", "distance/000001.npy", ".complete/000001.json"])
def test_resume_after_sigkill_at_any_moment(reference, tmp_path, target):
    """SIGKILL while a file is being written (its temp file complete, not yet renamed); then resume."""
    out = tmp_path / "killed"
    if target != "meta.json":
        out.mkdir()  # (a folder that exists already: the same path as a render into a new one)
    proc = _killed_render(tmp_path, out, target, "SIGKILL")
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert temp_files(out), "the kill left no temp file: the scenario did not happen"
    res = render_sequence(out, "city", 3, **RENDER)
    assert temp_files(out) == []
    assert contents(out) == contents(reference)
    assert all(frame_complete(out, i) for i in range(3))
    if target == ".complete/000001.json":
        assert res["skipped"] == [0] and res["rendered"] == [1, 2]  # frame 1's files were there, not its marker


@pytest.mark.slow
def test_sigterm_stops_cleanly(reference, tmp_path):
    out = tmp_path / "terminated"
    proc = _killed_render(tmp_path, out, "rgb/000001.png", "SIGTERM")
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr
    assert "terminated" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert temp_files(out) == []  # the handler unwinds like Ctrl-C: the writer removed its temp file
    assert frame_complete(out, 0) and not frame_complete(out, 1)
    render_sequence(out, "city", 3, **RENDER)
    assert contents(out) == contents(reference)


def test_a_second_render_into_the_same_folder_is_refused(seq):
    fd = os.open(seq, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # what a running render holds
        (seq / "rgb" / ".000001.png.abcdefgh.tmp").write_bytes(b"in progress")
        with pytest.raises(SequenceError, match=r"seq is being rendered by another process"):
            render_sequence(seq, "city", 3, **RENDER)
        assert (seq / "rgb" / ".000001.png.abcdefgh.tmp").exists()  # its temp files are left alone
    finally:
        os.close(fd)


# ============================================================================ 3. output files honour the umask


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_writers_honour_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        assert current_umask() == umask
        atomic_write_bytes(tmp_path / "a.bin", b"x")
        write_json(tmp_path / "b.json", {"a": 1})
        write_png(tmp_path / "c.png", np.zeros((4, 4), np.uint8))
        write_npy(tmp_path / "d.npy", np.zeros(3))
        torch_save({"step": 1}, tmp_path / "e.pt")
    finally:
        os.umask(old)
    for name in ("a.bin", "b.json", "c.png", "d.npy", "e.pt"):
        assert _mode(tmp_path / name) == 0o666 & ~umask, (name, oct(_mode(tmp_path / name)))


def test_rendered_set_honours_the_umask(reference, tmp_path):
    rendered_under = None
    for p in reference.rglob("*"):
        if p.is_file():
            rendered_under = rendered_under or _mode(p)
            assert _mode(p) == rendered_under, p  # one mode for every file
    assert rendered_under & 0o044 == 0o666 & ~current_umask() & 0o044  # the fixture's umask (readable by others unless masked)
    old = os.umask(0o007)
    try:
        out = tmp_path / "group"
        render_sequence(out, "city", 3, **{**RENDER, "frames": 1})
    finally:
        os.umask(old)
    modes = {_mode(p) for p in out.rglob("*") if p.is_file()}
    assert modes == {0o660}, sorted(map(oct, modes))


# ============================================================================ 4. one-line errors


@pytest.fixture()
def bad_paths(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    latin1 = tmp_path / "latin1.json"
    latin1.write_bytes('{"name": "caméra"}'.encode("latin-1"))
    # an unwritable place: a read-only folder (root ignores permissions: /proc refuses new files)
    ro = tmp_path / "read_only"
    ro.mkdir()
    ro.chmod(0o555)
    unwritable = ro / "x.png" if os.geteuid() != 0 else Path("/proc/fdn_no_such_dir/x.png")
    yield {"file": a_file, "latin1": latin1, "folder": tmp_path, "unwritable": unwritable}
    ro.chmod(0o755)


def test_camera_cli(bad_paths, tmp_path, capsys):
    cases = [
        (["--calib", str(bad_paths["folder"])], [str(bad_paths["folder"]), "is a folder"]),
        (["--calib", str(bad_paths["latin1"])], ["latin1.json", "UTF-8"]),
        (["--calib", str(tmp_path / "missing.json")], ["missing.json", "not found"]),
        (["--out", str(bad_paths["file"] / "pic.png")], ["--out", "a_file is a file, not a folder"]),
        (["--out", str(bad_paths["folder"])], ["--out", "is a folder"]),
        (["--out", str(bad_paths["unwritable"])], ["--out", str(bad_paths["unwritable"])]),
        (["--step", "nan"], ["--step"]),
        (["--step", "inf"], ["--step"]),
    ]
    for extra, needles in cases:
        argv = ["camera", "--out", str(tmp_path / "ok.png"), *extra]
        code, err = run_cli(argv, capsys)
        assert_one_line_error(code, err, *needles)
    assert not (tmp_path / "ok.png").exists()
    assert run_cli(["camera", "--out", str(tmp_path / "new" / "ok.png")], capsys)[0] == 0


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--fps", "inf"], "--fps"),
        (["--fps", "nan"], "--fps"),
        (["--fps", "0"], "--fps"),
        (["--fps", "1e5"], "--fps"),
        (["--start-time", "nan"], "--start-time"),
        (["--start-time", "inf"], "--start-time"),
        (["--start-time", "1e9"], "--start-time"),
        (["--start-time", "-1"], "--start-time"),
        (["--start-time", "590", "--frames", "400", "--fps", "30"], "--start-time + --frames / --fps"),
    ],
)
def test_synth_cli_bad_floats(tmp_path, capsys, extra, needle):
    out = tmp_path / "never"
    code, err = run_cli(["synth", "render", *RENDER_ARGV, *extra, "--out", str(out)], capsys)
    assert_one_line_error(code, err, needle)
    assert not out.exists()


def test_synth_cli_bad_paths(bad_paths, tmp_path, capsys):
    cases = [
        (["--calib", str(bad_paths["folder"])], ["is a folder"]),
        (["--calib", str(bad_paths["latin1"])], ["latin1.json", "UTF-8"]),
        (["--out", str(bad_paths["file"] / "seq")], ["a_file"]),
    ]
    for extra, needles in cases:
        code, err = run_cli(["synth", "render", *RENDER_ARGV, "--out", str(tmp_path / "s"), *extra], capsys)
        assert_one_line_error(code, err, *needles)


@pytest.mark.slow
def test_real_command_prints_one_line(tmp_path):
    """The real command, in a subprocess (--start-time 1e9 was a traceback): exit status 2, no traceback."""
    argv = ["synth", "render", *RENDER_ARGV, "--start-time", "1e9", "--out", str(tmp_path / "s")]
    proc = subprocess.run([sys.executable, "-m", "fdn_cli", *argv], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "--start-time" in proc.stderr.strip().splitlines()[-1]


# ============================================================================ strict JSON


def test_write_json_refuses_nan_naming_file_and_field(tmp_path):
    p = tmp_path / "meta.json"
    for obj, field in (
        ({"options": {"start_time": float("nan")}}, "options.start_time"),
        ({"metrics": [{"abs_rel": 0.1}, {"abs_rel": math.inf}]}, "metrics[1].abs_rel"),
        ({"a": np.array([[1.0, 2.0], [np.nan, 3.0]])}, "a[1][0]"),
        ({"b": np.float32("-inf")}, "b"),
    ):
        with pytest.raises(NonFiniteJSONError, match=r"meta\.json: field '" + re.escape(field) + "' is not a finite number"):
            write_json(p, obj)
        assert not p.exists() and not temp_files(tmp_path)  # nothing written
    write_json(p, {"x": None, "y": np.float64(1.5)})
    assert strict_json(p) == {"x": None, "y": 1.5}


def test_rendered_json_is_strict(reference):
    for p in [reference / "meta.json", reference / "poses.json", reference / "calibration.json",
              *sorted((reference / "vehicle_data").iterdir()), *sorted((reference / ".complete").iterdir())]:  # fmt: skip
        strict_json(p)
    meta = strict_json(reference / "meta.json")
    stamps = [strict_json(p)["timestamp"] for p in sorted((reference / "vehicle_data").iterdir())]
    assert stamps == [0, 100_000, 200_000] and meta["options"]["fps"] == 10.0
