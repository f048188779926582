"""fdn.schema, the one validator of every TOML file, and what it promises.

Exact one-line messages for each kind of mistake; every shipped config validates; every
value fdn.config accepts builds the networks, and a value they reject is a one-line error
from the ``fdn`` command (exit status 2, no traceback).
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import torch

from fdn import config as fdn_config
from fdn.config import Config, ConfigError, load_config, validate
from fdn.errors import UserError
from fdn.nn.decoder import DistanceDecoder
from fdn.nn.resnet import ResNetEncoder
from fdn.schema import Bool, Choice, Dict, Float, Int, List, Range, Str, Subset, Table, check, check_value, read_toml
from fdn.checkpoint import build_networks
from synth import dataset as synth_dataset
from synth.presets import load_preset

ROOT = Path(__file__).resolve().parents[1]

MODEL = {"model": Table({"num_layers": Choice(18, 50), "norm": Choice("group", "batch", default="group")})}
TABLE = {
    "rate": Float(0.0, 1.0, hi_open=True, default=0.5),
    "count": Int(1, 3),
    "flag": Bool(default=False),
    "name": Str(default=""),
    "span": Range(0.0, 10.0, default=(0.0, 1.0)),
    "tags": Subset("a", "b", default=("a",)),
    "crop": List(Int(0), lengths=(0, 4), default=[]),
    "seeds": Dict(List(Int(0), min_length=1), keys=("train", "val"), default={}),
}


def _error(table: dict, fields=None) -> str:
    with pytest.raises(ConfigError) as err:
        check(table, fields or TABLE, "FILE")
    message = str(err.value)
    assert "\n" not in message
    return message


# ----------------------------------------------------------------------------- the schema module

def test_one_error_class_for_every_config():
    assert issubclass(ConfigError, UserError) and issubclass(ConfigError, ValueError)
    assert fdn_config.ConfigError is ConfigError and synth_dataset.ConfigError is ConfigError
    with pytest.raises(ConfigError):
        load_preset({"street": {}})


def test_valid_table_is_normalised_with_defaults():
    out = check({"count": 2, "rate": 0, "span": [1, 2], "tags": ["b", "a"], "seeds": {"train": [3]}}, TABLE, "FILE")
    assert out == {"rate": 0.0, "count": 2, "flag": False, "name": "", "span": (1.0, 2.0), "tags": ("b", "a"),
                   "crop": [], "seeds": {"train": [3]}}
    assert type(out["rate"]) is float and type(out["count"]) is int
    assert check({"model": {"num_layers": 50}}, MODEL, "FILE") == {"model": {"num_layers": 50, "norm": "group"}}


def test_unknown_key():
    assert _error({"count": 1, "colour": 3}) == (
        "FILE: colour: unknown key (known: rate, count, flag, name, span, tags, crop, seeds)")
    assert _error({"model": {"num_layers": 18, "depth": 3}}, MODEL) == (
        "FILE: model.depth: unknown key (known: num_layers, norm)")
    assert _error({"count": 1, "seeds": {"test": [1]}}) == "FILE: seeds.test: unknown key (known: train, val)"


def test_wrong_type():
    assert _error({"count": "two"}) == 'FILE: count: must be an integer in [1, 3] (got "two")'
    assert _error({"count": 2.0}) == "FILE: count: must be an integer in [1, 3] (got 2.0)"
    assert _error({"count": True}) == "FILE: count: must be an integer in [1, 3] (got true)"
    assert _error({"count": 1, "flag": 1}) == "FILE: flag: must be true or false (got 1)"
    assert _error({"count": 1, "rate": "0.5"}) == 'FILE: rate: must be a number in [0, 1) (got "0.5")'
    assert _error({"count": 1, "name": 3}) == "FILE: name: must be a string (got 3)"
    assert _error({"count": 1, "crop": [0, 0, "a", 1]}) == 'FILE: crop[2]: must be an integer >= 0 (got "a")'
    assert _error({"count": 1, "seeds": [1]}) == "FILE: seeds: must be a table (got [1])"


def test_out_of_range():
    assert _error({"count": 4}) == "FILE: count: must be an integer in [1, 3] (got 4)"
    assert _error({"count": 1, "rate": 1.0}) == "FILE: rate: must be a number in [0, 1) (got 1.0)"
    assert _error({"count": 1, "rate": float("nan")}) == "FILE: rate: must be a number in [0, 1) (got nan)"
    assert _error({"count": 1, "span": [3, 2]}) == (
        "FILE: span: must be [min, max] with 0 <= min <= max <= 10 (got [3, 2])")
    assert _error({"count": 1, "crop": [1, 2, 3]}) == (
        "FILE: crop: must be a list of 0 or 4 items (each an integer >= 0) (got [1, 2, 3])")
    assert _error({"count": 1, "seeds": {"val": []}}) == (
        "FILE: seeds.val: must be a non-empty list (each an integer >= 0) (got [])")


def test_bad_choice():
    assert _error({"model": {"num_layers": 34}}, MODEL) == "FILE: model.num_layers: must be one of 18, 50 (got 34)"
    assert _error({"model": {"num_layers": 18, "norm": "layer"}}, MODEL) == (
        'FILE: model.norm: must be one of "group", "batch" (got "layer")')
    assert _error({"count": 1, "tags": ["a", "c"]}) == 'FILE: tags: must be a non-empty list from "a", "b" (got ["a", "c"])'


def test_missing_and_file_errors(tmp_path):
    assert _error({}) == "FILE: count: missing"
    assert _error({}, MODEL) == "FILE: model: missing table"
    bad = tmp_path / "bad.toml"
    bad.write_text("[model\n")
    with pytest.raises(ConfigError, match=rf"^{bad}: not valid TOML \(.*line 1"):
        read_toml(bad)
    with pytest.raises(ConfigError, match=rf"^{tmp_path / 'none.toml'}: file not found$"):
        read_toml(tmp_path / "none.toml")


# ----------------------------------------------------------------------------- the shipped configs

@pytest.mark.parametrize("path", sorted((ROOT / "fdn" / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_every_training_preset_validates(path):
    by_name, by_path = load_config(path.stem), load_config(path)
    validate(by_name, str(path))
    assert fdn_config.config_to_dict(by_name) | {"source": ""} == fdn_config.config_to_dict(by_path) | {"source": ""}


@pytest.mark.parametrize("path", sorted((ROOT / "scenes").glob("*.toml")), ids=lambda p: p.name)
def test_every_scene_preset_validates(path):
    cfg, name = load_preset(path)
    assert name == path.stem and set(cfg) == {"street", "buildings", "vegetation", "furniture", "traffic", "ego"}


@pytest.mark.parametrize("path", sorted((ROOT / "synth" / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_every_dataset_config_validates(path):
    cfg = synth_dataset.load_config(path)
    synth_dataset._check_presets(cfg, path)
    assert cfg["splits"] and len(cfg["size"]) == 2 and all(n > 0 for n in cfg["size"])


# ----------------------------------------------------------------------------- config <-> networks

def _accepted_values() -> list[tuple[str, object]]:
    """Every value fdn.config accepts for the options that shape the networks (from its rules)."""
    rules = fdn_config.RULES
    out = [(f"model.{k}", v) for k in ("num_layers", "norm", "upsample", "output") for v in rules[("model", k)].choices]
    lo, hi = rules[("loss", "num_scales")].lo, rules[("loss", "num_scales")].hi
    return out + [("loss.num_scales", n) for n in range(int(lo), int(hi) + 1)]


def test_the_config_choices_are_the_networks():
    """The choices are what the network code declares: a value outside them is refused by both."""
    assert fdn_config.RULES[("model", "num_layers")].choices == (18, 50)
    assert fdn_config.RULES[("loss", "num_scales")].hi == 5
    with pytest.raises(ValueError, match="num_layers"):
        ResNetEncoder(34)
    with pytest.raises(ValueError, match="upsample"):
        DistanceDecoder([64, 64, 128, 256, 512], upsample="bilinear")
    with pytest.raises(ValueError, match="scales"):
        DistanceDecoder([64, 64, 128, 256, 512], scales=tuple(range(6)))
    for key, value in [("model.num_layers", 34), ("model.upsample", "bilinear"), ("loss.num_scales", 6),
                       ("model.norm", "layer")]:
        with pytest.raises(ConfigError, match=rf"^override '{key}=\S+': {key}: must be"):
            load_config("smoke", [f"{key}={value}"])


@pytest.mark.slow
def test_every_accepted_value_builds_the_networks():
    """One option at a time on the smoke preset: build both networks, run them on one frame."""
    torch.manual_seed(0)
    for key, value in _accepted_values():
        text = f'"{value}"' if isinstance(value, str) else str(value)
        cfg = load_config("smoke", [f"{key}={text}", "model.deformable=false", "data.width=64", "data.height=32"])
        distance_net, pose_net = build_networks(cfg)
        image = torch.rand(1, 3, 32, 64)
        with torch.no_grad():
            out = distance_net(image)
            euler, translation = pose_net(image, image)
        assert sorted(out) == list(range(cfg.loss.num_scales)), (key, value)
        for s, d in out.items():
            assert d.shape == (1, 1, 32 >> s, 64 >> s) and torch.isfinite(d).all(), (key, value, s)
        assert euler.shape == translation.shape == (1, 3), (key, value)
    cfg = load_config("smoke", ["data.width=64", "data.height=32"])  # deformable, as shipped
    with torch.no_grad():
        assert build_networks(cfg)[0](torch.rand(1, 3, 32, 64))[0].shape == (1, 1, 32, 64)


def test_cli_rejects_what_the_network_cannot_build(tmp_path):
    run = subprocess.run([sys.executable, "-m", "fdn_cli", "train", "--config", "smoke", "model.num_layers=34",
                          "--out", str(tmp_path / "run")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    assert run.stderr == ("fdn train: error: override 'model.num_layers=34': model.num_layers: "
                          "must be one of 18, 50 (got 34)\n")
    assert "Traceback" not in run.stdout and not (tmp_path / "run" / "checkpoints").exists()


def test_config_validate_catches_programmatic_values():
    cfg = Config()
    cfg.model.num_layers = 34
    with pytest.raises(ConfigError, match=r"^x: model\.num_layers: must be one of 18, 50 \(got 34\)$"):
        validate(cfg, "x")


def test_training_config_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    cases = {
        "[model]\nnum_layerz = 18": "model.num_layerz: unknown key (known: deformable, init_distance, "
                                    "max_distance, min_distance, norm, num_layers, output, output_mapping, pose_init, pose_order, upsample)",
        "[modle]\nnorm = 'group'": "modle: unknown section (known: model, data, loss, optim, train)",
        "[train]\nbatch_size = 'four'": 'train.batch_size: must be an integer >= 1 (got "four")',
        "[loss]\npercentile = 0": "loss.percentile: must be a number in (0, 100] (got 0)",
        "[model]\nnorm = 'layer'": 'model.norm: must be one of "group", "batch" (got "layer")',
        "[data]\ncrop = [0, 0, 64]": "data.crop: must be a list of 0 or 4 items (each an integer >= 0) (got [0, 0, 64])",
    }
    for body, message in cases.items():
        bad.write_text(body + "\n")
        with pytest.raises(ConfigError) as err:
            load_config(bad)
        assert str(err.value) == f"{bad}: {message}"


def test_dataset_config_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    cases = {
        "frame = 2": "frame: unknown key (known: name, description, frames, size, fps, spp, shading, calib, "
                     "start_time, max_depth, denoise, exposure_ev, splits)",
        "exposure_ev = 9": "exposure_ev: must be a number in [-8, 8] (got 9)",
        'shading = "albedo"\nexposure_ev = 1': 'exposure_ev: applies to path shading only (shading is "albedo")',
        'frames = "two"': 'frames: must be an integer >= 1 (got "two")',
        "fps = 0": "fps: must be a number > 0 (got 0)",
        'shading = "flat"': 'shading: must be one of "path", "albedo" (got "flat")',
        'size = "12"': 'size: must be "WIDTHxHEIGHT" or [width, height], integers of at least 16 px (the smallest '
                         'image training accepts; got "12")',
        'size = "1x1"': 'size: must be "WIDTHxHEIGHT" or [width, height], integers of at least 16 px (the smallest '
                          'image training accepts; got "1x1")',
        "[splits.trian]\ncity = [1]": "splits.trian: unknown key (known: train, val, test)",
        "[splits.val]\ncity = [1, -2]": "splits.val.city[1]: must be an integer in [0, 4294967295] (got -2)",
        "[splits.val]\ncity = [1]\n[splits.test]\ncity = [1]":
            "splits.test.city: scene city seed 1 is also in split 'val' (splits are by scene, a scene may be "
            "in one split only)",
    }
    for body, message in cases.items():
        splits = "" if "[splits." in body else "\n[splits.train]\ncity = [1]"
        bad.write_text(body + splits + "\n")
        with pytest.raises(ConfigError) as err:
            synth_dataset.load_config(bad)
        assert str(err.value) == f"{bad}: {message}"


def test_every_field_has_a_check_that_agrees_with_its_type():
    """A field added to a dataclass gets its type's check; a rule must be of the field's type."""
    kinds = {int: "int", float: "float", bool: "bool", str: "str"}
    for section, cls in fdn_config._SECTIONS.items():
        hints = typing.get_type_hints(cls)
        fields = fdn_config.field_schema(section)
        assert list(fields) == [f.name for f in dataclasses.fields(cls)]
        for name, spec in fields.items():
            hint = hints[name]
            expected = "list" if typing.get_origin(hint) is list else kinds[hint]
            assert spec.kind == expected, (section, name, spec.kind, hint)
            default = getattr(cls(), name)
            assert check_value(spec, default, "defaults", f"{section}.{name}") == default
