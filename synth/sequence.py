"""Render one sequence folder in the WoodScape schema (atomic, resumable).

Layout (docs/ARCHITECTURE.md, "Data on disk")::

    calibration.json          WoodScape intrinsic + extrinsic + name, for the rendered size
    rgb/000000.png            8-bit RGB
    distance/000000.npy       float32 metres, 0 = no surface
    dynamic/000000.png        uint8, 255 where a moving object is seen
    vehicle_data/000000.json  {"timestamp": us, "ego_speed": km/h, "yaw_rate": deg/s}
    poses.json                [{"frame", "timestamp", "T_world_camera", "T_world_vehicle"}, ...]
    scene.ply                 static geometry, world frame, metres (binary PLY, double xyz)
    meta.json                 preset, seed, options, software versions
    .complete/000000.json     per-frame completion marker: byte size and SHA-256 hash of each of its files
    .complete/scene.json      the same for scene.ply

Every file is written atomically (temp + os.replace). A frame is complete when
its marker exists and every file it lists exists with the recorded size and
content hash (so a file corrupted in place, even at the same size, or a
truncated scene.ply is rendered again); a re-run skips complete frames and
re-renders the others. A render holds an exclusive lock on the folder (flock
on the directory; a second render into it fails at once) and starts by deleting
the temp files a killed run left (``.<name>.<random>.tmp``), so it resumes
whatever moment the previous run was killed at. A re-run with
different options (anything in meta.json "options"; ``frames`` is not one)
raises :class:`SequenceError`; a larger ``frames`` extends the sequence (the
world is built with the duration recorded in meta.json, so it is the same
world), a smaller one leaves the extra frames in place.

Frame i is rendered at t_i = timestamp_i / 1e6 s with timestamp_i =
round((start_time + i / fps) * 1e6) us, so the pose, the vehicle data and the
picture refer to exactly the recorded timestamp. fps lies in [0.1, 1000] (the
frame intervals fdn.sources.woodscape accepts), start_time in [0, 600) s and
start_time + frames / fps <= 600 s (the longest world synth.scene builds).
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import math
import os
import platform
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from fdn.atomic import file_sha256, remove_stale_temps
from fdn.errors import UserError
from fdn.geometry.camera import CalibrationError
from fdn.memory import check_memory
from fdn.paths import default_calibration
from fdn.schema import ConfigError
from fdn.sources.calibration import load_camera
from fdn.sources.base import MIN_IMAGE_SIDE
from fdn.sources.woodscape import MAX_FRAME_INTERVAL_US, MIN_FRAME_INTERVAL_US
from synth import scene
from synth.io import write_json, write_npy, write_ply, write_png
from synth.render import (DEFAULT_ALBEDO_SAMPLES, DEFAULT_SPP, Renderer, check_exposure_ev, frame_memory_bytes,
                          select_variant, subpixel_offsets)

__all__ = [
    "SequenceError",
    "check_timing",
    "check_render_resources",
    "check_seed",
    "MAX_SEED",
    "render_sequence",
    "default_calibration_path",
    "parse_size",
    "frame_timestamps_us",
    "frame_complete",
    "sequence_poses",
    "SEQUENCE_FORMAT_VERSION",
]

SEQUENCE_FORMAT_VERSION = 1
_MARKERS = ".complete"
_SCENE_MARKER = "scene.json"
_SUBDIRS = ("rgb", "distance", "dynamic", "vehicle_data", _MARKERS)
#: Frame rates whose intervals the readers accept (fdn.sources.woodscape: 1 ms to 10 s).
MIN_FPS = 1e6 / MAX_FRAME_INTERVAL_US
MAX_FPS = 1e6 / MIN_FRAME_INTERVAL_US
#: synth.scene.build_world covers at most 600 s of trajectory.
MAX_WORLD_DURATION_S = 600.0
# Seeds reach the sampler and the sub-pixel jitter as 32-bit words (synth.render._seed32):
# a larger one would alias a smaller (2**32 renders seed 0's frames), so it is refused.
MAX_SEED = 2**32 - 1


class SequenceError(UserError):
    """Bad options for a sequence or an output folder that cannot be used (message names it)."""


def default_calibration_path() -> Path:
    """The default camera: the real WoodScape front calibration (fdn.paths.default_calibration)."""
    return default_calibration()


def parse_size(text: str | tuple[int, int] | list[int]) -> tuple[int, int]:
    """'640x483' or (640, 483) -> (width, height), both positive integers."""
    if isinstance(text, (tuple, list)):
        if len(text) != 2:
            raise SequenceError(f"size must be (width, height), got {text!r}")
        w, h = text
    else:
        parts = str(text).lower().split("x")
        if len(parts) != 2:
            raise SequenceError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 640x483")
        try:
            w, h = int(parts[0]), int(parts[1])
        except ValueError:
            raise SequenceError(f"size {text!r}: expected WIDTHxHEIGHT with integers, e.g. 640x483") from None
    if not (isinstance(w, (int, np.integer)) and isinstance(h, (int, np.integer))) or w < 1 or h < 1:
        raise SequenceError(f"size {text!r}: width and height must be positive integers")
    if w < MIN_IMAGE_SIDE or h < MIN_IMAGE_SIDE:  # what training would refuse (fdn.data.preprocessing)
        raise SequenceError(f"size {text!r}: at least {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE} px (fdn.sources.base."
                            "MIN_IMAGE_SIDE: the smallest image training and evaluation accept)")  # fmt: skip
    return int(w), int(h)


def frame_timestamps_us(frames: int, fps: float, start_time: float = 0.0) -> np.ndarray:
    """Timestamps [frames] int64 microseconds: round((start_time + i / fps) * 1e6)."""
    return np.round((float(start_time) + np.arange(frames) / float(fps)) * 1e6).astype(np.int64)


def sequence_poses(
    world: Any, T_vehicle_camera: np.ndarray, frames: int, fps: float, start_time: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What poses.json and vehicle_data hold, for frames 0..frames-1.

    Returns timestamps [N] int64 us, T_world_vehicle [N, 4, 4], T_world_camera
    [N, 4, 4] (= T_world_vehicle @ T_vehicle_camera), ego speed [N] m/s (of the
    vehicle origin, the rear axle), yaw rate [N] deg/s, all at t = timestamp / 1e6.
    """
    timestamps = frame_timestamps_us(frames, fps, start_time)
    times = timestamps / 1e6
    T_wv = np.asarray(world.ego.T_world_vehicle(times), dtype=np.float64).reshape(frames, 4, 4)
    T_wc = T_wv @ np.asarray(T_vehicle_camera, dtype=np.float64)
    speeds = np.atleast_1d(np.asarray(world.ego.speed_mps(times), dtype=np.float64))
    yaw_rates = np.atleast_1d(np.asarray(world.ego.yaw_rate_dps(times), dtype=np.float64))
    return timestamps, T_wv, T_wc, speeds, yaw_rates


def _read_meta(meta_path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(meta_path.read_text())
        if not isinstance(meta, dict) or not isinstance(meta["options"], dict):
            raise TypeError("'options' is not an object")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SequenceError(f"{meta_path}: unreadable meta.json in the output folder ({e}); remove it or choose another folder") from None
    return meta


def _software_versions() -> dict[str, str]:
    import drjit
    import mitsuba
    import torch

    try:
        from importlib.metadata import version

        fdn_version = version("fdn")
    except Exception:
        fdn_version = "unknown"
    return {
        "mitsuba": mitsuba.__version__,
        "drjit": drjit.__version__,
        "numpy": np.__version__,
        "torch": torch.__version__,
        "fdn": fdn_version,
        "python": platform.python_version(),
    }


def _prepare_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise SequenceError(f"output path {out_dir} exists and is not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SequenceError(f"output folder {out_dir}: cannot create it ({e.strerror})") from None
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise SequenceError(f"output folder {out_dir} is not writable")


def _frame_files(i: int) -> dict[str, str]:
    n = f"{i:06d}"
    return {
        "rgb": f"rgb/{n}.png",
        "distance": f"distance/{n}.npy",
        "dynamic": f"dynamic/{n}.png",
        "vehicle_data": f"vehicle_data/{n}.json",
    }


def _record(out_dir: Path, rels: list[str]) -> dict[str, dict[str, Any]]:
    """{rel: {"size", "sha256"}} of files just written (read back: the hash is of what is on disk)."""
    return {rel: {"size": (out_dir / rel).stat().st_size, "sha256": file_sha256(out_dir / rel)} for rel in rels}


def _marker_holds(out_dir: Path, marker: Path, expected: set[str]) -> bool:
    """Whether ``marker`` lists exactly ``expected`` and every file matches its size and hash."""
    try:
        files = json.loads(marker.read_text())["files"]
        if set(files) != expected:
            return False
        for rel, rec in files.items():
            p = out_dir / rel
            if p.stat().st_size != rec["size"] or file_sha256(p) != rec["sha256"]:
                return False  # size first: cheap rejection before reading the file
    except (OSError, ValueError, KeyError, TypeError):
        return False  # missing, unreadable, or an old size-only marker: not complete
    return True


def frame_complete(out_dir: str | os.PathLike, i: int) -> bool:
    """True when frame i's marker exists and all its files match the recorded sizes and SHA-256 hashes."""
    out_dir = Path(out_dir)
    return _marker_holds(out_dir, out_dir / _MARKERS / f"{i:06d}.json", set(_frame_files(i).values()))


class _FolderLock:
    """Exclusive flock on an output folder for the duration of one render (released by close)."""

    def __init__(self) -> None:
        self.fd: int | None = None

    def acquire(self, folder: Path) -> None:
        if self.fd is not None:
            return
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise SequenceError(f"output folder {folder} is being rendered by another process") from None
        except OSError:
            pass  # a file system without flock: render unlocked
        self.fd = fd
        # Nobody else writes here now: temp files are a killed run's leftovers.
        for sub in ("", *_SUBDIRS):
            remove_stale_temps(folder / sub)

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def check_render_resources(out_dir: Path, frames: int, size: tuple[int, int], shading: str, spp: int,
                           albedo_samples: int, max_memory_gb: float | None = None) -> None:  # fmt: skip
    """Before anything is written: one frame's memory (synth.render.frame_memory_bytes) within the limit
    (fdn.memory.check_memory: MemoryLimitError), and room on the output's file system for the distance
    maps of the frames not on disk yet (float32 .npy: 4 bytes a pixel, the rest comes on top; SequenceError)."""
    width, height = size
    detail = f"{spp} spp" if shading == "path" else f"{albedo_samples} sub-pixel rays"
    check_memory(frame_memory_bytes(width, height, shading, spp, albedo_samples),
                 f"{out_dir}: size {width}x{height} ({shading} shading, {detail})", max_memory_gb)  # fmt: skip
    distance = out_dir / "distance"
    todo = sum(1 for i in range(frames) if not (distance / f"{i:06d}.npy").exists()) if distance.is_dir() else frames
    need = todo * (4 * width * height + 128)  # + the .npy header
    probe = out_dir
    while not probe.exists() and probe != probe.parent:  # the file system the folder will be on
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return
    if need > free:
        raise SequenceError(f"{out_dir}: {todo} frames at {width}x{height} need at least {need / 1e9:.1f} GB on disk "
                            f"(their distance maps alone), {free / 1e9:.1f} GB free at {probe}; "
                            "render fewer frames, a smaller size, or into another file system")  # fmt: skip


def check_seed(seed: Any) -> int:
    """``seed`` as an int, or SequenceError: an integer with 0 <= seed <= MAX_SEED (2**32 - 1)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise SequenceError(f"seed must be an integer, got {seed!r}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise SequenceError(f"seed must be in [0, {MAX_SEED}] (a 32-bit unsigned integer), got {seed}")
    return int(seed)


def check_timing(frames: int, fps: Any, start_time: Any) -> tuple[float, float]:
    """(fps, start_time) as floats, or SequenceError naming the value: both finite, fps in
    [MIN_FPS, MAX_FPS], 0 <= start_time and start_time + frames / fps <= MAX_WORLD_DURATION_S."""
    fps = _check_float(fps, "fps", MIN_FPS, MAX_FPS)
    start_time = _check_float(start_time, "start_time", 0.0, MAX_WORLD_DURATION_S, hi_open=True)
    if start_time + frames / fps > MAX_WORLD_DURATION_S:
        raise SequenceError(
            f"start_time + frames / fps = {start_time:g} + {frames} / {fps:g} = {start_time + frames / fps:g} s: "
            f"more than the {MAX_WORLD_DURATION_S:g} s a world covers"
        )
    return fps, start_time


def _check_float(value: Any, name: str, lo: float, hi: float, hi_open: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise SequenceError(f"{name} must be a number, got {value!r}") from None
    if not (math.isfinite(x) and lo <= x and (x < hi if hi_open else x <= hi)):
        raise SequenceError(f"{name} must be a finite number in [{lo:g}, {hi:g}{')' if hi_open else ']'}, got {value!r}")
    return x


def _load_camera(calib: str | os.PathLike | None, size: tuple[int, int]):

    path = Path(calib) if calib is not None else default_calibration_path()
    camera = load_camera(path)  # any model (fdn.sources.calibration); a missing file, bad fields: one line naming it
    if not camera.has_extrinsic:
        raise CalibrationError(f"{path}: missing field 'extrinsic' (needed to place the camera on the vehicle)")
    return path, camera.resized(*size)


def _build_world(preset: Any, seed: int, duration_s: float):
    if not isinstance(preset, str):
        return preset  # a synth.world.World (tests, custom scenes)

    try:
        return scene.build_world(preset, seed, duration_s=duration_s)
    except ConfigError as e:
        raise SequenceError(f"scene preset {preset!r}: {e}") from None


#: Render options meta.json gained within format version 1, by shading: the value a folder
#: rendered before them was rendered with (so that it still resumes).
_ADDED_OPTIONS = {"path": {"exposure_ev": 0.0}, "albedo": {"exposure_ev": None}}


def render_sequence(
    out_dir: str | os.PathLike,
    preset: Any,
    seed: int,
    frames: int = 60,
    size: tuple[int, int] | str = (640, 483),
    fps: float = 30.0,
    spp: int | None = None,
    shading: str = "path",
    calib: str | os.PathLike | None = None,
    start_time: float = 0.0,
    progress: bool = True,
    max_depth: int = 3,
    denoise: bool = True,
    sensor: Any = None,
    albedo_samples: int | None = None,
    max_memory_gb: float | None = None,
    exposure_ev: float = 0.0,
) -> dict[str, Any]:
    """Render (or resume) one sequence folder; see the module docstring for the layout.

    preset: scene preset name (synth.scene.build_world(preset, seed)) or a World.
    size: (width, height) or 'WxH'; the calibration is resized exactly.
    sensor: optional synth.render.SensorEffects (noise, JPEG, vignetting; off by default).
    albedo_samples: stratified sub-pixel rays per pixel of albedo shading (a perfect
        square, default synth.render.DEFAULT_ALBEDO_SAMPLES; 1 = pixel-centre lookup).
    max_memory_gb: the memory limit of :func:`check_render_resources` (default $FDN_MAX_MEMORY_GB or
        75 % of the machine's memory, fdn.memory).
    exposure_ev: path shading: stops added to the renderer's metered exposure (synth.render).
    Returns {"out_dir", "frames", "rendered": [indices], "skipped": [indices], "seconds"}.
    """

    out_dir = Path(out_dir)
    width, height = parse_size(size)
    frames = int(frames)
    if frames < 1:
        raise SequenceError(f"frames must be >= 1, got {frames}")
    fps, start_time = check_timing(frames, fps, start_time)
    seed = check_seed(seed)
    if shading not in ("path", "albedo"):
        raise SequenceError(f"shading must be 'path' or 'albedo', got {shading!r}")
    spp_resolved = int(DEFAULT_SPP if spp is None else spp)
    if spp_resolved < 1:
        raise SequenceError(f"spp must be >= 1, got {spp}")
    albedo_samples_resolved = int(DEFAULT_ALBEDO_SAMPLES if albedo_samples is None else albedo_samples)
    try:
        subpixel_offsets(albedo_samples_resolved)
        exposure_ev = check_exposure_ev(exposure_ev, shading)
    except ValueError as e:
        raise SequenceError(str(e)) from None
    # before the calibration, the world or meta.json: a size the machine cannot render is refused first
    check_render_resources(out_dir, frames, (width, height), shading, spp_resolved, albedo_samples_resolved,
                           max_memory_gb)  # fmt: skip
    calib_path, camera = _load_camera(calib, (width, height))
    if out_dir.exists() and not out_dir.is_dir():
        raise SequenceError(f"output path {out_dir} exists and is not a folder")
    lock = _FolderLock()
    try:
        if out_dir.is_dir():
            lock.acquire(out_dir)  # before meta.json is read: a killed run may have left its temp file
        return _render_locked(
            out_dir, lock, preset, seed, frames, (width, height), fps, spp_resolved, shading, calib_path, camera,
            start_time, progress, max_depth, denoise, sensor, albedo_samples_resolved, exposure_ev,
        )  # fmt: skip
    finally:
        lock.close()


def _render_locked(
    out_dir: Path, lock: _FolderLock, preset: Any, seed: int, frames: int, size: tuple[int, int], fps: float,
    spp_resolved: int, shading: str, calib_path: Path, camera: Any, start_time: float, progress: bool,
    max_depth: int, denoise: bool, sensor: Any, albedo_samples_resolved: int, exposure_ev: float,
) -> dict[str, Any]:  # fmt: skip
    """render_sequence after its arguments are checked; takes the folder lock once the folder exists."""

    width, height = size
    # The world's layout may depend on its duration: keep the builder's default (10 s)
    # unless the sequence is longer, and on resume the duration the folder was
    # rendered with, so that a re-run (more or fewer frames) sees the same world.
    meta_path = out_dir / "meta.json"
    old_meta = _read_meta(meta_path) if meta_path.is_file() else None
    duration_s = max(10.0, float(start_time) + frames / float(fps))
    if old_meta is not None:
        old_duration = float(old_meta.get("world_duration_s", duration_s))
        if duration_s > old_duration + 1e-9:
            raise SequenceError(
                f"{meta_path}: {frames} frames need a {duration_s:.2f} s world but the folder was rendered "
                f"with a {old_duration:.2f} s one; render into another folder"
            )
        duration_s = old_duration
    world = _build_world(preset, seed, duration_s)  # a bad preset fails before anything is written
    _prepare_out_dir(out_dir)
    lock.acquire(out_dir)

    preset_name = preset if isinstance(preset, str) else getattr(preset, "preset", "custom")
    seed_value = int(seed) if isinstance(preset, str) else int(getattr(preset, "seed", seed))
    calibration = camera.to_woodscape()
    options = {
        "preset": preset_name,
        "seed": seed_value,
        "size": [width, height],
        "fps": float(fps),
        "spp": spp_resolved if shading == "path" else None,
        "albedo_samples": albedo_samples_resolved if shading == "albedo" else None,
        "shading": shading,
        "start_time": float(start_time),
        "max_depth": int(max_depth) if shading == "path" else None,
        "denoise": bool(denoise) if shading == "path" else None,
        "exposure_ev": exposure_ev if shading == "path" else None,
        "calibration": calibration,
        "sensor": None if sensor is None or not sensor.active() else dataclasses.asdict(sensor),
        "format_version": SEQUENCE_FORMAT_VERSION,
    }
    if old_meta is not None:
        old_options = old_meta["options"]
        # frames beyond this run's count that the folder already holds stay listed
        frames_total = max(frames, int(old_meta.get("frames", frames)))
        # compare through JSON so tuples / lists and int / float spellings agree
        new_options = json.loads(json.dumps(options))
        # an option added after a folder was rendered reads as the value it was rendered with
        old_options = {**_ADDED_OPTIONS.get(old_options.get("shading"), {}), **old_options}
        diff = sorted(k for k in set(old_options) | set(new_options) if old_options.get(k) != new_options.get(k))
        if diff:
            raise SequenceError(
                f"{meta_path}: the folder holds a sequence rendered with different options ({', '.join(diff)}); "
                "use another output folder or the same options"
            )
    elif any(out_dir.iterdir()):
        raise SequenceError(f"output folder {out_dir} is not empty and holds no sequence (no meta.json)")
    else:
        frames_total = frames

    mi = select_variant()
    timestamps, T_wv, T_wc, speeds, yaw_rates = sequence_poses(world, camera.T_vehicle_camera, frames_total, fps, start_time)
    times = timestamps / 1e6

    meta = {
        "preset": preset_name,
        "seed": seed_value,
        "frames": frames_total,
        "world_duration_s": duration_s,
        "options": options,
        "calibration_source": str(calib_path),
        "software": {**_software_versions(), "mitsuba_variant": mi.variant()},
        "world_stats": getattr(world, "stats", {}),
        "created_unix": time.time() if old_meta is None else old_meta.get("created_unix"),
    }
    write_json(meta_path, meta)
    write_json(out_dir / "calibration.json", calibration)
    write_json(
        out_dir / "poses.json",
        [
            {
                "frame": i,
                "timestamp": int(timestamps[i]),
                "T_world_camera": T_wc[i].tolist(),
                "T_world_vehicle": T_wv[i].tolist(),
            }
            for i in range(frames_total)
        ],
    )
    scene_marker = out_dir / _MARKERS / _SCENE_MARKER
    if not _marker_holds(out_dir, scene_marker, {"scene.ply"}):  # missing, truncated or corrupted
        if scene_marker.exists():
            scene_marker.unlink()
        _write_scene_ply(out_dir / "scene.ply", world)
        write_json(scene_marker, {"files": _record(out_dir, ["scene.ply"])}, indent=None)

    todo = [i for i in range(frames) if not frame_complete(out_dir, i)]
    skipped = [i for i in range(frames) if i not in set(todo)]
    t0 = time.perf_counter()
    if todo:
        renderer = Renderer(
            world, camera, shading=shading, spp=spp_resolved, seed=seed_value, max_depth=max_depth, denoise=denoise, sensor=sensor,
            albedo_samples=albedo_samples_resolved, exposure_ev=exposure_ev,
        )
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), unit="frame", desc=f"render {out_dir.name}", dynamic_ncols=True)
        try:
            for i in todo:
                _render_frame(out_dir, renderer, i, float(times[i]), int(timestamps[i]), speeds[i], yaw_rates[i])
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
    return {"out_dir": str(out_dir), "frames": frames, "rendered": todo, "skipped": skipped, "seconds": time.perf_counter() - t0}


def _write_scene_ply(path: Path, world: Any) -> None:
    vertices, faces, uvs, offset = [], [], [], 0
    for s in world.static:
        vertices.append(s.vertices)
        faces.append(s.faces + offset)
        uvs.append(s.uv)
        offset += len(s.vertices)
    if vertices:
        write_ply(path, np.concatenate(vertices), np.concatenate(faces), np.concatenate(uvs))
    else:
        write_ply(path, np.zeros((0, 3)), np.zeros((0, 3), np.int64))


def _render_frame(out_dir: Path, renderer: Any, i: int, time_s: float, timestamp_us: int, speed_mps: float, yaw_rate_dps: float) -> None:
    # stale marker first: a crash below leaves the frame incomplete, never half-marked
    marker = out_dir / _MARKERS / f"{i:06d}.json"
    if marker.exists():
        marker.unlink()
    f = renderer.frame(time_s, i)
    files = _frame_files(i)
    write_png(out_dir / files["rgb"], f["rgb8"])
    write_npy(out_dir / files["distance"], f["distance"].astype(np.float32))
    write_png(out_dir / files["dynamic"], np.where(f["dynamic"], 255, 0).astype(np.uint8))
    write_json(
        out_dir / files["vehicle_data"],
        {"timestamp": int(timestamp_us), "ego_speed": float(speed_mps) * 3.6, "yaw_rate": float(yaw_rate_dps)},
    )
    write_json(marker, {"frame": i, "files": _record(out_dir, list(files.values()))}, indent=None)
