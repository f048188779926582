"""Sizes the machine cannot hold (issue 22, item 10): a memory estimate before allocating, refused in
one line above a limit the user can raise (--max-memory-gb, FDN_MAX_MEMORY_GB, default 75 % of the
memory); preset spacings that would build millions of objects are refused by the preset check."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fdn.errors import UserError
from fdn.memory import ENV_VAR, MemoryLimitError, check_memory, memory_limit, physical_memory
from fdn_cli import main as fdn


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_the_limit_comes_from_the_option_the_environment_or_the_machine(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    total = physical_memory()
    assert total is not None and total > 1e8
    limit, source = memory_limit()
    assert limit == pytest.approx(0.75 * total) and "75%" in source
    monkeypatch.setenv(ENV_VAR, "2.5")
    assert memory_limit() == (2.5e9, ENV_VAR)
    assert memory_limit(0.5) == (0.5e9, "--max-memory-gb")  # the option wins
    for bad in ("lots", "-1", "nan", "0"):
        monkeypatch.setenv(ENV_VAR, bad)
        with pytest.raises(UserError, match=rf"{ENV_VAR}='{bad}': must be a positive number"):
            memory_limit()
    monkeypatch.setenv(ENV_VAR, "1")
    check_memory(0.9e9, "job")
    with pytest.raises(MemoryLimitError, match=r"job: needs about 1\.1 GB of memory, more than the limit of 1\.0 GB "
                                               rf"\({ENV_VAR}\).*--max-memory-gb or {ENV_VAR}"):  # fmt: skip
        check_memory(1.1e9, "job")


def test_render_refuses_a_huge_size_before_writing_anything(tmp_path, capsys, monkeypatch):
    """--size 100000x100000 allocated 240 GB after writing meta.json and poses.json."""
    monkeypatch.delenv(ENV_VAR, raising=False)
    out = tmp_path / "seq"
    argv = ["synth", "render", "--preset", "city", "--frames", "2", "--size", "100000x100000", "--out", str(out)]
    assert fdn(argv) == 2
    err = _one_line(capsys)
    assert str(out) in err and "size 100000x100000 (path shading, 16 spp)" in err and "GB of memory" in err, err
    assert "--max-memory-gb" in err and not out.exists()
    # the same size under a raised limit passes the memory check and meets the disk one: 2 frames of
    # 4e10-byte distance maps do not fit here (nothing written either)
    assert fdn([*argv, "--max-memory-gb", "1e6"]) == 2
    err = _one_line(capsys)
    assert "2 frames at 100000x100000 need at least 80.0 GB on disk" in err and "GB free at" in err, err
    assert not out.exists()
    # a size that fits the machine but not a lowered limit: the limit names where it came from
    monkeypatch.setenv(ENV_VAR, "0.5")
    assert fdn(["synth", "render", "--preset", "city", "--frames", "1", "--size", "640x483", "--out", str(out)]) == 2
    err = _one_line(capsys)
    assert "more than the limit of 0.5 GB (FDN_MAX_MEMORY_GB)" in err and not out.exists(), err


def test_the_render_estimate_follows_the_renderer():
    """Path shading: pixels + wavefront lanes (capped by MAX_WAVEFRONT); albedo: the sub-pixel rays."""
    from synth.render import MAX_WAVEFRONT, frame_memory_bytes

    small, large = frame_memory_bytes(640, 480), frame_memory_bytes(1280, 960)
    assert 0.6e9 < small < 0.8e9 and 0.8e9 < large < 1.2e9  # measured 0.74 GB at 640x480 (16 spp)
    # beyond MAX_WAVEFRONT pixels a pass has one lane per pixel: more samples cost time, not memory
    n = 2 * MAX_WAVEFRONT
    assert frame_memory_bytes(n, 1, spp=1) == frame_memory_bytes(n, 1, spp=64)
    more = frame_memory_bytes(640, 480, "albedo", albedo_samples=16) - frame_memory_bytes(640, 480, "albedo",
                                                                                        albedo_samples=4)  # fmt: skip
    assert more == pytest.approx(12 * 150 * 640 * 480)  # 150 bytes per sub-pixel ray (measured 140)


def test_camera_refuses_a_huge_calibration_before_allocating(tmp_path, capsys, monkeypatch, front_camera):
    """A 64000x48300 calibration (the front camera scaled 50x) built an 8.6 GiB picture before
    anything was printed."""
    monkeypatch.delenv(ENV_VAR, raising=False)
    path = tmp_path / "huge.json"
    path.write_text(json.dumps(front_camera.resized(64000, 48300).to_woodscape()))
    out = tmp_path / "iso.png"
    assert fdn(["camera", "--calib", str(path), "--out", str(out)]) == 2
    err = _one_line(capsys)
    assert str(path) in err and "64000x48300" in err and "GB of memory" in err and "--max-memory-gb" in err, err
    assert not out.exists()
    assert fdn(["camera", "--out", str(out), "--max-memory-gb", "0.1"]) == 2  # the shipped 1280x966 one
    assert "more than the limit of 0.1 GB (--max-memory-gb)" in _one_line(capsys)
    with pytest.raises(SystemExit) as stop:  # an argparse usage line
        fdn(["camera", "--out", str(out), "--max-memory-gb", "nan"])
    assert stop.value.code == 2
    assert "--max-memory-gb must be a positive number" in capsys.readouterr().err


@pytest.mark.parametrize("field, value", [("vegetation.street_tree_spacing_m", 0.001),
                                          ("vegetation.street_tree_spacing_m", 3.9),
                                          ("furniture.light_spacing_m", 1.0)])  # fmt: skip
def test_preset_spacings_have_a_floor(field, value, tmp_path):
    """0.001 m passed the range check and built a tree every millimetre until memory ran out."""
    from fdn.schema import ConfigError
    from synth.presets import load_preset

    section, key = field.split(".")
    preset = tmp_path / "dense.toml"
    preset.write_text(f'extends = "city"\n[{section}]\n{key} = {value}\n')
    with pytest.raises(ConfigError, match=rf"dense\.toml.*{field}.*must be 0 \(none\) or >= "):
        load_preset(preset)
    preset.write_text(f'extends = "city"\n[{section}]\n{key} = 0.0\n')
    assert load_preset(preset)[0][section][key] == 0.0  # none stays valid
    for name in ("city", "residential", "suburban"):  # the shipped presets are well above the floors
        load_preset(name)
