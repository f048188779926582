"""Checkpoints, network building and device choice, shared by train, evaluate and predict.

A checkpoint is a dict of tensors and plain types (dict, list, str, int, float,
bool, None) only, written atomically (fdn.atomic.torch_save) and read with
``torch.load(..., weights_only=True)``: unpickling a checkpoint can never run
code. Everything else is refused with a one-line error naming the file. RNG
states are stored in that form too (numpy's as a dict of a tensor and ints,
python's as lists), see :func:`rng_state`.

Keys: ``version``, ``config`` (fdn.config.config_to_dict), ``distance_net``,
optional ``pose_net``; a training checkpoint adds ``optimizer``, ``scheduler``,
``epoch``, ``step``, ``step_in_epoch``, ``elapsed_s``, ``rng``, ``history_tail``.
"""

from __future__ import annotations

import os
import pickle
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fdn.atomic import torch_save
from fdn.config import Config, ConfigError, config_from_dict, config_to_dict
from fdn.errors import UserError
from fdn.nn import DistanceNet, PoseNet

__all__ = [
    "CHECKPOINT_VERSION",
    "ARCHITECTURE_KEYS",
    "resolve_device",
    "build_networks",
    "save_checkpoint",
    "save_model_checkpoint",
    "load_checkpoint",
    "checkpoint_config",
    "load_distance_net",
    "architecture_changes",
    "rng_state",
    "set_rng_state",
    "check_output_dir",
    "PUBLISHED",
    "publish_distance_net",
    "resolve_checkpoint",
]

#: The published model (benchmarks/gate.py): the Abs Rel benchmark's DistanceNet, half precision,
#: weights only; ``--checkpoint published`` names it wherever a checkpoint is read.
PUBLISHED = Path(__file__).resolve().parent / "resources" / "weights" / "synthetic_cpu.pt"

CHECKPOINT_VERSION = 2  # 2: tensors and plain types only (weights_only); 1 stored numpy/python RNG objects

# Options that change the networks' parameters (or what their outputs mean): a checkpoint
# trained with one value cannot be resumed with another.
ARCHITECTURE_KEYS: tuple[str, ...] = (
    "model.num_layers", "model.norm", "model.deformable", "model.upsample", "model.output", "model.output_mapping",
    "model.min_distance", "model.max_distance", "loss.num_scales",
)  # fmt: skip


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu; otherwise torch.device(name)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"train.device = {name!r} but CUDA is not available")
    return device


def build_networks(cfg: Config) -> tuple[DistanceNet, PoseNet]:
    """The distance and pose networks of a configuration (untrained)."""
    m = cfg.model
    distance_net = DistanceNet(
        num_layers=m.num_layers, norm=m.norm, deformable=m.deformable, upsample=m.upsample,
        output=m.output, min_value=m.min_distance, max_value=m.max_distance,
        scales=tuple(range(cfg.loss.num_scales)),
        init_value=m.init_distance if m.init_distance > 0 else None,
        mapping=None if m.output_mapping == "auto" else m.output_mapping,
    )  # fmt: skip
    pose_net = PoseNet(num_layers=m.num_layers, norm=m.norm, deformable=m.deformable)
    return distance_net, pose_net


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Write a checkpoint atomically (temp file in the same folder, then os.replace).

    A full disk is fdn.atomic.DiskFullError (one line naming the file; the old checkpoint intact).
    """
    torch_save(state, path)


def save_model_checkpoint(
    path: str | os.PathLike[str], cfg: Config, distance_net: torch.nn.Module, pose_net: torch.nn.Module | None = None
) -> None:
    """A weights-only checkpoint (no optimiser state) that eval/predict read like a training one."""
    state: dict[str, Any] = {"version": CHECKPOINT_VERSION, "config": config_to_dict(cfg),
                             "distance_net": distance_net.state_dict(), "step": 0, "epoch": 0,
                             "network_size": [cfg.data.width, cfg.data.height]}  # fmt: skip
    if pose_net is not None:
        state["pose_net"] = pose_net.state_dict()
    save_checkpoint(state, path)


def publish_distance_net(source: str | os.PathLike[str], out: str | os.PathLike[str], provenance: dict[str, Any]) -> None:
    """Write ``source``'s DistanceNet as a published model: weights only, floating tensors in float16.

    Loading casts them back to the network's float32 (``load_state_dict`` copies into the
    parameters), so eval and predict read it like any checkpoint. ``provenance`` (plain
    types: the benchmark record, its commit, steps) is stored under "published".
    """
    state = load_checkpoint(source)
    weights = {k: (v.half() if v.is_floating_point() else v) for k, v in state["distance_net"].items()}
    save_checkpoint({"version": CHECKPOINT_VERSION, "config": state["config"], "distance_net": weights,
                     "step": state.get("step", 0), "epoch": state.get("epoch", 0),
                     "network_size": state.get("network_size"), "published": dict(provenance)}, out)  # fmt: skip


def resolve_checkpoint(path: str | os.PathLike[str]) -> Path:
    """``published`` (when no such file exists) -> :data:`PUBLISHED`; any other path unchanged."""
    if str(path) == "published" and not Path(path).exists():
        return PUBLISHED
    return Path(path)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _unpickling_detail(exc: BaseException) -> str:
    """The specific line of torch's weights_only error (it opens with a generic paragraph)."""
    lines = [ln.strip() for ln in str(exc).splitlines()[1:] if ln.strip()]
    lines = [ln for ln in lines if not ln.startswith(("Please file an issue", "Check the documentation"))]
    return lines[0] if lines else _first_line(exc)


def load_checkpoint(path: str | os.PathLike[str], map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint (tensors and plain types only); a one-line UserError naming the file otherwise.

    ``published`` reads the published model (:func:`resolve_checkpoint`).
    """
    path = resolve_checkpoint(path)
    if not path.is_file():
        raise UserError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        detail = _unpickling_detail(exc)
        if "GLOBAL" in detail:
            # weights_only refuses every global that is not a tensor or a plain type, before calling it
            raise UserError(f"checkpoint {path}: refused: it holds objects other than tensors and plain types "
                            f"({detail}); fdn never unpickles code") from exc  # fmt: skip
        raise UserError(f"checkpoint {path}: cannot be read (not a torch checkpoint: {detail})") from exc
    except Exception as exc:  # noqa: BLE001 - any other read failure is a bad file
        raise UserError(f"checkpoint {path}: cannot be read ({_first_line(exc)})") from exc
    if not isinstance(state, dict):
        raise UserError(f"checkpoint {path}: not an fdn checkpoint (a {type(state).__name__}, not a dict)")
    for key in ("config", "distance_net"):
        if key not in state:
            raise UserError(f"checkpoint {path}: not an fdn checkpoint (no '{key}')")
    if not isinstance(state["config"], dict):
        raise UserError(f"checkpoint {path}: 'config' is not a table (a {type(state['config']).__name__})")
    if not isinstance(state["distance_net"], dict):
        raise UserError(f"checkpoint {path}: 'distance_net' is not a state dict")
    return state


def checkpoint_config(state: dict[str, Any], path: str | os.PathLike[str]) -> Config:
    """The configuration stored in a checkpoint (errors name the file and the key)."""
    return config_from_dict(state["config"], origin=f"checkpoint {path}: config")


def load_distance_net(
    path: str | os.PathLike[str], device: torch.device | str = "cpu"
) -> tuple[DistanceNet, Config, dict[str, Any]]:
    """DistanceNet (eval mode, on ``device``) and the configuration of a checkpoint."""
    state = load_checkpoint(path, map_location="cpu")
    cfg = checkpoint_config(state, path)
    distance_net, _ = build_networks(cfg)
    try:
        distance_net.load_state_dict(state["distance_net"])
    except RuntimeError as exc:
        raise UserError(f"checkpoint {path}: 'distance_net' does not fit its own config ({_first_line(exc)})") from exc
    return distance_net.to(device).eval(), cfg, state


def _get(cfg: Config, dotted: str) -> Any:
    section, key = dotted.split(".")
    return getattr(getattr(cfg, section), key)


def architecture_changes(saved: Config, new: Config) -> list[str]:
    """``section.key (saved -> new)`` for every ARCHITECTURE_KEYS option that differs."""
    return [f"{k} ({_get(saved, k)!r} -> {_get(new, k)!r})" for k in ARCHITECTURE_KEYS if _get(saved, k) != _get(new, k)]


# ----------------------------------------------------------------------------- RNG states


def rng_state() -> dict[str, Any]:
    """torch, numpy, python (and CUDA) RNG states as tensors and plain types (weights_only-safe)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        # numpy MT19937: 624 uint32 words, kept exactly in int64
        "numpy": {"bit_generator": str(name), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": [int(version), [int(x) for x in internal], gauss],
    }  # fmt: skip
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["bit_generator"], keys, int(n["pos"]), int(n["has_gauss"]), float(n["cached_gaussian"])))
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(x) for x in internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ----------------------------------------------------------------------------- output folders


def check_output_dir(path: str | os.PathLike[str], option: str = "--out") -> Path:
    """Fail before any work when ``path`` cannot be an output folder (a file, or not writable).

    Creates the folder (and parents) when it can; a one-line UserError naming the option otherwise.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{option} {path}: exists and is not a folder")
    probe = path
    while not probe.exists():  # the deepest existing ancestor decides whether we can create it
        probe = probe.parent
    if not probe.is_dir():
        raise UserError(f"{option} {path}: {probe} is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{option} {path}: cannot create the folder ({exc.strerror or exc})") from exc
    if not os.access(path, os.W_OK | os.X_OK):
        raise UserError(f"{option} {path}: the folder is not writable")
    return path
