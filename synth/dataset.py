"""Train / val / test sets of rendered sequences, from a TOML config, with a manifest.

Config (see synth/configs/small.toml)::

    frames = 12            # per sequence
    size = "320x240"       # WIDTHxHEIGHT (or [w, h])
    fps = 30
    spp = 8                # path shading samples per pixel (omit: renderer default)
    shading = "path"       # or "albedo"
    calib = "front.json"   # optional WoodScape calibration, relative to the config file
    start_time = 0.0

    [splits.train]         # preset = [scene seeds]
    city = [1, 2]
    residential = [1]
    [splits.val]
    suburban = [2]

Splits are by scene (preset, seed), never by frame: the same (preset, seed) in
two splits is an error. Sequence folders are ``<split>/<preset>_<seed:04d>``;
each is rendered (or resumed) with :func:`synth.sequence.render_sequence`, then
``manifest.json`` is written: ``{"splits": {split: [relative dirs]},
"sequences": [{"dir", "split", "preset", "seed", "frames"}], "config": {...}}``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from fdn.schema import Bool, Choice, ConfigError, Dict, Field, Float, Int, List, Str, check, config_error, read_toml, show
from synth.io import write_json
from synth.presets import PRESETS, load_preset
from synth.sequence import SequenceError, parse_size, render_sequence

__all__ = ["ConfigError", "DATASET_SCHEMA", "load_config", "render_dataset", "SPLITS"]

SPLITS = ("train", "val", "test")

DATASET_SCHEMA: dict[str, Field] = {
    "name": Str(default=None),  # default: the file's stem
    "description": Str(default=None),
    "frames": Int(1, default=60),
    "size": Field("any", default="640x483", convert=lambda v: _size(v)),
    "fps": Float(0.0, lo_open=True, default=30.0),
    "spp": Int(1, default=None),  # None: the renderer's default
    "shading": Choice("path", "albedo", default="path"),
    "calib": Str(default=None),
    "start_time": Float(default=0.0),
    "max_depth": Int(1, default=3),  # path length of the path tracer
    "denoise": Bool(default=True),
    # [splits.<split>] <preset> = [seeds]
    "splits": Dict(Dict(List(Int(0), min_length=1, unique=True)), keys=SPLITS, min_length=1),
}


def _size(value: Any) -> list[int]:
    try:
        return list(parse_size(value))
    except SequenceError:
        raise ValueError(f'must be "WIDTHxHEIGHT" or [width, height], positive integers (got {show(value)})') from None


def load_config(config_path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a dataset TOML config -> normalised dict (size as [w, h], calib absolute).

    Raises ConfigError (fdn.schema) naming the file and the field.
    """
    path = Path(config_path)
    cfg = check(read_toml(path), DATASET_SCHEMA, str(path))
    if cfg["name"] is None:
        cfg["name"] = path.stem
    cfg.pop("description")
    if cfg["calib"]:
        c = Path(cfg["calib"])
        c = c if c.is_absolute() else (path.parent / c)
        if not c.is_file():
            raise config_error(str(path), "calib", f"file {c} not found")
        cfg["calib"] = str(c.resolve())
    else:
        cfg["calib"] = None
    seen: dict[tuple[str, int], str] = {}
    for split, presets in cfg["splits"].items():
        for preset, seeds in presets.items():
            for s in seeds:
                if (preset, s) in seen:
                    raise config_error(str(path), f"splits.{split}.{preset}",
                                       f"scene {preset} seed {s} is also in split '{seen[(preset, s)]}' "
                                       "(splits are by scene, a scene may be in one split only)")
                seen[(preset, s)] = split
    return cfg


def _check_presets(cfg: dict[str, Any], path: Path) -> None:
    for split, presets in cfg["splits"].items():
        for preset in presets:
            if preset in PRESETS:
                continue
            try:
                load_preset(preset)
            except ConfigError as e:
                raise config_error(str(path), f"splits.{split}.{preset}",
                                   f"unknown scene preset (built-in: {', '.join(PRESETS)}): {e}") from None


def render_dataset(config_path: str | os.PathLike, out_dir: str | os.PathLike, progress: bool = True) -> dict[str, Any]:
    """Render (resumably) every sequence of the config into out_dir and write manifest.json.

    Returns the manifest dict.
    """
    config_path = Path(config_path)
    out_dir = Path(out_dir)
    cfg = load_config(config_path)
    _check_presets(cfg, config_path)
    if out_dir.exists() and not out_dir.is_dir():
        raise SequenceError(f"output path {out_dir} exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    sequences = []
    splits: dict[str, list[str]] = {s: [] for s in SPLITS if s in cfg["splits"]}
    for split in splits:
        for preset, seeds in cfg["splits"][split].items():
            for seed in seeds:
                rel = f"{split}/{Path(preset).stem}_{seed:04d}"
                render_sequence(
                    out_dir / rel,
                    preset,
                    seed,
                    frames=cfg["frames"],
                    size=tuple(cfg["size"]),
                    fps=cfg["fps"],
                    spp=cfg["spp"],
                    shading=cfg["shading"],
                    calib=cfg["calib"],
                    start_time=cfg["start_time"],
                    progress=progress,
                    max_depth=cfg["max_depth"],
                    denoise=cfg["denoise"],
                )
                splits[split].append(rel)
                sequences.append({"dir": rel, "split": split, "preset": preset, "seed": seed, "frames": cfg["frames"]})
    manifest = {"splits": splits, "sequences": sequences, "config": cfg, "config_path": str(config_path.resolve())}
    write_json(out_dir / "manifest.json", manifest)
    return manifest
