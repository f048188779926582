"""Rendered datasets in the WoodScape *release* layout (pairs, one calibration per image).

``fdn synth dataset --config FILE --out DIR --layout woodscape-release
[--cameras FV,MVL,MVR,RV] [--camera-calib MVL=FILE ...]`` renders the scenes of a
dataset config (synth/configs/*.toml) once per camera with
:func:`synth.sequence.render_sequence`, then writes every consecutive pair of
frames (i-1, i) of every camera as one release sample, exactly as the public
release lays it out (fdn/sources/woodscape_release.py has the layout)::

    DIR/rgb_images/{frame}_{cam}.png, DIR/previous_images/{frame}_{cam}_prev.png
    DIR/vehicle_data/rgb_images/{frame}_{cam}.json, DIR/vehicle_data/previous_images/{frame}_{cam}.json
    DIR/calibration_data/calibration/{frame}_{cam}.json
    DIR/train.txt, val.txt, test.txt        OmniDet-style split files (00019_FV.png per line)

Like the release, frame numbers are unique across cameras, in no temporal order
and with gaps (a seeded shuffle of all samples, numbered with gaps of 1-3), so a
reader that takes neighbouring numbers as neighbouring frames fails the tests.
What the real release lacks and the tests need is kept under ``DIR/synthetic/``:
the rendered sequence folders (``sequences/<split>/<preset>_<seed>_<cam>``, each
resumable), the exact distance of both images of each pair
(``ground_truth/distance/{rgb_images,previous_images}/{id}.npy``), both camera
poses (``ground_truth/poses/{id}.json``) and ``manifest.json``.

Cameras: FV is the dataset config's calibration (default: the real WoodScape
front camera shipped in fdn/resources). Only that one ships with the project;
the other rig cameras are the real ones when given (``--camera-calib MVL=FILE``),
else :func:`synthetic_rig` makes stand-ins: the front intrinsics with the polynomial
scaled by 8-20% and the principal point moved by 15-25 px (so that mixing calibrations up is
visible), mounted on the mirrors looking left / right and at the rear looking back.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from fdn.atomic import atomic_write_bytes
from fdn.geometry.camera import FisheyeCamera
from fdn.paths import default_calibration
from fdn.schema import ConfigError
from fdn.sources.woodscape_release import CAMERAS, ReleaseSample, sample_paths, write_split_file
from synth import scene as scene_module
from synth.dataset import load_config
from synth.io import write_json, write_npy
from synth.sequence import SequenceError, render_sequence

__all__ = ["LAYOUTS", "synthetic_rig", "render_release_dataset", "main_release"]

LAYOUTS = ("sequences", "woodscape-release")

# Stand-in rig (yaw about the vehicle z axis relative to the front camera, mount point in
# the vehicle frame, ISO 8855, metres; k scale and principal-point shift in pixels at 1280x966).
_RIG = {
    "MVL": dict(yaw_deg=90.0, translation=(2.10, 1.00, 1.00), k_scale=1.12, offset=(24.0, -16.0)),
    "MVR": dict(yaw_deg=-90.0, translation=(2.10, -1.00, 1.00), k_scale=1.20, offset=(-20.0, 12.0)),
    "RV": dict(yaw_deg=180.0, translation=(-1.05, 0.00, 0.90), k_scale=1.08, offset=(16.0, 20.0)),
}


def synthetic_rig(front: FisheyeCamera, names: Sequence[str] = CAMERAS) -> dict[str, FisheyeCamera]:
    """Stand-in calibrations for the four WoodScape cameras, derived from the front one.

    FV is ``front`` unchanged. MVL / MVR / RV: the front camera's orientation yawed by
    +90 / -90 / 180 degrees about the vehicle's vertical axis (so each keeps the front
    camera's downward pitch), mounted on the mirrors or the rear; k1..k4 scaled by 8-20%
    and the principal point shifted by 15-25 pixels (at 1280x966). They are not WoodScape's
    calibrations: they give rendered data with four distinct cameras.
    """
    if not front.has_extrinsic:
        raise SequenceError(f"{front.source}: the front calibration needs an extrinsic to derive a rig")
    T_front = front.T_vehicle_camera
    rig: dict[str, FisheyeCamera] = {}
    for name in names:
        if name == "FV":
            rig[name] = front
            continue
        spec = _RIG[name]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", spec["yaw_deg"], degrees=True).as_matrix() @ T_front[:3, :3]
        T[:3, 3] = spec["translation"]
        sx = front.width / 1280.0
        cam = FisheyeCamera(
            front.width, front.height, [spec["k_scale"] * k for k in front.k],
            cx_offset=front.cx_offset + spec["offset"][0] * sx, cy_offset=front.cy_offset + spec["offset"][1] * sx,
            aspect_ratio=front.aspect_ratio, name=name,
            quaternion=list(Rotation.from_matrix(T[:3, :3]).as_quat()), translation=list(T[:3, 3]),
        )  # fmt: skip
        rig[name] = cam
    return rig


def _parse_cameras(cameras: Sequence[str] | str) -> list[str]:
    if isinstance(cameras, str):
        cameras = [c.strip() for c in cameras.split(",") if c.strip()]
    out = []
    for c in cameras:
        if c not in CAMERAS:
            raise SequenceError(f"--cameras: unknown camera {c!r} (cameras: {', '.join(CAMERAS)})")
        if c in out:
            raise SequenceError(f"--cameras: camera {c} given twice")
        out.append(c)
    if not out:
        raise SequenceError("--cameras: no camera given")
    return out


def _copy(src: Path, dst: Path) -> None:
    atomic_write_bytes(dst, src.read_bytes())


def render_release_dataset(
    config_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    cameras: Sequence[str] | str = ("FV",),
    camera_calibrations: Mapping[str, str | os.PathLike] | None = None,
    progress: bool = True,
    numbering_seed: int = 0,
    albedo_samples: int | None = None,
) -> dict[str, Any]:
    """Render (resumably) a dataset config into the WoodScape release layout; returns the manifest.

    cameras: names among FV, MVL, MVR, RV. camera_calibrations: {name: WoodScape JSON}
    for cameras whose real calibration you have (FV defaults to the config's ``calib``,
    the others to :func:`synthetic_rig`). Every scene needs frames >= 2 (one pair per
    consecutive frames). albedo_samples: as render_sequence's (albedo shading only).
    """
    config_path, out = Path(config_path), Path(out_dir)
    cfg = load_config(config_path)
    names = _parse_cameras(cameras)
    if cfg["frames"] < 2:
        raise SequenceError(f"{config_path}: field 'frames' = {cfg['frames']}: a release pair needs at least 2 frames")
    given = dict(camera_calibrations or {})
    for name, path in given.items():
        if name not in CAMERAS:
            raise SequenceError(f"--camera-calib: unknown camera {name!r} (cameras: {', '.join(CAMERAS)})")
        if not Path(path).is_file():
            raise SequenceError(f"--camera-calib {name}: calibration file {path} does not exist")
    if out.exists() and not out.is_dir():
        raise SequenceError(f"output path {out} exists and is not a folder")
    old_manifest = out / "synthetic" / "manifest.json"
    if (out / "rgb_images").is_dir() and not old_manifest.is_file():
        raise SequenceError(f"output folder {out} holds a release that fdn synth did not write (no "
                            "synthetic/manifest.json); choose another folder")  # fmt: skip
    rig_dir = out / "synthetic" / "rig"
    front_path = Path(given.get("FV") or cfg["calib"] or default_calibration())
    rig = synthetic_rig(FisheyeCamera.from_woodscape(front_path), names)
    calib_paths: dict[str, Path] = {}
    for name in names:
        if name in given:
            calib_paths[name] = Path(given[name])
        elif name == "FV":
            calib_paths[name] = front_path
        else:
            calib_paths[name] = rig_dir / f"{name}.json"
            write_json(calib_paths[name], rig[name].to_woodscape())

    # 1. one rendered sequence per (scene, camera); the world is built once per scene
    duration_s = max(10.0, cfg["start_time"] + cfg["frames"] / cfg["fps"])
    entries: list[dict[str, Any]] = []
    for split, presets in cfg["splits"].items():
        for preset, seeds in presets.items():
            for seed in seeds:
                try:
                    world = scene_module.build_world(preset, seed, duration_s=duration_s)
                except ConfigError as e:
                    raise SequenceError(f"{config_path}: field 'splits.{split}.{preset}': {e}") from None
                for name in names:
                    rel = f"{split}/{Path(preset).stem}_{seed:04d}_{name}"
                    seq = out / "synthetic" / "sequences" / rel
                    render_sequence(
                        seq, world, seed, frames=cfg["frames"], size=tuple(cfg["size"]), fps=cfg["fps"],
                        spp=cfg["spp"], shading=cfg["shading"], calib=calib_paths[name],
                        start_time=cfg["start_time"], progress=progress, max_depth=cfg["max_depth"],
                        denoise=cfg["denoise"], albedo_samples=albedo_samples, exposure_ev=cfg["exposure_ev"],
                    )  # fmt: skip
                    for i in range(1, cfg["frames"]):
                        entries.append({"split": split, "sequence": rel, "camera": name, "frames": [i - 1, i],
                                        "preset": preset, "seed": seed})  # fmt: skip

    # 2. release numbering: unique across cameras, shuffled, with gaps (as the real release)
    rng = np.random.default_rng(numbering_seed)
    order = rng.permutation(len(entries))
    numbers = np.cumsum(rng.integers(1, 4, size=len(entries)))
    width = max(5, int(math.log10(max(int(numbers[-1]), 1))) + 1)
    for k, e in zip(order, numbers):
        entries[int(k)]["frame"] = f"{int(e):0{width}d}"

    # 3. the release files, and the ground truth beside them; samples of an earlier run
    # with other options (other numbering) are removed, so "all" lists only this run's
    gt = out / "synthetic" / "ground_truth"
    if old_manifest.is_file():
        keep = {e["frame"] + "_" + e["camera"] for e in entries}
        for old in json.loads(old_manifest.read_text()).get("samples", []):
            if old.get("id") and old["id"] not in keep:
                for p in (*sample_paths(out, ReleaseSample(*old["id"].split("_"))).values(),
                          gt / "distance" / "rgb_images" / f"{old['id']}.npy",
                          gt / "distance" / "previous_images" / f"{old['id']}.npy", gt / "poses" / f"{old['id']}.json"):
                    p.unlink(missing_ok=True)  # fmt: skip
    pose_tables: dict[str, dict[int, dict]] = {}
    for e in entries:
        s = ReleaseSample(e["frame"], e["camera"])
        e["id"] = s.id
        seq = out / "synthetic" / "sequences" / e["sequence"]
        prev, cur = (f"{i:06d}" for i in e["frames"])
        _copy(seq / "rgb" / f"{cur}.png", out / "rgb_images" / f"{s.id}.png")
        _copy(seq / "rgb" / f"{prev}.png", out / "previous_images" / f"{s.id}_prev.png")
        _copy(seq / "vehicle_data" / f"{cur}.json", out / "vehicle_data" / "rgb_images" / f"{s.id}.json")
        _copy(seq / "vehicle_data" / f"{prev}.json", out / "vehicle_data" / "previous_images" / f"{s.id}.json")
        _copy(seq / "calibration.json", out / "calibration_data" / "calibration" / f"{s.id}.json")
        for folder, frame in (("previous_images", prev), ("rgb_images", cur)):
            write_npy(gt / "distance" / folder / f"{s.id}.npy", np.load(seq / "distance" / f"{frame}.npy"))
        if e["sequence"] not in pose_tables:
            pose_tables[e["sequence"]] = {int(p["frame"]): p for p in json.loads((seq / "poses.json").read_text())}
        poses = pose_tables[e["sequence"]]
        write_json(gt / "poses" / f"{s.id}.json", {
            "T_world_camera_previous": poses[e["frames"][0]]["T_world_camera"],
            "T_world_camera": poses[e["frames"][1]]["T_world_camera"],
            "T_world_vehicle_previous": poses[e["frames"][0]]["T_world_vehicle"],
            "T_world_vehicle": poses[e["frames"][1]]["T_world_vehicle"],
            "sequence": e["sequence"], "frames": e["frames"],
        })  # fmt: skip
    splits: dict[str, list[str]] = {}
    for split in cfg["splits"]:
        samples = sorted(ReleaseSample(e["frame"], e["camera"]) for e in entries if e["split"] == split)
        write_split_file(out / f"{split}.txt", samples)
        splits[split] = [s.id for s in samples]
    manifest = {
        "layout": "woodscape-release",
        "splits": splits,
        "samples": sorted(entries, key=lambda e: e["id"]),
        "cameras": {n: str(calib_paths[n]) for n in names},
        "synthetic_rig": [n for n in names if n not in given and n != "FV"],
        "config": cfg,
        "config_path": str(config_path.resolve()),
    }
    write_json(out / "synthetic" / "manifest.json", manifest)
    return manifest


def main_release(args: Any) -> None:
    """``fdn synth dataset --layout woodscape-release`` (parsed arguments of fdn_cli.synth)."""
    calibs: dict[str, str] = {}
    for item in args.camera_calib:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise SequenceError(f"--camera-calib {item!r}: expected CAM=FILE, e.g. MVL=mvl.json")
        calibs[name.strip()] = path.strip()
    manifest = render_release_dataset(args.config, args.out, cameras=args.cameras, camera_calibrations=calibs,
                                      progress=not args.no_progress)  # fmt: skip
    counts = ", ".join(f"{k}: {len(v)}" for k, v in manifest["splits"].items())
    print(f"{args.out}: WoodScape release layout, cameras {', '.join(manifest['cameras'])}; {counts} pairs "
          f"(split files {', '.join(f'{k}.txt' for k in manifest['splits'])})")  # fmt: skip
