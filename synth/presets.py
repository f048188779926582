"""Scene presets: the schema of scenes/<name>.toml and its loader.

A preset sets the street, building, vegetation, furniture, traffic and ego parameters of
:func:`synth.scene.build_world`; every field is required and checked (type, range, choice)
by :mod:`fdn.schema`, and ``extends = "<preset or path>"`` inherits the fields it does not
set from another preset (a path is relative to the extending file). Errors are
:class:`fdn.schema.ConfigError`, one line naming the file and the field::

    scenes/city.toml: street.lane_width_m: must be a number in [2.5, 4.5] (got 5.0)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fdn.schema import (
    Bool,
    Choice,
    ConfigError,
    Float,
    Int,
    Range,
    Str,
    Subset,
    Table,
    check,
    config_error,
    read_toml,
    show,
)
from synth.textures import FACADE_TEXTURES

__all__ = ["SCENES_DIR", "PRESETS", "PRESET_SCHEMA", "load_preset"]

SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"
PRESETS = ("city", "residential", "suburban")

# Every section and field is required (a preset is complete once `extends` is resolved).
PRESET_SCHEMA = {
    "description": Str(default=None),
    "extends": Str(default=None),
    "street": Table({
        "lanes_per_direction": Int(1, 3),
        "side_lanes_per_direction": Int(1, 3),
        "lane_width_m": Float(2.5, 4.5),
        "parking_lane_m": Float(0.0, 3.0),
        "sidewalk_m": Float(1.0, 8.0),
        "curb_height_m": Float(0.05, 0.25),
        "corner_radius_m": Float(2.0, 20.0),
    }),
    "buildings": Table({
        "setback_m": Float(0.0, 30.0),
        "height_m": Range(2.5, 120.0),
        "floor_height_m": Float(2.4, 5.0),
        "frontage_m": Range(4.0, 80.0),
        "depth_m": Range(4.0, 60.0),
        "gap_m": Range(0.0, 40.0),
        "roof": Choice("flat", "pitched"),
        "facades": Subset(*FACADE_TEXTURES),
        "shopfronts": Bool(),
    }),
    "vegetation": Table({
        "street_tree_spacing_m": Float(0.0, 200.0),
        "tree_probability": Float(0.0, 1.0),
        "yard_trees_per_100m": Float(0.0, 40.0),
        "hedge_probability": Float(0.0, 1.0),
        "ground": Choice("plaza", "grass"),
    }),
    "furniture": Table({
        "light_spacing_m": Float(0.0, 500.0),
        "signs_per_100m": Float(0.0, 20.0),
    }),
    "traffic": Table({
        "parked_occupancy": Float(0.0, 1.0),
        "driveway_parking": Float(0.0, 1.0),
        "oncoming_cars": Int(0, 20),
        "cross_cars": Int(0, 20),
        "speed_kmh": Range(5.0, 80.0),
    }),
    "ego": Table({
        "cruise_speed_kmh": Float(5.0, 60.0),
        "cruise_s": Float(0.0, 30.0),
        "brake_s": Float(1.0, 10.0),
        "stop_s": Float(0.3, 10.0),
        "launch_s": Float(0.5, 10.0),
        "turn_speed_kmh": Float(5.0, 25.0),
        "exit_speed_kmh": Float(5.0, 60.0),
        "exit_accel_s": Float(0.5, 10.0),
        "lead_gap_m": Float(0.0, 60.0),
    }),
}
_SECTIONS = [k for k, f in PRESET_SCHEMA.items() if f.kind == "table"]
#: Smallest non-zero spacings (field, metres, why): closer, neighbouring objects intersect.
_MIN_SPACINGS: tuple[tuple[str, float, str], ...] = (
    ("vegetation.street_tree_spacing_m", 4.0, "two tree crowns (radius 1.6 to 2.6 m) apart"),
    ("furniture.light_spacing_m", 5.0, "a street light's arm (1.6 m) and lamp apart"),
)


def _merge(base: dict, override: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


def preset_path(preset: str | Path) -> Path:
    """The TOML file a preset names: a bare name (no ".toml", no "/") is scenes/<name>.toml, anything
    else a path (relative to the working directory). Not checked to exist."""
    text = str(preset)
    path = Path(text)
    if path.suffix != ".toml" and path.parent == Path(".") and "/" not in text:
        return SCENES_DIR / f"{text}.toml"
    return path


def _resolve_raw(preset: str | Path | dict, depth: int = 0) -> tuple[dict, str, str]:
    """(raw merged dict, source label for errors, preset name)."""
    if depth > 8:
        raise config_error(str(preset), "extends", "chain too deep (more than 8 presets)")
    if isinstance(preset, dict):
        raw, source, name = dict(preset), "<preset dict>", str(preset.get("name", "custom"))
        raw.pop("name", None)
    else:
        text = str(preset)
        path = preset_path(text)
        if path != Path(text):  # a bare name: one of scenes/
            if not path.exists():
                raise ConfigError(f"{path}: unknown preset {show(text)} (known: {', '.join(PRESETS)}; "
                                  "or pass a path to a .toml file)")
        if not path.exists():
            raise ConfigError(f"{path}: preset file not found (presets: {', '.join(PRESETS)})")
        raw, source, name = read_toml(path), str(path), path.stem
    base = raw.get("extends")
    if base is not None:
        if not isinstance(base, str):
            raise config_error(source, "extends", f"must be a preset name or a path (got {show(base)})")
        target: str | Path = base
        if ("/" in base or base.endswith(".toml")) and not isinstance(preset, dict):
            target = (Path(source).parent / base).resolve()   # relative to the extending file
        parent, _, _ = _resolve_raw(target, depth + 1)
        raw = _merge(parent, {k: v for k, v in raw.items() if k != "extends"})
    return raw, source, name


def load_preset(preset: str | Path | dict) -> tuple[dict[str, dict[str, Any]], str]:
    """Validated preset config {section: {field: value}} and its name.

    `preset`: a name in scenes/ (city, residential, suburban), a path to a .toml file, or a dict
    with the same structure (may use ``extends``). Numbers come back as float (int fields as
    int), ranges as (min, max) tuples, facades as a tuple. Raises ConfigError naming the file
    and the field.
    """
    raw, source, name = _resolve_raw(preset)
    checked = check(raw, PRESET_SCHEMA, source)
    config: dict[str, dict[str, Any]] = {section: checked[section] for section in _SECTIONS}
    s = config["street"]
    if s["corner_radius_m"] < s["sidewalk_m"] + 0.5:
        raise config_error(source, "street.corner_radius_m", f"must be at least street.sidewalk_m + 0.5 = "
                           f"{s['sidewalk_m'] + 0.5} (got {show(s['corner_radius_m'])})")
    e = config["ego"]
    if e["turn_speed_kmh"] > e["cruise_speed_kmh"] + 10:
        raise config_error(source, "ego.turn_speed_kmh", f"must be at most ego.cruise_speed_kmh + 10 = "
                           f"{e['cruise_speed_kmh'] + 10} (got {show(e['turn_speed_kmh'])})")
    if 0 < e["lead_gap_m"] < 10.0:
        raise config_error(source, "ego.lead_gap_m", f"must be 0 (no lead car) or >= 10 (got {show(e['lead_gap_m'])})")
    # spacings: each street gets length / spacing objects, so a tiny spacing (0.001 m) passed the
    # range check and built millions of meshes until memory ran out; below these, objects overlap
    for field, least, why in _MIN_SPACINGS:
        section, key = field.split(".")
        value = config[section][key]
        if 0 < value < least:
            raise config_error(source, field, f"must be 0 (none) or >= {least:g} m, {why} (got {show(value)})")
    return config, name
