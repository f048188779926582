"""Sequence folders: layout, readers, resume; rendered-oracle checks of the
ground truth (view synthesis with the true pose, metric scale from vehicle data,
scene.ply ray cast independently)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fdn.geometry.camera import FisheyeCamera
from fdn.sources.base import FormatError, MissingDataError, load_calibration
from fdn.sources.woodscape import SequenceFolder
from synth.sequence import SequenceError, default_calibration_path, render_sequence, sequence_poses
from synth.trajectory import Centreline, EgoTrajectory, PathFollower, SpeedProfile
from synth.world import MovingObject, Surface, World


def _texture(seed: int, n: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = np.fft.fft2(rng.normal(size=(n, n, 3)), axes=(0, 1))
    k = np.fft.fftfreq(n)
    f *= np.exp(-(k[:, None, None] ** 2 + k[None, :, None] ** 2) / (2 * 0.08**2))
    t = np.fft.ifft2(f, axes=(0, 1)).real
    return (0.1 + 0.8 * (t - t.min()) / (t.max() - t.min())).astype(np.float32)


def _small_world() -> World:
    """Ground, a wall, a moving box; ego at 8 m/s straight (fast to render)."""
    g = 200.0
    V = np.array([[-g, -g, 0], [g, -g, 0], [g, g, 0], [-g, g, 0]], float)
    ground = Surface("ground", V, np.array([[0, 1, 2], [0, 2, 3]]), V[:, :2] / 3.0, "a", "road")
    W = np.array([[0, -6, 0], [80, -6, 0], [80, -6, 8], [0, -6, 8]], float)
    wall = Surface("wall", W, np.array([[0, 2, 1], [0, 3, 2]]), np.c_[W[:, 0], W[:, 2]] / 3.0, "b", "building")
    import trimesh

    b = trimesh.creation.box(bounds=[[-2.2, -0.9, 0.0], [2.2, 0.9, 1.5]])
    car = Surface("car", b.vertices, b.faces, b.vertices[:, :2] / 2.0, "b", "vehicle")
    mover = MovingObject(1, (car,), PathFollower(Centreline((12.0, 3.0), 0.0, [(300.0, 0.0, 0.0)]), SpeedProfile(4.0, [])))
    ego = EgoTrajectory(Centreline((0.0, 0.0), 0.0, [(400.0, 0.0, 0.0)]), SpeedProfile(8.0, []))
    tex = {"a": _texture(1), "b": _texture(2)}
    return World([ground, wall], [mover], tex, {"a": 3.0, "b": 3.0}, ego, np.array([0.3, -0.4, 0.85]), "small", 7)


def _snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    return {str(p.relative_to(folder)): (p.stat().st_mtime_ns, p.read_bytes()) for p in folder.rglob("*") if p.is_file()}


def test_layout_readers_resume(tmp_path, monkeypatch):
    world = _small_world()
    out = tmp_path / "seq"
    kw = dict(frames=4, size=(64, 48), fps=10, shading="albedo", progress=False)
    res = render_sequence(out, world, 0, **kw)
    assert res["rendered"] == [0, 1, 2, 3] and res["skipped"] == []
    for sub in ("rgb", "distance", "dynamic", "vehicle_data"):
        assert sorted(p.name for p in (out / sub).iterdir()) == [f"{i:06d}{'.npy' if sub == 'distance' else '.json' if sub == 'vehicle_data' else '.png'}" for i in range(4)]
    for name in ("calibration.json", "poses.json", "scene.ply", "meta.json"):
        assert (out / name).is_file()
    meta = json.loads((out / "meta.json").read_text())
    assert {"mitsuba", "drjit", "numpy", "torch", "fdn"} <= set(meta["software"]) and meta["options"]["shading"] == "albedo"

    # readers: calibration is the resized default camera, poses / vehicle data are the trajectory's
    seq = SequenceFolder(out)
    cam = FisheyeCamera.from_woodscape(default_calibration_path()).resized(64, 48)
    assert seq.frames == [0, 1, 2, 3]
    assert np.allclose([seq.camera.k1, seq.camera.cx, seq.camera.cy, seq.camera.aspect_ratio], [cam.k1, cam.cx, cam.cy, cam.aspect_ratio], rtol=1e-12)
    assert np.allclose(load_calibration(out / "calibration.json").T_vehicle_camera, cam.T_vehicle_camera, atol=1e-12)
    rgb = seq.rgb(1)
    assert rgb.dtype == np.uint8 and rgb.shape == (48, 64, 3)
    d = seq.distance(1)
    assert d.dtype == np.float32 and d.shape == (48, 64) and (d > 0).mean() > 0.5 and np.all(d >= 0)
    dyn = seq.dynamic(1)
    assert dyn.dtype == bool and dyn.any() and not dyn.all()
    v = seq.vehicle(2)
    assert v["timestamp"] == 200000 and v["ego_speed"] == pytest.approx(8.0 * 3.6) and v["yaw_rate"] == pytest.approx(0.0)
    assert np.allclose(seq.T_world_camera(2), world.ego.T_world_camera(0.2, cam.T_vehicle_camera), atol=1e-12)
    assert np.allclose(seq.T_world_vehicle(3), world.ego.T_world_vehicle(0.3), atol=1e-12)
    poses = json.loads((out / "poses.json").read_text())
    assert [p["frame"] for p in poses] == [0, 1, 2, 3] and poses[3]["timestamp"] == 300000

    # resume: damage frame 2 (truncated) and frame 3 (deleted); frames 0-1 untouched
    before = _snapshot(out)
    (out / "rgb/000003.png").unlink()
    p = out / "distance/000002.npy"
    p.write_bytes(p.read_bytes()[:50])
    res = render_sequence(out, world, 0, **kw)
    assert res["rendered"] == [2, 3] and res["skipped"] == [0, 1]
    after = _snapshot(out)
    for rel, (mtime, data) in before.items():
        if rel.startswith((".complete", "meta.json", "poses.json", "calibration.json")):
            continue
        assert after[rel][1] == data, rel  # deterministic: re-rendered files are byte-identical
        if "000000" in rel or "000001" in rel:
            assert after[rel][0] == mtime, f"{rel} was rewritten"
    # extending to more frames renders only the new one
    assert render_sequence(out, world, 0, **{**kw, "frames": 5})["rendered"] == [4]
    # different options -> clear error naming the option
    with pytest.raises(SequenceError, match="fps"):
        render_sequence(out, world, 0, **{**kw, "fps": 15})
    with pytest.raises(SequenceError, match="size"):
        render_sequence(out, world, 0, **{**kw, "size": (32, 24)})
    with pytest.raises(SequenceError, match="exposure_ev applies to path shading only"):
        render_sequence(out, world, 0, **{**kw, "exposure_ev": 1.0})
    # a folder rendered before meta.json had exposure_ev resumes (it was rendered at 0)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["options"].pop("exposure_ev") is None
    (out / "meta.json").write_text(json.dumps(meta))
    assert render_sequence(out, world, 0, **kw)["rendered"] == []

    # interrupted render: an exception at frame 2; the re-run completes the rest
    out2 = tmp_path / "interrupted"
    import synth.render as render_module

    original = render_module.Renderer.frame

    def failing(self, time_s, index=None):
        if index == 2:
            raise KeyboardInterrupt("simulated interruption")
        return original(self, time_s, index)

    monkeypatch.setattr(render_module.Renderer, "frame", failing)
    with pytest.raises(KeyboardInterrupt):
        render_sequence(out2, world, 0, **kw)
    monkeypatch.setattr(render_module.Renderer, "frame", original)
    assert not (out2 / "rgb/000002.png").exists() and not list(out2.rglob("*.tmp"))
    res = render_sequence(out2, world, 0, **kw)
    assert res["rendered"] == [2, 3]
    for i in range(4):
        assert (out2 / f"rgb/{i:06d}.png").read_bytes() == (out / f"rgb/{i:06d}.png").read_bytes()

    # a real WoodScape layout: rgb + vehicle_data + calibration only
    real = tmp_path / "real"
    shutil.copytree(out / "rgb", real / "rgb_images")
    shutil.copytree(out / "vehicle_data", real / "vehicle_data")
    shutil.copy(out / "calibration.json", real / "calibration.json")
    rs = SequenceFolder(real)
    assert rs.frames == [0, 1, 2, 3, 4] and np.array_equal(rs.rgb(0), seq.rgb(0))
    assert not rs.has_poses and not rs.has_distance
    with pytest.raises(MissingDataError):
        rs.distance(0)
    with pytest.raises(FileNotFoundError):
        rs.T_world_camera(0)
    (real / "vehicle_data/000001.json").write_text('{"timestamp": 1, "ego_speed": "fast"}')
    with pytest.raises(FormatError, match=r"000001\.json.*ego_speed"):
        rs.vehicle(1)
    (real / "vehicle_data/000002.json").write_text('{"timestamp": 1,')
    with pytest.raises(FormatError, match=r"000002\.json.*invalid JSON"):
        rs.vehicle(2)


def test_output_path_errors(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SequenceError, match="not a folder"):
        render_sequence(f, _small_world(), 0, frames=1, size=(16, 16), shading="albedo", progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("x")
    with pytest.raises(SequenceError, match="not empty"):
        render_sequence(tmp_path / "other", _small_world(), 0, frames=1, size=(16, 16), shading="albedo", progress=False)
    with pytest.raises(SequenceError, match="size"):
        render_sequence(tmp_path / "s", _small_world(), 0, frames=1, size="16by12", shading="albedo", progress=False)


# ----------------------------------------------------------------------------- rendered oracles on a preset


@pytest.fixture(scope="module")
def city_albedo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("city") / "albedo"
    render_sequence(out, "city", 3, frames=3, size=(320, 240), fps=30, shading="albedo", progress=False)
    return out


def _warp_errors(folder: Path, target: int, source: int) -> dict[str, float]:
    """Median |I_s warped into t - I_t| on unoccluded static pixels: true pose, 15 % scale, 1 deg rotation."""
    from fdn.geometry.warp import inverse_warp, warp_distance

    seq = SequenceFolder(folder)
    cam = seq.camera

    def img(i):
        return torch.from_numpy(seq.rgb(i).astype(np.float32) / 255.0).permute(2, 0, 1)[None].double()

    def dist(i):
        return torch.from_numpy(seq.distance(i).astype(np.float64))[None, None]

    I_t, I_s, D_t, D_s = img(target), img(source), dist(target), dist(source)
    dyn_s = torch.from_numpy(seq.dynamic(source).astype(np.float64))[None, None]
    T = np.linalg.inv(seq.T_world_camera(source)) @ seq.T_world_camera(target)  # T_source_target
    T_true = torch.from_numpy(T)[None]
    sampled, transformed, valid = warp_distance(D_s, D_t, T_true, cam)
    dyn_sampled, _ = inverse_warp(dyn_s, D_t, T_true, cam)
    static_t = torch.from_numpy(~seq.dynamic(target))[None, None]
    # unoccluded: the source sees the same surface (its distance agrees with the transformed one)
    mask = valid & static_t & (D_t > 0) & (sampled > 0) & ((sampled - transformed).abs() < 0.01 * transformed) & (dyn_sampled == 0)
    assert mask.float().mean() > 0.3, "too few unoccluded static pixels"

    def median_error(T_st):
        warped, ok = inverse_warp(I_s, D_t, torch.from_numpy(T_st)[None], cam)
        m = (mask & ok)[0, 0]
        return float((warped - I_t).abs().mean(1)[0][m].median())

    T_scale = T.copy()
    T_scale[:3, 3] *= 1.15
    a = np.radians(1.0)
    R_err = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # 1 deg about camera y (yaw)
    T_rot = T.copy()
    T_rot[:3, :3] = R_err @ T[:3, :3]
    T_rot[:3, 3] = R_err @ T[:3, 3]
    return {
        "true": median_error(T),
        "scale15": median_error(T_scale),
        "rot1deg": median_error(T_rot),
        "translation_m": float(np.linalg.norm(T[:3, 3])),
        "mask_fraction": float(mask.float().mean()),
    }


def test_ground_truth_warp_albedo(city_albedo):
    e = _warp_errors(city_albedo, 0, 2)
    print("warp (albedo, city, 320x240, frames 0<-2):", {k: round(v, 4) for k, v in e.items()})
    assert e["true"] <= 0.01
    assert e["scale15"] > 1.5 * e["true"] and e["scale15"] > e["true"] + 0.005
    assert e["rot1deg"] > 1.5 * e["true"] and e["rot1deg"] > e["true"] + 0.005


@pytest.mark.slow
def test_ground_truth_warp_path(tmp_path):
    out = tmp_path / "path"
    # default shading (path); 2 frames at 15 fps = the same 0.5 m baseline as the albedo test
    render_sequence(out, "city", 3, frames=2, size=(320, 240), fps=15, progress=False)
    e = _warp_errors(out, 0, 1)
    print("warp (path, city, 320x240, frames 0<-1 at 15 fps):", {k: round(v, 4) for k, v in e.items()})
    assert e["true"] <= 0.03
    assert e["scale15"] > 1.3 * e["true"] and e["rot1deg"] > 1.3 * e["true"]


def test_scale_from_vehicle_data(city_albedo):
    """Camera displacement between frames vs dx = 0.5 (v_t + v_t') dt (paper's scale recovery)."""
    from synth.scene import build_world

    seq = SequenceFolder(city_albedo)
    # what was written equals the trajectory
    world = build_world("city", 3)
    ts, T_wv, T_wc, speeds, yaw = sequence_poses(world, seq.camera.T_vehicle_camera, 3, 30)
    for i in seq.frames:
        assert np.allclose(seq.T_world_camera(i), T_wc[i], atol=1e-9)
        assert seq.vehicle(i)["ego_speed"] == pytest.approx(speeds[i] * 3.6, rel=1e-12)
    # the whole 10 s drive at 30 fps: stop, straight, braking, a turn
    ts, T_wv, T_wc, speeds, yaw = sequence_poses(world, seq.camera.T_vehicle_camera, 300, 30)
    dt = np.diff(ts) / 1e6
    dx = 0.5 * (speeds[1:] + speeds[:-1]) * dt
    moved = np.linalg.norm(np.diff(T_wc[:, :3, 3], axis=0), axis=1)
    moving = (speeds[1:] > 1.0) & (speeds[:-1] > 1.0)
    straight = moving & (np.abs(yaw[1:]) < 1e-6) & (np.abs(yaw[:-1]) < 1e-6)
    turning = moving & (np.abs(yaw[1:]) > 5) & (np.abs(yaw[:-1]) > 5)
    assert straight.sum() > 20 and turning.sum() > 20
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = moved / dx - 1
    print(f"dx on straight driving: max |rel err| {np.abs(rel[straight]).max():.2e} over {straight.sum()} frame pairs")
    assert np.abs(rel[straight]).max() <= 0.01
    # turns: the camera, 3.75 m ahead of the rear axle, moves faster than the axle:
    # |v_cam| / v = sqrt((1 - kappa y_c)^2 + (kappa x_c)^2), kappa = yaw rate / v
    x_c, y_c = seq.camera.T_vehicle_camera[0, 3], seq.camera.T_vehicle_camera[1, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.radians(0.5 * (yaw[1:] + yaw[:-1])) / (0.5 * (speeds[1:] + speeds[:-1]))
    predicted = np.sqrt((1 - kappa * y_c) ** 2 + (kappa * x_c) ** 2) - 1
    print(
        f"dx on turns (camera vs rear-axle displacement): relative error max {rel[turning].max():.3f}, "
        f"median {np.median(rel[turning]):.3f} over {turning.sum()} frame pairs (radius {world.ego.events.get('turn_radius_m', 0):.1f} m)"
    )
    assert rel[turning].max() > 0.05  # the assumption is clearly off on turns ...
    assert np.abs(rel[turning] - predicted[turning]).max() < 0.01  # ... by the rigid-body amount


def test_scene_ply_reproduces_distance(city_albedo):
    """Ray cast scene.ply (trimesh's own PLY reader, float64 numpy ray-triangle) on a pixel subsample."""
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector

    seq = SequenceFolder(city_albedo)
    mesh = trimesh.load(city_albedo / "scene.ply", process=False, force="mesh")
    assert len(mesh.faces) > 1000
    cam = seq.camera
    rays, valid = cam.pixel_rays(dtype=torch.float64)
    D = seq.distance(0).astype(np.float64)
    static = (D > 0) & ~seq.dynamic(0) & valid.numpy()
    rng = np.random.default_rng(0)
    idx = rng.choice(np.flatnonzero(static), 600, replace=False)
    T = seq.T_world_camera(0)
    d = rays.numpy().reshape(-1, 3)[idx] @ T[:3, :3].T
    o = np.repeat(T[:3, 3][None], len(idx), 0)
    loc, ray_i, _ = RayMeshIntersector(mesh).intersects_location(o, d, multiple_hits=False)
    ref = np.full(len(idx), np.inf)
    ref[ray_i] = np.linalg.norm(loc - o[ray_i], axis=1)
    got = D.reshape(-1)[idx]
    rel = np.abs(got - ref) / ref
    print(f"scene.ply ray cast vs rendered distance: max rel {rel.max():.2e}, 99% {np.quantile(rel, 0.99):.2e}, median {np.median(rel):.2e}")
    assert np.quantile(rel, 0.99) <= 1e-5
    assert np.mean(rel <= 1e-5) >= 0.99 and rel.max() < 1e-3


# ----------------------------------------------------------------------------- dataset and CLI


def test_dataset_manifest_and_config_errors(tmp_path):
    from synth.dataset import ConfigError, load_config, render_dataset

    shipped = load_config(Path(__file__).resolve().parents[1] / "synth" / "configs" / "small.toml")
    assert set(shipped["splits"]) == {"train", "val", "test"} and shipped["size"] == [320, 240]
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        'frames = 2\nsize = "48x36"\nshading = "albedo"\n[splits.train]\ncity = [1]\n[splits.val]\nresidential = [2]\n'
    )
    out = tmp_path / "data"
    manifest = render_dataset(cfg, out, progress=False)
    assert manifest["splits"] == {"train": ["train/city_0001"], "val": ["val/residential_0002"]}
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["splits"] == manifest["splits"] and on_disk["config"]["frames"] == 2
    for rel in ["train/city_0001", "val/residential_0002"]:
        seq = SequenceFolder(out / rel)
        assert seq.frames == [0, 1] and seq.rgb(1).shape == (36, 48, 3)
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*.png")}
    render_dataset(cfg, out, progress=False)  # resumes: nothing re-rendered
    assert all(p.stat().st_mtime_ns == m for p, m in mtimes.items())
    bad = tmp_path / "bad.toml"
    bad.write_text('frames = 2\n[splits.train]\ncity = [1, 2]\n[splits.test]\ncity = [2]\n')
    with pytest.raises(ConfigError, match=r"bad\.toml.*splits\.test\.city.*seed 2"):
        load_config(bad)
    bad.write_text('frames = "two"\n[splits.train]\ncity = [1]\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: frames: must be an integer"):
        load_config(bad)
    bad.write_text('frames = 2\n[splits.train]\nnowhere = [1]\n')
    with pytest.raises(ConfigError, match=r"splits\.train\.nowhere"):
        render_dataset(bad, tmp_path / "never", progress=False)
    assert not (tmp_path / "never").exists()


def test_cli(tmp_path, capsys):
    from fdn_cli.synth import main

    out = tmp_path / "seq"
    assert main(["render", "--preset", "city", "--seed", "3", "--frames", "1", "--size", "40x30", "--shading", "albedo", "--no-progress", "--out", str(out)]) == 0
    assert SequenceFolder(out).rgb(0).shape == (30, 40, 3)
    assert json.loads((out / "calibration.json").read_text())["intrinsic"]["width"] == 40
    capsys.readouterr()
    f = tmp_path / "afile"
    f.write_text("x")
    bad_calib = tmp_path / "calib.json"
    bad_calib.write_text('{"intrinsic": {"k1": 1.0}}')
    cases = [
        (["--preset", "nowhere"], "nowhere"),
        (["--preset", "city", "--calib", str(tmp_path / "missing.json")], "missing.json"),
        (["--preset", "city", "--calib", str(bad_calib)], "calib.json"),
        (["--preset", "city", "--out", str(f)], "not a folder"),
    ]
    for extra, needle in cases:
        argv = ["render", "--frames", "1", "--size", "40x30", "--no-progress", "--out", str(tmp_path / "x")] + extra
        assert main(argv) == 2, extra
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, err
    for size in ("40by30", "0x30", "-4x3"):
        with pytest.raises(SystemExit) as e:
            main(["render", "--preset", "city", "--size", size, "--out", str(tmp_path / "y")])
        assert e.value.code == 2
        assert "size" in capsys.readouterr().err


def test_seeds_beyond_32_bits_are_refused(tmp_path, capsys):
    """2**32 would render seed 0's scene (the sampler takes 32-bit words): refused at the CLI,
    by render_sequence and in a dataset config, before anything is written."""
    from fdn_cli import main as fdn
    from synth.dataset import ConfigError, load_config
    from synth.sequence import MAX_SEED, SequenceError, check_seed, render_sequence

    assert MAX_SEED == 2**32 - 1 and check_seed(0) == 0 and check_seed(MAX_SEED) == MAX_SEED
    argv = ["synth", "render", "--preset", "city", "--frames", "1", "--size", "40x30", "--shading", "albedo",
            "--no-progress", "--out", str(tmp_path / "seq")]  # fmt: skip
    for seed in ("4294967296", "-1", "1.5"):
        with pytest.raises(SystemExit) as stop:
            fdn([*argv, "--seed", seed])
        assert stop.value.code == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert "--seed" in last and "4294967295" in last and seed in last, last
    with pytest.raises(SequenceError, match=r"seed must be in \[0, 4294967295\].*4294967296"):
        render_sequence(tmp_path / "lib", "city", seed=2**32, frames=1, size=(40, 30), shading="albedo", progress=False)
    assert not (tmp_path / "seq").exists() and not (tmp_path / "lib").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text('frames = 2\n[splits.train]\ncity = [1]\n[splits.test]\ncity = [4294967297]\n')
    with pytest.raises(ConfigError, match=r"bad\.toml.*splits\.test\.city.*4294967295"):
        load_config(bad)
    bad.write_text('frames = 2\n[splits.train]\ncity = [1, 4294967295]\n')
    assert load_config(bad)["splits"]["train"]["city"] == [1, 4294967295]


def test_exposure_is_a_render_option(tmp_path):
    """exposure_ev is recorded in meta.json; a folder is resumed only at its own exposure, and one
    rendered before the option existed reads as exposure 0."""
    world = _small_world()
    out = tmp_path / "path"
    kw = dict(frames=1, size=(32, 24), fps=10, spp=1, progress=False)
    render_sequence(out, world, 0, **kw)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["options"]["exposure_ev"] == 0.0
    meta["options"].pop("exposure_ev")
    (out / "meta.json").write_text(json.dumps(meta))
    assert render_sequence(out, world, 0, **kw)["rendered"] == []
    with pytest.raises(SequenceError, match=r"different options \(exposure_ev\)"):
        render_sequence(out, world, 0, **{**kw, "exposure_ev": 1.0})
    with pytest.raises(SequenceError, match="exposure_ev must be within"):
        render_sequence(tmp_path / "bad", world, 0, **{**kw, "exposure_ev": float("inf")})
    brighter = tmp_path / "brighter"
    render_sequence(brighter, world, 0, **{**kw, "exposure_ev": 1.0})
    assert json.loads((brighter / "meta.json").read_text())["options"]["exposure_ev"] == 1.0
    assert SequenceFolder(brighter).rgb(0).mean() > SequenceFolder(out).rgb(0).mean() + 10
