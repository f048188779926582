"""Typed training configuration and the TOML presets (paper, cpu, smoke, kitti).

A configuration has five sections, each a dataclass: ``model``, ``data``,
``loss``, ``optim`` and ``train``. Presets live in ``fdn/configs/<name>.toml``;
a TOML file only needs the keys it changes (everything else keeps the
defaults below, which are the paper's settings where the paper gives one).

    cfg = load_config("cpu", ["train.batch_size=2", "loss.csdcl=false"])

Overrides are ``section.key=value`` with a TOML value (``true``, ``3``,
``1e-4``, ``"nearest"`` or bare ``nearest``, ``[0, 0, 64, 48]``). Unknown
sections/keys and values of the wrong type or outside their allowed range
raise :class:`ConfigError` naming the file (or ``override``) and the key.

Ablation switches (paper Table 2): ``loss.backward_sequence``,
``model.upsample=nearest`` (no super-resolution), ``loss.csdcl``,
``model.deformable``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fdn.atomic import atomic_write_text
from fdn.errors import UserError

__all__ = [
    "ConfigError",
    "ModelConfig",
    "DataConfig",
    "LossConfig",
    "OptimConfig",
    "TrainConfig",
    "Config",
    "PRESETS_DIR",
    "available_presets",
    "load_config",
    "apply_overrides",
    "validate",
    "config_from_dict",
    "config_to_dict",
    "dump_toml",
    "save_config",
]

PRESETS_DIR = Path(__file__).resolve().parent / "configs"


class ConfigError(UserError, ValueError):
    """A configuration file or override is invalid; the message names the file and the key."""


@dataclass
class ModelConfig:
    """Distance and pose networks (paper Sec. "Network Details")."""

    num_layers: int = 18  # ResNet18 (or 50) encoder for both networks
    norm: str = "group"  # "group" (GN, G=32; the paper's choice) | "batch"
    deformable: bool = True  # DCN in conv3-5 and the decoder (ablation: false)
    upsample: str = "pixelshuffle"  # sub-pixel super-resolution | "nearest" (ablation)
    min_distance: float = 0.1  # D = a sigma + b constrained to [min, max]
    max_distance: float = 100.0
    output: str = "distance"  # "distance" (fisheye) | "depth" (pinhole, D = 1/(a sigma + b))
    # > 0: initial output of the distance heads in metres (bias init); 0 = zero biases
    # (sigmoid 0.5: 50 m on 0.1-100 m), the paper's implicit choice
    init_distance: float = 0.0
    # PoseNet's input pairs: "temporal" (earlier, later; the past pair's transform is
    # inverted, as monodepth2) | "target_first" (target, source for every source)
    pose_order: str = "temporal"
    # PoseNet's initial translation: "travel" (along the direction of travel in the camera
    # frame, from the extrinsic) | "random" (a fresh decoder's random direction)
    pose_init: str = "travel"


@dataclass
class DataConfig:
    """Training snippets (paper Sec. "Datasets" and "Implementation Details")."""

    # Layout of the sequence folders: "auto" (detected per folder), "woodscape"
    # (WoodScape schema, fdn.io_woodscape) or "kitti" (raw KITTI drives, fdn.io_kitti).
    format: str = "auto"
    dataset: str = ""  # dataset folder with manifest.json (relative paths resolve against the config file)
    sequences: list[str] = field(default_factory=list)  # explicit sequence folders (instead of a manifest)
    split: str = "train"
    val_split: str = "val"
    snippet_length: int = 3  # N (paper: 3); the target is the centre frame
    frame_stride: int = 1  # frames between consecutive snippet frames
    # Crop (x0, y0, width, height) in pixels of the recorded image, applied before
    # the resize; [] = no crop. The paper crops 1024x512 out of the raw image to
    # remove the bumper and the car's own shadow, then resizes to 512x256.
    crop: list[int] = field(default_factory=list)
    # [W, H] of the image the crop is written for; a recording of another size gets the
    # crop scaled to it (rounded to whole pixels). [] = the crop is in the recording's pixels.
    crop_reference: list[int] = field(default_factory=list)
    width: int = 512  # network input size
    height: int = 256
    static_speed_kmh: float = 2.0  # snippets with a frame slower than this are dropped
    color_augmentation: bool = True
    augmentation_probability: float = 0.5  # monodepth2: jitter half of the snippets
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.1
    max_snippets: int = 0  # 0 = all; else a deterministic subset (for quick runs)


@dataclass
class LossConfig:
    """Objective, Eq. (13) with Eqs. (8)-(12)."""

    alpha: float = 0.85  # SSIM weight in the photometric error, Eq. (8)
    beta: float = 0.001  # edge-aware smoothness weight, Eq. (11)
    gamma: float = 0.001  # cross-sequence distance consistency weight, Eq. (12)
    percentile: float = 95.0  # photometric errors above this percentile get zero gradient
    automask: bool = True  # static-pixel mask omega, Eq. (10)
    ego_mask: bool = True  # M_{t->t'}: pixels without a valid projection are ignored
    backward_sequence: bool = True  # warps I_t -> I_{t-1}, I_{t+1} (ablation: false)
    csdcl: bool = True  # Eq. (12) over every pair of the snippet (ablation: false)
    num_scales: int = 4  # Eq. (13): scale n weighted 1/2^(n-1), averaged over the scales


@dataclass
class OptimConfig:
    """Adam with a step learning-rate schedule (paper: 1e-4 for 20 epochs, 1e-5 for 5)."""

    lr: float = 1e-4
    lr_final: float = 1e-5
    final_fraction: float = 0.2  # the last fifth of the epochs (or of the time budget) uses lr_final
    beta1: float = 0.9
    beta2: float = 0.999
    weight_decay: float = 0.0
    grad_clip: float = 0.0  # 0 = no clipping


@dataclass
class TrainConfig:
    batch_size: int = 20
    epochs: int = 25
    time_budget_s: float = 0.0  # > 0: stop (and checkpoint) after this many seconds of training
    max_steps: int = 0  # > 0: stop after this many optimiser steps in total
    num_workers: int = 4
    seed: int = 0
    device: str = "auto"  # "auto" (cuda when available) | "cpu" | "cuda" | "cuda:N"
    log_every: int = 50  # TensorBoard scalars every this many steps
    image_log_every: int = 500  # TensorBoard images every this many steps (0 = never)
    progress: bool = True  # tqdm progress bar
    threads: int = 0  # torch.set_num_threads on CPU (0 = leave torch's default)
    # "self" (the paper's objective) | oracles: "gt_pose" (ground-truth relative poses in
    # place of PoseNet's, translation still scaled by dx) | "gt_distance" (DistanceNet
    # supervised on ground-truth distance, L1 on log distance)
    supervision: str = "self"
    # Ground-truth validation on data.val_split while training (the loss never reads it):
    # every val_every steps and/or val_every_s training seconds (0 = off), on val_frames
    # evenly spaced frames and val_snippets snippets; written to <run>/curve.json
    val_every: int = 0
    val_every_s: float = 0.0
    val_frames: int = 24
    val_snippets: int = 8


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # Where the configuration came from (a preset name or a file); informational.
    source: str = ""


_SECTIONS: dict[str, type] = {
    "model": ModelConfig,
    "data": DataConfig,
    "loss": LossConfig,
    "optim": OptimConfig,
    "train": TrainConfig,
}

_CHOICES: dict[tuple[str, str], tuple[str, ...]] = {
    ("model", "norm"): ("group", "batch"),
    ("model", "upsample"): ("pixelshuffle", "nearest"),
    ("model", "output"): ("distance", "depth"),
    ("data", "format"): ("auto", "woodscape", "kitti"),
    ("model", "pose_order"): ("temporal", "target_first"),
    ("model", "pose_init"): ("travel", "random"),
    ("train", "supervision"): ("self", "gt_pose", "gt_distance"),
}


def available_presets() -> list[str]:
    """Names of the presets shipped in ``fdn/configs``."""
    return sorted(p.stem for p in PRESETS_DIR.glob("*.toml"))


def _coerce(value: Any, typ: Any, where: str) -> Any:
    """Check/convert one TOML value to the dataclass field type, or raise ConfigError."""
    origin = typing.get_origin(typ)
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is list:
        (item_type,) = typing.get_args(typ)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return [_coerce(v, item_type, f"{where}[{i}]") for i, v in enumerate(value)]
    raise ConfigError(f"{where}: unsupported field type {typ!r}")  # pragma: no cover


def _apply_section(target: Any, section: str, values: Any, origin: str) -> None:
    if not isinstance(values, dict):
        raise ConfigError(f"{origin}: [{section}] must be a table, got {values!r}")
    hints = typing.get_type_hints(type(target))
    names = {f.name for f in dataclasses.fields(target)}
    for key, value in values.items():
        if key not in names:
            raise ConfigError(
                f"{origin}: unknown key '{section}.{key}' (known keys of [{section}]: {', '.join(sorted(names))})"
            )
        setattr(target, key, _coerce(value, hints[key], f"{origin}: {section}.{key}"))


def _apply_dict(cfg: Config, data: dict[str, Any], origin: str) -> None:
    for section, values in data.items():
        if section == "source":
            continue
        if section not in _SECTIONS:
            raise ConfigError(
                f"{origin}: unknown section '{section}' (known sections: {', '.join(_SECTIONS)})"
            )
        _apply_section(getattr(cfg, section), section, values, origin)


def _parse_override(text: str) -> tuple[str, str, Any]:
    if "=" not in text:
        raise ConfigError(f"override '{text}': expected section.key=value")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if key.count(".") != 1:
        raise ConfigError(f"override '{text}': the key must be section.key (e.g. train.batch_size)")
    section, name = key.split(".")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word such as nearest or a path
    return section, name, value


def validate(cfg: Config, origin: str = "config") -> None:
    """Range and consistency checks; raises ConfigError naming the key."""
    for (section, key), choices in _CHOICES.items():
        value = getattr(getattr(cfg, section), key)
        if value not in choices:
            raise ConfigError(f"{origin}: {section}.{key} must be one of {choices}, got {value!r}")
    m, d, lo, o, t = cfg.model, cfg.data, cfg.loss, cfg.optim, cfg.train

    def need(cond: bool, key: str, msg: str) -> None:
        if not cond:
            raise ConfigError(f"{origin}: {key} {msg}")

    need(m.num_layers in (18, 34, 50), "model.num_layers", f"must be 18, 34 or 50, got {m.num_layers}")
    need(0 < m.min_distance < m.max_distance, "model.min_distance/max_distance",
         f"need 0 < min < max, got {m.min_distance}, {m.max_distance}")
    need(m.init_distance == 0 or m.min_distance < m.init_distance < m.max_distance, "model.init_distance",
         f"must be 0 or inside (min_distance, max_distance), got {m.init_distance}")
    need(d.snippet_length >= 2, "data.snippet_length", f"must be >= 2, got {d.snippet_length}")
    need(d.frame_stride >= 1, "data.frame_stride", f"must be >= 1, got {d.frame_stride}")
    need(len(d.crop) in (0, 4), "data.crop", f"must be [] or [x0, y0, width, height], got {d.crop}")
    if d.crop:
        need(d.crop[0] >= 0 and d.crop[1] >= 0 and d.crop[2] > 0 and d.crop[3] > 0, "data.crop",
             f"needs x0, y0 >= 0 and width, height > 0, got {d.crop}")
    need(len(d.crop_reference) in (0, 2) and all(v > 0 for v in d.crop_reference), "data.crop_reference",
         f"must be [] or [width, height], got {d.crop_reference}")
    need(d.width > 0 and d.height > 0, "data.width/height", f"must be positive, got {d.width}x{d.height}")
    # The encoder downsamples by 32; the decoder's skip connections need multiples of 32.
    need(d.width % 32 == 0 and d.height % 32 == 0, "data.width/height",
         f"must be multiples of 32 (the encoder's stride), got {d.width}x{d.height}")
    need(d.static_speed_kmh >= 0, "data.static_speed_kmh", "must be >= 0")
    need(0 <= d.augmentation_probability <= 1, "data.augmentation_probability", "must be in [0, 1]")
    for key in ("brightness", "contrast", "saturation"):
        need(0 <= getattr(d, key) < 1, f"data.{key}", "must be in [0, 1)")
    need(0 <= d.hue <= 0.5, "data.hue", "must be in [0, 0.5]")
    need(d.max_snippets >= 0, "data.max_snippets", "must be >= 0")
    need(0 <= lo.alpha <= 1, "loss.alpha", f"must be in [0, 1], got {lo.alpha}")
    need(lo.beta >= 0 and lo.gamma >= 0, "loss.beta/gamma", "must be >= 0")
    need(0 < lo.percentile <= 100, "loss.percentile", f"must be in (0, 100], got {lo.percentile}")
    need(1 <= lo.num_scales <= 4, "loss.num_scales", f"must be 1..4, got {lo.num_scales}")
    need(o.lr > 0 and o.lr_final > 0, "optim.lr/lr_final", "must be > 0")
    need(0 <= o.final_fraction < 1, "optim.final_fraction", "must be in [0, 1)")
    need(0 <= o.beta1 < 1 and 0 <= o.beta2 < 1, "optim.beta1/beta2", "must be in [0, 1)")
    need(o.grad_clip >= 0 and o.weight_decay >= 0, "optim.grad_clip/weight_decay", "must be >= 0")
    need(t.batch_size >= 1, "train.batch_size", f"must be >= 1, got {t.batch_size}")
    need(t.epochs >= 1 or t.time_budget_s > 0 or t.max_steps > 0, "train.epochs",
         "must be >= 1 unless train.time_budget_s or train.max_steps bounds the run")
    need(t.time_budget_s >= 0 and t.max_steps >= 0, "train.time_budget_s/max_steps", "must be >= 0")
    need(t.num_workers >= 0, "train.num_workers", "must be >= 0")
    need(t.log_every >= 1 and t.image_log_every >= 0, "train.log_every/image_log_every",
         "log_every must be >= 1, image_log_every >= 0")
    need(t.device == "auto" or t.device == "cpu" or t.device.startswith("cuda"), "train.device",
         f"must be auto, cpu or cuda[:N], got {t.device!r}")
    need(t.threads >= 0, "train.threads", "must be >= 0")
    need(t.val_every >= 0 and t.val_every_s >= 0, "train.val_every/val_every_s", "must be >= 0")
    need(t.val_frames >= 0 and t.val_snippets >= 0, "train.val_frames/val_snippets", "must be >= 0")


def _resolve_source(preset_or_path: str | os.PathLike[str]) -> Path:
    text = str(preset_or_path)
    path = Path(text)
    if path.suffix == ".toml" or path.exists() or os.sep in text:
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        return path
    candidate = PRESETS_DIR / f"{text}.toml"
    if not candidate.is_file():
        raise ConfigError(
            f"unknown preset '{text}' (presets: {', '.join(available_presets())}; or give a .toml path)"
        )
    return candidate


def load_config(preset_or_path: str | os.PathLike[str] = "paper", overrides: typing.Sequence[str] = ()) -> Config:
    """Load a preset name (``paper``, ``cpu``, ``smoke``) or a TOML file, then apply overrides.

    Relative ``data.dataset`` / ``data.sequences`` paths in a file resolve against the
    current directory (presets) or the file's folder (user files), so a config next to
    its data works from anywhere.
    """
    path = _resolve_source(preset_or_path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc
    cfg = Config()
    _apply_dict(cfg, data, str(path))
    is_preset = path.resolve().parent == PRESETS_DIR
    if not is_preset:
        base = path.resolve().parent
        if cfg.data.dataset and not os.path.isabs(cfg.data.dataset):
            cfg.data.dataset = str(base / cfg.data.dataset)
        cfg.data.sequences = [s if os.path.isabs(s) else str(base / s) for s in cfg.data.sequences]
    cfg.source = str(path)
    return apply_overrides(cfg, overrides, origin=str(path))


def apply_overrides(cfg: Config, overrides: typing.Sequence[str] = (), origin: str = "config") -> Config:
    """Apply ``section.key=value`` overrides to ``cfg`` (in place), make data paths absolute, validate."""
    for text in overrides:
        section, name, value = _parse_override(text)
        if section not in _SECTIONS:
            raise ConfigError(f"override '{text}': unknown section '{section}' (known: {', '.join(_SECTIONS)})")
        _apply_section(getattr(cfg, section), section, {name: value}, f"override '{text}'")
    # Absolute paths: a checkpoint's configuration must not depend on the working directory.
    if cfg.data.dataset:
        cfg.data.dataset = os.path.abspath(cfg.data.dataset)
    cfg.data.sequences = [os.path.abspath(s) for s in cfg.data.sequences]
    validate(cfg, origin if not overrides else f"{origin} (+ overrides)")
    return cfg


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Plain nested dict (what checkpoints store)."""
    return dataclasses.asdict(cfg)


def config_from_dict(data: dict[str, Any], origin: str = "checkpoint") -> Config:
    """Inverse of :func:`config_to_dict`; unknown keys raise ConfigError naming ``origin``."""
    cfg = Config()
    _apply_dict(cfg, data, origin)
    cfg.source = str(data.get("source", ""))
    validate(cfg, origin)
    return cfg


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def dump_toml(cfg: Config) -> str:
    """The configuration as TOML text that :func:`load_config` reads back to an equal Config."""
    lines = [f"# fdn training configuration (from {cfg.source or 'defaults'})"]
    for section in _SECTIONS:
        lines.append(f"\n[{section}]")
        for f in dataclasses.fields(getattr(cfg, section)):
            lines.append(f"{f.name} = {_toml_value(getattr(getattr(cfg, section), f.name))}")
    return "\n".join(lines) + "\n"


def save_config(cfg: Config, path: str | os.PathLike[str]) -> None:
    """Write the configuration as TOML, atomically."""
    atomic_write_text(path, dump_toml(cfg))
