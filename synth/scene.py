"""Procedural driving worlds: :func:`build_world` (preset, seed) -> :class:`synth.world.World`.

The parts live in their own modules: synth.presets (the preset schema and its loader),
synth.streets (the junction layout, the ego's plan, road, curbs, sidewalks, markings,
frontages and traffic; its docstring describes the layout), synth.props (cars, trees,
poles, buildings) on synth.meshes (triangle-soup primitives), and synth.analytic (the
closed-form validation worlds).

Randomness: one ``numpy.random.Generator`` seeded from (seed, crc32 of the resolved preset),
spawned into independent streams for the textures, the layout and the traffic; nothing
global. The same (preset, seed, duration_s) gives a byte-identical world.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from synth.meshes import Parts
from synth.presets import load_preset
from synth.streets import add_markings, build_ground, build_traffic, ego_and_layout, populate
from synth.textures import CATALOGUE, make_textures
from synth.world import World, jsonable

__all__ = ["build_world"]


def _rng_for(config: dict, seed: int) -> np.random.Generator:
    canonical = json.dumps(config, sort_keys=True, default=list).encode()
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(canonical)])


def build_world(preset: str | Path | dict, seed: int, duration_s: float = 10.0) -> World:
    """Build a deterministic procedural world for (preset, seed) (see module docstring).

    preset: "city" | "residential" | "suburban" (scenes/<name>.toml), a path to a .toml file or a
    dict.  seed: int.  duration_s: the ego trajectory and the scenery cover at least
    max(duration_s, end of the turn + 2 s) plus ~80 m of margin ahead.
    """
    if not (isinstance(duration_s, (int, float)) and 0 < duration_s <= 600):
        raise ValueError(f"build_world: duration_s must be in (0, 600], got {duration_s!r}")
    cfg, name = load_preset(preset)
    rng = _rng_for(cfg, seed)
    texture_rng, layout_rng, traffic_rng = rng.spawn(3)
    names = [k for k in CATALOGUE if k != "checker"]
    textures, tiles = make_textures(texture_rng, names)
    ego, lay, events = ego_and_layout(cfg, float(duration_s))
    parts = Parts(tiles)
    frontages = build_ground(parts, lay, cfg["vegetation"]["ground"])
    add_markings(parts, lay)
    stats: dict[str, Any] = {"street_width_m": 2 * lay.ha, "cross_street_width_m": 2 * lay.hb,
                             "junction_xy": (lay.xj, 0.0), "lanes_per_direction": lay.lanes_a,
                             "sidewalk_m": lay.sidewalk, "setback_m": cfg["buildings"]["setback_m"],
                             "ego_events": events}
    populate(parts, layout_rng, lay, frontages, cfg, stats)
    moving = build_traffic(traffic_rng, lay, ego, cfg, tiles, events["cover_s"])
    static = parts.surfaces(prefix="static/")
    stats["static_triangles"] = sum(s.triangle_count for s in static)
    stats["moving_cars"] = len(moving)
    elevation, azimuth = np.radians(rng.uniform(25, 55)), rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return World(static=static, moving=moving, textures=textures, texture_tile_metres=tiles, ego=ego,
                 sun_direction=sun, preset=name, seed=int(seed), duration_s=float(duration_s),
                 stats=jsonable(stats))


