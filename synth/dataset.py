"""Train / val / test sets of rendered sequences, from a TOML config, with a manifest.

Config (see synth/configs/small.toml)::

    frames = 12            # per sequence
    size = "320x240"       # WIDTHxHEIGHT (or [w, h])
    fps = 30
    spp = 8                # path shading samples per pixel (omit: renderer default)
    shading = "path"       # or "albedo"
    exposure_ev = 0.0      # path shading: stops added to the metered exposure (synth.render)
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

Sharding (``fdn synth dataset ... --shard I/N``, or ``FDN_SHARD=I/N``, or a Slurm
job array): shard I of N renders the sequences k = I, I + N, I + 2N, ... of the
config's order, so N processes or machines fill one folder. The manifest depends
on the config alone and is written, atomically, by whichever shard finds the whole
dataset complete once its own part is done. :func:`verify_dataset`
(``fdn synth verify DIR``) lists the missing or incomplete frames.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Mapping

from fdn.errors import UserError
from fdn.schema import Bool, Choice, ConfigError, Dict, Field, Float, Int, List, Str, check, config_error, read_toml, show
from fdn.sources.base import MIN_IMAGE_SIDE
from synth.io import write_json
from synth.render import MAX_EXPOSURE_EV
from synth.presets import PRESETS, load_preset, preset_path
from synth.sequence import MAX_SEED, SequenceError, frame_complete, parse_size, render_sequence

__all__ = [
    "ConfigError",
    "DATASET_SCHEMA",
    "load_config",
    "render_dataset",
    "render_dataset_shard",
    "ShardResult",
    "dataset_sequences",
    "dataset_manifest",
    "parse_shard",
    "resolve_shard",
    "verify_dataset",
    "VerifyReport",
    "dataset_command",
    "verify_command",
    "SPLITS",
    "SHARD_ENV",
]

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
    "exposure_ev": Float(-MAX_EXPOSURE_EV, MAX_EXPOSURE_EV, default=0.0),  # path shading only
    # [splits.<split>] <preset> = [seeds]
    # seeds within 32 bits (synth.sequence.MAX_SEED): a larger one would render a smaller one's scene
    "splits": Dict(Dict(List(Int(0, MAX_SEED), min_length=1, unique=True)), keys=SPLITS, min_length=1),
}


def _size(value: Any) -> list[int]:
    try:
        return list(parse_size(value))
    except SequenceError:
        raise ValueError(f'must be "WIDTHxHEIGHT" or [width, height], integers of at least {MIN_IMAGE_SIDE} px '
                         f"(the smallest image training accepts; got {show(value)})") from None


def load_config(config_path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a dataset TOML config -> normalised dict (size as [w, h], calib absolute).

    Raises ConfigError (fdn.schema) naming the file and the field.
    """
    path = Path(config_path)
    cfg = check(read_toml(path), DATASET_SCHEMA, str(path))
    if cfg["name"] is None:
        cfg["name"] = path.stem
    cfg.pop("description")
    if cfg["exposure_ev"] != 0.0 and cfg["shading"] != "path":
        raise config_error(str(path), "exposure_ev", f"applies to path shading only (shading is {show(cfg['shading'])})")
    if cfg["calib"]:
        c = Path(cfg["calib"])
        c = c if c.is_absolute() else (path.parent / c)
        if not c.is_file():
            raise config_error(str(path), "calib", f"file {c} not found")
        cfg["calib"] = str(c.resolve())
    else:
        cfg["calib"] = None
    _check_scenes_once(cfg, path)
    return cfg


def _check_scenes_once(cfg: dict[str, Any], path: Path) -> None:
    """ConfigError unless every scene (preset file, seed) is in one split, once, with a folder of its own.

    After normalisation: a preset is the file it names (``city``, ``scenes/city.toml`` and
    ``./scenes/../scenes/city.toml`` are one scene file, synth.presets.preset_path), the seed the
    integer the schema checked (within 32 bits, so no two seeds render one scene). Two preset files
    with one file name (``a/city.toml``, ``b/city.toml``) would share the folder ``<split>/city_<seed>``.
    """
    seen: dict[tuple[str, int], tuple[str, str]] = {}  # (preset file, seed) -> (split, preset as written)
    folders: dict[str, str] = {}  # sequence folder -> preset as written
    for split, presets in cfg["splits"].items():
        for preset, seeds in presets.items():
            scene_file = os.path.normpath(os.path.abspath(preset_path(preset)))
            for s in seeds:
                field = f"splits.{split}.{preset}"
                first = seen.get((scene_file, s))
                alias = first is not None and first[1] != preset  # one file, two spellings
                as_first = f" as {first[1]}" if alias else ""
                same = f"the same preset file {scene_file}" if alias else ""
                if first is not None and first[0] == split:
                    raise config_error(str(path), field, f"scene {preset} seed {s} is listed twice in split '{split}'"
                                       + (f"{as_first} ({same})" if alias else ""))  # fmt: skip
                if first is not None:
                    raise config_error(str(path), field,
                                       f"scene {preset} seed {s} is also in split '{first[0]}'{as_first} "
                                       f"({same + '; ' if alias else ''}splits are by scene, a scene may be in one "
                                       "split only)")  # fmt: skip
                seen[(scene_file, s)] = (split, preset)
                folder = f"{split}/{Path(preset).stem}_{s:04d}"  # dataset_sequences' name
                if folder in folders:
                    raise config_error(str(path), field, f"seed {s} would render into {folder}, the folder of preset "
                                       f"{folders[folder]} (two preset files named {Path(preset).name}; rename one)")  # fmt: skip
                folders[folder] = preset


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


def dataset_sequences(cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """Every sequence of a loaded config, in the manifest's order (split, preset, seed as in the config).

    Each entry is ``{"dir", "split", "preset", "seed", "frames"}`` (``dir`` relative to the
    dataset folder). The order, and with it the shard of each sequence, depends on the
    config alone.
    """
    sequences = []
    for split in (s for s in SPLITS if s in cfg["splits"]):
        for preset, seeds in cfg["splits"][split].items():
            for seed in seeds:
                sequences.append({"dir": f"{split}/{Path(preset).stem}_{seed:04d}", "split": split, "preset": preset,
                                  "seed": seed, "frames": cfg["frames"]})
    return sequences


def dataset_manifest(cfg: dict[str, Any], config_path: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a config: derived from the config alone, so every shard writes the same bytes."""
    sequences = dataset_sequences(cfg)
    splits: dict[str, list[str]] = {s: [] for s in SPLITS if s in cfg["splits"]}
    for seq in sequences:
        splits[seq["split"]].append(seq["dir"])
    return {"splits": splits, "sequences": sequences, "config": cfg, "config_path": str(Path(config_path).resolve())}


def render_dataset(
    config_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    progress: bool = True,
    shard: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """Render (resumably) the config's sequences into out_dir; write manifest.json once all are complete.

    shard: (index, count), 0 <= index < count: render only the sequences k with
    k % count == index (k their position in :func:`dataset_sequences`), so that
    ``count`` processes or machines fill one folder; None renders all of them.
    Returns the manifest dict (see :func:`render_dataset_shard` for what a shard did).
    """
    return render_dataset_shard(config_path, out_dir, progress=progress, shard=shard).manifest


@dataclasses.dataclass
class ShardResult:
    """What one :func:`render_dataset_shard` call did.

    manifest: the dataset's manifest (all sequences of the config); rendered: the
    ``dir`` of each sequence this shard rendered or resumed; manifest_written:
    whether manifest.json was written (only once the whole dataset is complete);
    incomplete: the ``dir`` of every sequence of the dataset still incomplete.
    """

    manifest: dict[str, Any]
    rendered: list[str]
    manifest_written: bool
    incomplete: list[str]


def render_dataset_shard(
    config_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    progress: bool = True,
    shard: tuple[int, int] | None = None,
) -> ShardResult:
    """Render this shard's sequences, then write manifest.json if the whole dataset is complete.

    The manifest depends on the config alone (:func:`dataset_manifest`) and is
    written atomically by whichever shard finds every sequence complete after its
    own work: shards may finish in any order, the last one writes it (two that finish
    together write the same bytes), and none can drop another's entries. A
    sequence's frames depend only on (config, preset, seed, frame index), so a
    sharded render is byte-identical to an unsharded one.
    """
    config_path = Path(config_path)
    out_dir = Path(out_dir)
    cfg = load_config(config_path)
    index, count = (0, 1) if shard is None else _check_shard(shard)
    _check_presets(cfg, config_path)
    if out_dir.exists() and not out_dir.is_dir():
        raise SequenceError(f"output path {out_dir} exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = dataset_manifest(cfg, config_path)
    mine = [seq for k, seq in enumerate(manifest["sequences"]) if k % count == index]
    for seq in mine:
        render_sequence(
            out_dir / seq["dir"],
            seq["preset"],
            seq["seed"],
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
            exposure_ev=cfg["exposure_ev"],
        )
    incomplete = [seq["dir"] for seq in manifest["sequences"] if _missing_frames(out_dir / seq["dir"], seq["frames"])]
    if not incomplete:
        write_json(out_dir / "manifest.json", manifest)
    return ShardResult(manifest, [seq["dir"] for seq in mine], not incomplete, incomplete)


def dataset_command(config_path: str, out_dir: str, shard_option: str | None, progress: bool = True) -> int:
    """``fdn synth dataset``: render (this shard of) a dataset and say what was done; returns the exit status."""
    shard = resolve_shard(shard_option)
    result = render_dataset_shard(config_path, out_dir, progress=progress, shard=None if shard is None else shard[0])
    if shard is not None:
        (index, count), source = shard
        print(f"shard {index}/{count} (from {source}): {len(result.rendered)} sequences: "
              f"{', '.join(result.rendered) or 'none'}")
    if result.manifest_written:
        counts = ", ".join(f"{k}: {len(v)}" for k, v in result.manifest["splits"].items())
        print(f"{Path(out_dir) / 'manifest.json'}: {counts} sequences")
    else:
        print(f"{out_dir}: {len(result.incomplete)} sequences of other shards not complete yet; "
              "the shard that completes the dataset writes manifest.json")
    return 0


def verify_command(out_dir: str, config_path: str | None = None) -> int:
    """``fdn synth verify``: print every problem and a summary; 0 when complete, 1 when something is missing."""
    try:
        report = verify_dataset(out_dir, config_path)
    except OSError as e:  # an unreadable file: name it, one line
        raise UserError(f"{e.filename or out_dir}: cannot read ({e.strerror or e})") from None
    for line in report.problems:
        print(f"{out_dir}: {line}")
    state = "complete" if report.complete else f"INCOMPLETE ({report.missing_frames} frames missing)"
    print(f"{out_dir}: {report.sequences} sequences, {report.frames} frames: {state}")
    return 0 if report.complete else 1


# ----------------------------------------------------------------------------- shards


SHARD_ENV = "FDN_SHARD"


def _check_shard(shard: tuple[int, int], where: str = "shard") -> tuple[int, int]:
    index, count = shard
    if count < 1 or not 0 <= index < count:
        raise UserError(f"{where}: need 0 <= I < N in I/N, got {index}/{count}")
    return int(index), int(count)


def parse_shard(text: str, where: str = "--shard") -> tuple[int, int]:
    """'I/N' -> (I, N), 0 <= I < N (shards are numbered from 0)."""
    parts = str(text).strip().split("/")
    try:
        if len(parts) != 2:
            raise ValueError
        index, count = int(parts[0]), int(parts[1])
    except ValueError:
        raise UserError(f"{where} {text!r}: expected I/N with integers, shards numbered 0..N-1, e.g. 0/4") from None
    return _check_shard((index, count), f"{where} {text!r}")


def resolve_shard(option: str | None, environ: Mapping[str, str] | None = None) -> tuple[tuple[int, int], str] | None:
    """The shard of this process and where it came from, or None (render everything).

    In order: the ``--shard I/N`` option; the environment variable ``FDN_SHARD=I/N``;
    a Slurm job array (index = (SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN) /
    SLURM_ARRAY_TASK_STEP, count = SLURM_ARRAY_TASK_COUNT). ``--shard 0/1`` renders
    everything whatever the environment says.
    """
    env = os.environ if environ is None else environ
    if option is not None:
        return parse_shard(option, "--shard"), "--shard"
    if env.get(SHARD_ENV, "").strip():
        return parse_shard(env[SHARD_ENV], SHARD_ENV), SHARD_ENV
    if "SLURM_ARRAY_TASK_ID" in env and "SLURM_ARRAY_TASK_COUNT" in env:
        where = "Slurm job array (SLURM_ARRAY_TASK_ID, _MIN, _STEP, _COUNT)"
        try:
            task, count = int(env["SLURM_ARRAY_TASK_ID"]), int(env["SLURM_ARRAY_TASK_COUNT"])
            first, step = int(env.get("SLURM_ARRAY_TASK_MIN", "0")), int(env.get("SLURM_ARRAY_TASK_STEP", "1"))
        except ValueError:
            raise UserError(f"{where}: not integers") from None
        if step < 1 or (task - first) % step:
            raise UserError(f"{where}: task {task} is not on the array's grid (min {first}, step {step})")
        return _check_shard(((task - first) // step, count), where), "SLURM_ARRAY_TASK_ID"
    return None


# ----------------------------------------------------------------------------- verification


_SEQUENCE_FILES = ("meta.json", "calibration.json", "poses.json", "scene.ply")


def _missing_frames(seq_dir: Path, frames: int) -> list[int]:
    """Frames 0..frames-1 of a sequence folder that are not complete (all of them without meta.json)."""
    if not all((seq_dir / name).is_file() for name in _SEQUENCE_FILES):
        return list(range(frames))
    return [i for i in range(frames) if not frame_complete(seq_dir, i)]


def _ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2, 5, 7-8'."""
    out, k = [], 0
    while k < len(indices):
        j = k
        while j + 1 < len(indices) and indices[j + 1] == indices[j] + 1:
            j += 1
        out.append(str(indices[k]) if j == k else f"{indices[k]}-{indices[j]}")
        k = j + 1
    return ", ".join(out)


@dataclasses.dataclass
class VerifyReport:
    """:func:`verify_dataset`'s findings. ``problems`` is empty when the dataset is complete."""

    sequences: int
    frames: int
    missing_frames: int
    problems: list[str]

    @property
    def complete(self) -> bool:
        return not self.problems


def verify_dataset(out_dir: str | os.PathLike, config_path: str | os.PathLike | None = None) -> VerifyReport:
    """Check that every frame of every sequence of a dataset folder is complete, and that its manifest is there.

    The expected sequences come from ``config_path`` when given (a render still in
    progress has no manifest yet), else from ``out_dir/manifest.json``. A frame is
    complete as :func:`synth.sequence.frame_complete` defines it (marker and every
    file with its recorded byte size).
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise UserError(f"dataset folder {out_dir} does not exist")
    manifest_path = out_dir / "manifest.json"
    problems: list[str] = []
    if config_path is not None:
        cfg = load_config(config_path)
        expected = dataset_manifest(cfg, config_path)
        sequences = expected["sequences"]
        if not manifest_path.is_file():
            problems.append(f"{manifest_path}: missing (written once every sequence is complete)")
        else:
            on_disk = _read_manifest(manifest_path)
            if on_disk.get("splits") != expected["splits"]:
                problems.append(f"{manifest_path}: its splits differ from config {config_path}")
    else:
        if not manifest_path.is_file():
            raise UserError(f"{manifest_path}: no manifest (the render is not finished?); "
                            "pass --config FILE to check against the dataset config")
        sequences = _read_manifest(manifest_path).get("sequences")
        if not isinstance(sequences, list) or not all(isinstance(s, dict) and "dir" in s and "frames" in s
                                                      for s in sequences):
            raise UserError(f"{manifest_path}: field 'sequences' must be a list of {{dir, frames, ...}}")
    missing_total = 0
    for seq in sequences:
        seq_dir, frames = out_dir / seq["dir"], int(seq["frames"])
        missing = _missing_frames(seq_dir, frames)
        missing_total += len(missing)
        absent = [n for n in _SEQUENCE_FILES if not (seq_dir / n).is_file()]
        if not seq_dir.is_dir():
            problems.append(f"{seq['dir']}: missing (0 of {frames} frames)")
        elif "meta.json" in absent:
            problems.append(f"{seq['dir']}: not started (no meta.json)")
        elif absent:
            problems.append(f"{seq['dir']}: incomplete ({', '.join(absent)} missing)")
        elif missing:
            problems.append(f"{seq['dir']}: {len(missing)} of {frames} frames incomplete or missing: {_ranges(missing)}")
    total = sum(int(s["frames"]) for s in sequences)
    return VerifyReport(len(sequences), total, missing_total, problems)


def _read_manifest(path: Path) -> dict[str, Any]:
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: unreadable manifest ({e})") from None
    if not isinstance(manifest, dict):
        raise UserError(f"{path}: not a manifest (expected a JSON object)")
    return manifest
