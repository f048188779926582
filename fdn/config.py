"""Typed training configuration and the TOML presets (paper, cpu, smoke, kitti).

A configuration has five sections, each a dataclass: ``model``, ``data``,
``loss``, ``optim`` and ``train``. Presets live in ``fdn/configs/<name>.toml``;
a TOML file only needs the keys it changes (everything else keeps the
defaults below, which are the paper's settings where the paper gives one).

    cfg = load_config("cpu", ["train.batch_size=2", "loss.csdcl=false"])

Overrides are ``section.key=value`` with a TOML value (``true``, ``3``,
``1e-4``, ``"nearest"`` or bare ``nearest``, ``[0, 0, 64, 48]``). Every field is
checked by :mod:`fdn.schema` (its type from the dataclass, its range or choices from
``RULES``, where the network options are read from fdn.nn); unknown sections/keys and
bad values raise :class:`fdn.schema.ConfigError`, one line naming the file (or the
override) and the key: ``FILE: model.num_layers: must be one of 18, 50 (got 34)``.

Ablation switches (paper Table 2): ``loss.backward_sequence``,
``model.upsample=nearest`` (no super-resolution), ``loss.csdcl``,
``model.deformable``.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fdn.atomic import atomic_write_text
# fdn.nn imports torch (~2 s); every user of fdn.config (train, evaluate, predict, data) imports it anyway
from fdn.nn.decoder import NUM_CH_DEC, DistanceDecoder
from fdn.nn.networks import DistanceNet
from fdn.nn.resnet import NUM_LAYERS, NormKind
from fdn.sources.registry import DATA_FORMATS
from fdn.schema import Bool, Choice, ConfigError, Field, Float, Int, List, Str, check_value, config_error, read_toml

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

#: loss.scale_resolution: where each scale's terms are computed (fdn.objective.objective's module docstring).
SCALE_RESOLUTIONS = ("own", "input")
WIDE_SOURCES = ("beside", "instead")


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
    # How the sigmoid maps to the output: "auto" (the paper's: linear for distance, inverse for
    # depth) | "linear" (D = a sigma + b) | "inverse" (D = 1/(a sigma + b); on a distance network a
    # lever, fdn.nn.networks.DistanceNet)
    output_mapping: str = "auto"
    # > 0: initial output of the distance heads in metres (bias init); 0 = zero biases
    # (sigmoid 0.5: 50 m on 0.1-100 m), the paper's implicit choice
    init_distance: float = 0.0
    # PoseNet's input pairs: "temporal" (earlier, later; the past pair's transform is
    # inverted, as monodepth2) | "target_first" (target, source for every source) |
    # "chain" (neighbouring frames, composed into the wider pairs; = "temporal" for 3 frames)
    pose_order: str = "temporal"
    # PoseNet's initial translation: "travel" (along the direction of travel in the camera
    # frame, from the extrinsic) | "random" (a fresh decoder's random direction)
    pose_init: str = "travel"


@dataclass
class DataConfig:
    """Training snippets (paper Sec. "Datasets" and "Implementation Details")."""

    # Layout of the sequence folders: "auto" (detected per folder), "woodscape"
    # (WoodScape schema, fdn.sources.woodscape) or "kitti" (raw KITTI drives, fdn.sources.kitti).
    format: str = "auto"
    root: str = ""  # data.format = woodscape-release: the release folder (fdn/sources/woodscape_release.py)
    cameras: list[str] = field(default_factory=list)  # woodscape-release: only these cameras (FV, MVL, MVR, RV); [] = all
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
    # omega removes a pixel only where the unwarped sources also fit it to within this
    # photometric error (it barely changes between frames: a car at the ego's speed, the sky);
    # a far surface estimated too near then still counts (fdn.objective.losses.automask); 0 = Eq. (10)
    automask_identity_limit: float = 0.0
    # the limit applies from this optimiser step on, Eq. (10) alone before it: at the start
    # Eq. (10) also removes the near road's pixels that the constant start leaves out of the
    # fine scales' reach, which the coarse scales then bring in (with the limit from step 0
    # they count, and the near road is predicted far: issue 17's sweep_idlimit)
    automask_identity_limit_from_step: int = 0
    # and at the scales from this one on (scale 0 the finest), Eq. (10) alone at the finer ones:
    # a coarse scale's pixel is 2^s input pixels wide, so a far surface estimated too near is
    # within its reach while the near road's out-of-reach pixels stay removed at the fine scales
    automask_identity_limit_from_scale: int = 0
    # an oracle (it reads the ground truth, like train.supervision's): the limit applies only at
    # pixels whose true distance is beyond this many metres, Eq. (10) alone nearer; 0 = everywhere.
    # It asks whether the limit would free the far range if the far pixels were known
    automask_limit_oracle_m: float = 0.0
    # the same selection without the truth: the limit applies only at pixels whose predicted
    # distance (the network's own, at the finest scale, no gradient) is beyond this many metres,
    # so a far surface estimated too near still counts once it is estimated beyond it; 0 = everywhere
    automask_limit_predicted_m: float = 0.0
    ego_mask: bool = True  # M_{t->t'}: pixels without a valid projection are ignored
    backward_sequence: bool = True  # warps I_t -> I_{t-1}, I_{t+1} (ablation: false)
    csdcl: bool = True  # Eq. (12) over every pair of the snippet (ablation: false)
    num_scales: int = 4  # Eq. (13): scale n weighted 1/2^(n-1), averaged over the scales
    # where scale n's terms are computed: "own" (its resolution, images area-averaged, camera
    # resized: the coarse scales widen the photometric loss's basin, the paper's reason for
    # 4 scales) | "input" (every map upsampled to the input size first, monodepth2)
    scale_resolution: str = "own"
    # the largest frame offset |t' - t| of a source at each scale (entry s for scale s, the last
    # entry for the scales beyond), e.g. [1, 1, 2, 2] with 5-frame snippets: the +-2 frames
    # (twice the parallax of the far range) only where a pixel is 4-8 input pixels wide, so
    # the near road's larger motion stays within the coarse scales' reach (issue 17's lever);
    # [] = every frame of the snippet at every scale (the paper)
    max_offset_by_scale: list[int] = field(default_factory=list)
    # a source k > 1 frames from the target counts at a pixel only where the predicted flow to it
    # is below k times this many input pixels, i.e. the pixel moves less than this per frame (far:
    # it gets the wider baseline; near pixels keep the +-1 sources); 0 = every source everywhere
    wide_source_max_flow: float = 0.0
    # where a wide source counts: "beside" the +-1 source on its side (both enter the per-pixel
    # minimum) | "instead" of it (one source per side at every pixel: a distance that admits the
    # wide source gets no more sources to take the minimum over than one that does not)
    wide_sources: str = "beside"
    # leave the recorded moving objects (the sequences' dynamic/ masks, WoodScape's motion
    # annotation) out of the photometric and consistency terms of their target frames: the
    # static-world objective then never sees a car that travels with the camera (best explained
    # by a far surface). Needs the masks; an oracle of what moving objects cost the method
    # (the paper trains without it)
    motion_mask: bool = False
    # not in the paper (issue 17's lever against the "infinite-distance holes" of objects that
    # move with the camera): weight of fdn.objective.losses.ground_bound, nothing lies under the
    # road plane of the vehicle frame, the plane from the camera's extrinsic; 0 = off
    ground_bound: float = 0.0
    # the bound's plane this many metres under the road (camber, grade and the car's pitch on
    # real roads; the synthetic streets are flat)
    ground_margin_m: float = 0.1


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
    checkpoint_every_s: float = 300.0  # > 0: also checkpoint mid-epoch after this many seconds (0 = epoch ends only)
    # networks' compute dtype (fdn.nn.precision): "auto" = bfloat16 on CPUs with AMX/AVX512-BF16
    # and CUDA autocast, else float32; "float32", "bfloat16", "float16" (CUDA). Losses stay float32.
    precision: str = "auto"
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

# What the networks accept, read from their code (not repeated here): the ResNet depths with a
# block table, the norms, the decoder's upsampling modes and output heads, the distance net's
# output mappings. The encoder halves the image five times (one decoder stage per halving).
_DECODER_HINTS = typing.get_type_hints(DistanceDecoder.__init__)
_NET_HINTS = typing.get_type_hints(DistanceNet.__init__)
NET_STRIDE = 2 ** len(NUM_CH_DEC)
RULES: dict[tuple[str, str], Field] = {
    ("model", "num_layers"): Choice(*NUM_LAYERS),
    ("model", "norm"): Choice(*typing.get_args(NormKind)),
    ("model", "upsample"): Choice(*typing.get_args(_DECODER_HINTS["upsample"])),
    ("model", "output"): Choice(*typing.get_args(_NET_HINTS["output"])),
    ("model", "output_mapping"): Choice("auto", *typing.get_args(typing.get_args(_NET_HINTS["mapping"])[0])),
    ("model", "min_distance"): Float(0.0, lo_open=True),
    ("model", "max_distance"): Float(0.0, lo_open=True),
    ("model", "init_distance"): Float(0.0),
    ("data", "format"): Choice(*DATA_FORMATS),  # the layouts of fdn.sources.registry, and "auto"
    ("data", "cameras"): List(Choice("FV", "MVL", "MVR", "RV")),  # fdn.sources.woodscape_release.CAMERAS
    ("data", "snippet_length"): Int(2),
    ("data", "frame_stride"): Int(1),
    ("data", "crop"): List(Int(0), lengths=(0, 4)),
    ("data", "crop_reference"): List(Int(1), lengths=(0, 2)),
    ("data", "width"): Int(NET_STRIDE, multiple_of=NET_STRIDE),
    ("data", "height"): Int(NET_STRIDE, multiple_of=NET_STRIDE),
    ("data", "static_speed_kmh"): Float(0.0),
    ("data", "augmentation_probability"): Float(0.0, 1.0),
    ("data", "brightness"): Float(0.0, 1.0, hi_open=True),
    ("data", "contrast"): Float(0.0, 1.0, hi_open=True),
    ("data", "saturation"): Float(0.0, 1.0, hi_open=True),
    ("data", "hue"): Float(0.0, 0.5),
    ("data", "max_snippets"): Int(0),
    ("loss", "alpha"): Float(0.0, 1.0),
    ("loss", "beta"): Float(0.0),
    ("loss", "automask_identity_limit"): Float(0.0),
    ("loss", "automask_identity_limit_from_step"): Int(0),
    ("loss", "automask_identity_limit_from_scale"): Int(0),
    ("loss", "automask_limit_oracle_m"): Float(0.0),
    ("loss", "automask_limit_predicted_m"): Float(0.0),
    ("loss", "gamma"): Float(0.0),
    ("loss", "percentile"): Float(0.0, 100.0, lo_open=True),
    ("loss", "num_scales"): Int(1, len(NUM_CH_DEC)),  # one distance head per decoder stage
    ("loss", "scale_resolution"): Choice(*SCALE_RESOLUTIONS),
    ("loss", "max_offset_by_scale"): List(Int(1)),
    ("loss", "wide_source_max_flow"): Float(0.0),
    ("loss", "wide_sources"): Choice(*WIDE_SOURCES),
    ("loss", "ground_bound"): Float(0.0),
    ("loss", "ground_margin_m"): Float(0.0),
    ("optim", "lr"): Float(0.0, lo_open=True),
    ("optim", "lr_final"): Float(0.0, lo_open=True),
    ("optim", "final_fraction"): Float(0.0, 1.0, hi_open=True),
    ("optim", "beta1"): Float(0.0, 1.0, hi_open=True),
    ("optim", "beta2"): Float(0.0, 1.0, hi_open=True),
    ("optim", "weight_decay"): Float(0.0),
    ("optim", "grad_clip"): Float(0.0),
    ("train", "batch_size"): Int(1),
    ("train", "epochs"): Int(0),
    ("train", "time_budget_s"): Float(0.0),
    ("train", "max_steps"): Int(0),
    ("train", "num_workers"): Int(0),
    ("train", "device"): Str(convert=lambda v: _check_device(v)),
    ("train", "log_every"): Int(1),
    ("train", "image_log_every"): Int(0),
    ("train", "threads"): Int(0),
    ("train", "precision"): Choice("auto", "float32", "bfloat16", "float16"),  # fdn.nn.precision.PRECISIONS
    ("model", "pose_order"): Choice("temporal", "target_first", "chain"),  # fdn.nn.networks.PoseNet.snippet
    ("model", "pose_init"): Choice("travel", "random"),
    ("train", "supervision"): Choice("self", "gt_pose", "gt_distance"),  # fdn.training.train: the oracle ladder
    ("train", "val_every"): Int(0),
    ("train", "val_every_s"): Float(0.0),
    ("train", "val_frames"): Int(0),
    ("train", "val_snippets"): Int(0),
}


def _check_device(value: str) -> str:
    if value in ("auto", "cpu") or value == "cuda" or (value.startswith("cuda:") and value[5:].isdigit()):
        return value
    raise ValueError(f'must be "auto", "cpu", "cuda" or "cuda:N" (got "{value}")')


_BY_TYPE: dict[Any, Field] = {int: Int(), float: Float(), bool: Bool(), str: Str()}


def _type_field(typ: Any) -> Field:
    """The plain check of a dataclass field type (int, float, bool, str, list[...])."""
    if typing.get_origin(typ) is list:
        (item,) = typing.get_args(typ)
        return List(_type_field(item))
    if typ not in _BY_TYPE:
        raise TypeError(f"fdn.config: no TOML check for field type {typ!r}; add a rule to RULES")
    return _BY_TYPE[typ]


def field_schema(section: str) -> dict[str, Field]:
    """{key: Field} of one section: its rule in RULES, or its dataclass type's plain check."""
    cls = _SECTIONS[section]
    hints = typing.get_type_hints(cls)
    return {f.name: RULES.get((section, f.name)) or _type_field(hints[f.name]) for f in dataclasses.fields(cls)}


def available_presets() -> list[str]:
    """Names of the presets shipped in ``fdn/configs``."""
    return sorted(p.stem for p in PRESETS_DIR.glob("*.toml"))


def _apply_section(target: Any, section: str, values: Any, origin: str) -> None:
    if not isinstance(values, dict):
        raise config_error(origin, section, f"must be a table (got {values!r})")
    fields = field_schema(section)
    for key, value in values.items():
        if key not in fields:
            raise config_error(origin, f"{section}.{key}", f"unknown key (known: {', '.join(sorted(fields))})")
        setattr(target, key, check_value(fields[key], value, origin, f"{section}.{key}"))


def _apply_dict(cfg: Config, data: dict[str, Any], origin: str) -> None:
    for section, values in data.items():
        if section == "source":
            continue
        if section not in _SECTIONS:
            raise config_error(origin, section, f"unknown section (known: {', '.join(_SECTIONS)})")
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
    """Every field against its rule (fdn.schema), then the checks across fields; raises ConfigError."""
    for section in _SECTIONS:
        target = getattr(cfg, section)
        for key, spec in field_schema(section).items():
            check_value(spec, getattr(target, key), origin, f"{section}.{key}")
    m, d, t = cfg.model, cfg.data, cfg.train

    def need(cond: bool, key: str, msg: str) -> None:
        if not cond:
            raise config_error(origin, key, msg)

    need(m.min_distance < m.max_distance, "model.min_distance",
         f"must be < model.max_distance = {m.max_distance!r} (got {m.min_distance!r})")
    need(m.init_distance == 0 or m.min_distance < m.init_distance < m.max_distance, "model.init_distance",
         f"must be 0 or inside (model.min_distance, model.max_distance) = ({m.min_distance!r}, "
         f"{m.max_distance!r}) (got {m.init_distance!r})")
    need(not d.crop or (d.crop[2] > 0 and d.crop[3] > 0), "data.crop",
         f"needs width, height > 0 in [x0, y0, width, height] (got {d.crop})")
    need(not cfg.loss.max_offset_by_scale or max(cfg.loss.max_offset_by_scale) <= d.snippet_length // 2,
         "loss.max_offset_by_scale", f"offsets beyond the snippet's reach: data.snippet_length = {d.snippet_length} "
         f"holds frames up to {d.snippet_length // 2} from the target (got {cfg.loss.max_offset_by_scale})")
    need(not (cfg.loss.automask_limit_oracle_m > 0 and cfg.loss.automask_limit_predicted_m > 0),
         "loss.automask_limit_predicted_m", "the oracle loss.automask_limit_oracle_m already says where the limit "
         f"applies: set one of them (got {cfg.loss.automask_limit_oracle_m!r} and {cfg.loss.automask_limit_predicted_m!r})")
    need(t.epochs >= 1 or t.time_budget_s > 0 or t.max_steps > 0, "train.epochs",
         "must be >= 1 unless train.time_budget_s or train.max_steps bounds the run (got 0)")


def _resolve_source(preset_or_path: str | os.PathLike[str]) -> Path:
    text = str(preset_or_path)
    path = Path(text)
    if path.suffix == ".toml" or path.exists() or os.sep in text:
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found")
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
    data = read_toml(path)
    cfg = Config()
    _apply_dict(cfg, data, str(path))
    is_preset = path.resolve().parent == PRESETS_DIR
    if not is_preset:
        base = path.resolve().parent
        if cfg.data.dataset and not os.path.isabs(cfg.data.dataset):
            cfg.data.dataset = str(base / cfg.data.dataset)
        if cfg.data.root and not os.path.isabs(cfg.data.root):
            cfg.data.root = str(base / cfg.data.root)
        cfg.data.sequences = [s if os.path.isabs(s) else str(base / s) for s in cfg.data.sequences]
    cfg.source = str(path)
    return apply_overrides(cfg, overrides, origin=str(path))


def apply_overrides(cfg: Config, overrides: typing.Sequence[str] = (), origin: str = "config") -> Config:
    """Apply ``section.key=value`` overrides to ``cfg`` (in place), make data paths absolute, validate."""
    for text in overrides:
        section, name, value = _parse_override(text)
        if section not in _SECTIONS:
            raise config_error(f"override '{text}'", section, f"unknown section (known: {', '.join(_SECTIONS)})")
        _apply_section(getattr(cfg, section), section, {name: value}, f"override '{text}'")
    # Absolute paths: a checkpoint's configuration must not depend on the working directory.
    if cfg.data.dataset:
        cfg.data.dataset = os.path.abspath(cfg.data.dataset)
    if cfg.data.root:
        cfg.data.root = os.path.abspath(cfg.data.root)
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
