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
import tomllib
from pathlib import Path
from typing import Any

from fdn.errors import UserError
from synth.io import write_json
from synth.sequence import SequenceError, parse_size, render_sequence

__all__ = ["ConfigError", "load_config", "render_dataset", "SPLITS"]

SPLITS = ("train", "val", "test")
_KEYS = {"frames", "size", "fps", "spp", "shading", "calib", "start_time", "splits", "name", "description", "max_depth", "denoise"}


class ConfigError(UserError):
    """A bad dataset config: the message names the file and the field."""


def load_config(config_path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a dataset TOML config -> normalised dict (size as [w, h], calib absolute)."""
    path = Path(config_path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
    unknown = sorted(set(raw) - _KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown field(s) {', '.join(unknown)} (allowed: {', '.join(sorted(_KEYS))})")

    def field(name: str, kind: type | tuple, default: Any) -> Any:
        value = raw.get(name, default)
        if value is not None and (not isinstance(value, kind) or isinstance(value, bool) and kind is not bool):
            raise ConfigError(f"{path}: field '{name}' must be {getattr(kind, '__name__', kind)}, got {value!r}")
        return value

    cfg: dict[str, Any] = {"name": field("name", str, path.stem)}
    cfg["frames"] = field("frames", int, 60)
    if cfg["frames"] < 1:
        raise ConfigError(f"{path}: field 'frames' must be >= 1, got {cfg['frames']}")
    try:
        cfg["size"] = list(parse_size(raw.get("size", "640x483")))
    except SequenceError as e:
        raise ConfigError(f"{path}: field 'size': {e}") from None
    cfg["fps"] = float(field("fps", (int, float), 30.0))
    if not cfg["fps"] > 0:
        raise ConfigError(f"{path}: field 'fps' must be > 0")
    cfg["spp"] = field("spp", int, None)
    if cfg["spp"] is not None and cfg["spp"] < 1:
        raise ConfigError(f"{path}: field 'spp' must be >= 1, got {cfg['spp']}")
    cfg["shading"] = field("shading", str, "path")
    if cfg["shading"] not in ("path", "albedo"):
        raise ConfigError(f"{path}: field 'shading' must be 'path' or 'albedo', got {cfg['shading']!r}")
    calib = field("calib", str, None)
    if calib:
        c = Path(calib)
        c = c if c.is_absolute() else (path.parent / c)
        if not c.is_file():
            raise ConfigError(f"{path}: field 'calib': file {c} not found")
        cfg["calib"] = str(c.resolve())
    else:
        cfg["calib"] = None
    cfg["start_time"] = float(field("start_time", (int, float), 0.0))
    cfg["max_depth"] = field("max_depth", int, 3)
    cfg["denoise"] = field("denoise", bool, True)

    splits = raw.get("splits")
    if not isinstance(splits, dict) or not splits:
        raise ConfigError(f"{path}: field 'splits' must be a table like [splits.train] city = [1, 2]")
    seen: dict[tuple[str, int], str] = {}
    norm: dict[str, dict[str, list[int]]] = {}
    for split, presets in splits.items():
        if split not in SPLITS:
            raise ConfigError(f"{path}: field 'splits.{split}': unknown split (use {', '.join(SPLITS)})")
        if not isinstance(presets, dict):
            raise ConfigError(f"{path}: field 'splits.{split}' must be a table preset = [seeds]")
        norm[split] = {}
        for preset, seeds in presets.items():
            where = f"splits.{split}.{preset}"
            if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
                raise ConfigError(f"{path}: field '{where}' must be a non-empty list of non-negative integer seeds")
            if len(set(seeds)) != len(seeds):
                raise ConfigError(f"{path}: field '{where}' repeats a seed")
            for s in seeds:
                if (preset, s) in seen:
                    raise ConfigError(
                        f"{path}: field '{where}': scene {preset} seed {s} is also in split '{seen[(preset, s)]}' "
                        "(splits are by scene, a scene may be in one split only)"
                    )
                seen[(preset, s)] = split
            norm[split][preset] = list(seeds)
    cfg["splits"] = norm
    return cfg


def _check_presets(cfg: dict[str, Any], path: Path) -> None:
    from synth import scene as scene_module

    for split, presets in cfg["splits"].items():
        for preset in presets:
            if preset in scene_module.PRESETS:
                continue
            try:
                scene_module.load_preset(preset)
            except Exception as e:
                raise ConfigError(
                    f"{path}: field 'splits.{split}.{preset}': unknown scene preset "
                    f"(built-in: {', '.join(scene_module.PRESETS)}): {e}"
                ) from None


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
