"""Closed-form validation worlds: a plane, a sphere, markers (the renderer's and the
projection's oracles; see :func:`analytic_world`)."""

from __future__ import annotations

import zlib
from typing import Any, Sequence

import numpy as np
import trimesh

from synth.meshes import box_tris, box_uv
from synth.textures import make_textures
from synth.trajectory import PosesEgo, StaticPath
from synth.world import MovingObject, Surface, World, jsonable

__all__ = ["analytic_world"]


def _static_ego(ego_poses: tuple[np.ndarray, np.ndarray] | None) -> PosesEgo:
    if ego_poses is None:
        return PosesEgo(np.array([0.0]), np.eye(4))
    times, poses = ego_poses
    return PosesEgo(np.asarray(times, float), np.asarray(poses, float))


def _plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane unit axes (u, v) with u x v = normal: v is 'up' for vertical planes; for a
    horizontal plane (normal +-z) u = world x."""
    if abs(normal[2]) > 0.999:
        u = np.array([1.0, 0.0, 0.0])
    else:
        u = np.cross([0.0, 0.0, 1.0], normal)
        u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def analytic_world(kind: str = "plane", *, seed: int = 0,
                   ego_poses: tuple[np.ndarray, np.ndarray] | None = None,
                   point: Sequence[float] = (10.0, 0.0, 0.0), normal: Sequence[float] = (-1.0, 0.0, 0.0),
                   size_m: float = 60.0,
                   centre: Sequence[float] = (8.0, 0.0, 1.5), radius_m: float = 1.5, subdivisions: int = 5,
                   points: np.ndarray | Sequence[Sequence[float]] = ((6.0, -1.0, 0.5), (8.0, 1.0, 1.0), (12.0, 0.0, 2.0)),
                   marker_size_m: float = 0.3, marker_shape: str = "cube", markers_moving: bool = False,
                   duration_s: float = 1.0) -> World:
    """Closed-form validation worlds (no sky geometry; everything else is empty).

    Ego: static with T_world_vehicle = identity (the vehicle frame is the world frame; the camera
    is at T_vehicle_camera), speed 0, yaw rate 0 - or ``ego_poses = (times [N], T_world_vehicle
    [N,4,4])`` interpolated piecewise-linearly (synth.trajectory.PosesEgo).

    kind="plane": one square, 2 triangles (exactly planar): the points p with
        (p - point) . n = 0 and |(p - point) . u| <= size_m / 2, |(p - point) . v| <= size_m / 2,
        n = normal / |normal|; u = normalize(z x n), v = n x u for non-horizontal planes (v points
        up), u = world x for horizontal ones.  Default: the wall x = 10 m facing the ego (n = -x),
        centred at (10, 0, 0), 60 m square.  Texture "checker" (0.25 m checks + noise, 2 m tile),
        uv = ((p - point) . u, (p - point) . v) / 2 m.  Surface name "plane".
    kind="sphere": icosphere (trimesh, `subdivisions`, default 5 = 20480 triangles) with vertices
        exactly on the sphere |p - centre| = radius_m (default centre (8, 0, 1.5), radius 1.5 m);
        the flat faces lie inside the sphere by at most ``stats['max_radial_error_m']`` (0.43 mm
        for the default).  Texture "checker", box-projected UVs.  Surface name "sphere".
    kind="markers": one axis-aligned cube of edge marker_size_m (marker_shape="cube") or icosphere
        of radius marker_size_m / 2 (subdivision 3, "sphere") centred at each of `points` [N,3].
        Static surfaces "marker/000", "marker/001", ... in world coordinates, or, with
        markers_moving=True, MovingObjects with object_id = i + 1, surfaces centred on the object
        origin and a constant path T_world_object = translation(points[i]).
    """
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(kind.encode())])
    textures, tiles = make_textures(rng, ["checker"])
    static: list[Surface] = []
    moving: list[MovingObject] = []
    stats: dict[str, Any] = {"kind": kind}
    if kind == "plane":
        p0 = np.asarray(point, dtype=np.float64)
        n = np.asarray(normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        u, v = _plane_axes(n)
        h = size_m / 2
        corners = np.array([p0 - h * u - h * v, p0 + h * u - h * v, p0 + h * u + h * v, p0 - h * u + h * v])
        uv = np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) / tiles["checker"]
        static.append(Surface("plane", corners, np.array([[0, 1, 2], [0, 2, 3]]), uv, "checker", "marker"))
        stats.update(point=p0, normal=n, u=u, v=v, size_m=size_m)
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
        vertices = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
        tris = vertices[mesh.faces] * radius_m
        centroid_r = np.linalg.norm(tris.mean(axis=1), axis=1)
        # distance of the plane of each face from the centre is the minimum over the face
        nrm = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        plane_d = np.abs(np.einsum("fi,fi->f", nrm / np.linalg.norm(nrm, axis=1, keepdims=True), tris[:, 0]))
        tris = tris + np.asarray(centre, dtype=np.float64)
        f = len(tris)
        static.append(Surface("sphere", tris.reshape(-1, 3), np.arange(3 * f).reshape(f, 3),
                              (box_uv(tris) / tiles["checker"]).reshape(-1, 2), "checker", "marker"))
        stats.update(centre=np.asarray(centre, float), radius_m=radius_m,
                     max_radial_error_m=float(radius_m - min(plane_d.min(), centroid_r.min())))
    elif kind == "markers":
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if marker_shape == "cube":
            tris = box_tris((marker_size_m,) * 3) - marker_size_m / 2
        elif marker_shape == "sphere":
            ico = trimesh.creation.icosphere(subdivisions=3, radius=marker_size_m / 2)
            tris = ico.vertices[ico.faces]
        else:
            raise ValueError(f"analytic_world: marker_shape must be 'cube' or 'sphere', got {marker_shape!r}")
        f = len(tris)
        uv = (box_uv(tris) / tiles["checker"]).reshape(-1, 2)
        for i, p in enumerate(pts):
            if markers_moving:
                s = Surface(f"marker/{i:03d}", tris.reshape(-1, 3), np.arange(3 * f).reshape(f, 3), uv,
                            "checker", "marker")
                T = np.eye(4)
                T[:3, 3] = p
                moving.append(MovingObject(i + 1, (s,), StaticPath(T), extent=(marker_size_m,) * 3, kind="marker"))
            else:
                static.append(Surface(f"marker/{i:03d}", (tris + p).reshape(-1, 3), np.arange(3 * f).reshape(f, 3),
                                      uv, "checker", "marker"))
        stats.update(points=pts, marker_size_m=marker_size_m, marker_shape=marker_shape)
    else:
        raise ValueError(f"analytic_world: kind must be 'plane', 'sphere' or 'markers', got {kind!r}")
    sun = np.array([0.3, 0.2, 0.93])
    return World(static=static, moving=moving, textures=textures, texture_tile_metres=tiles,
                 ego=_static_ego(ego_poses), sun_direction=sun, preset=f"analytic:{kind}", seed=int(seed),
                 duration_s=float(duration_s), stats=jsonable(stats))
