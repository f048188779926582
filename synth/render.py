"""Mitsuba 3 renderer for the synthetic fisheye ground truth.

The fisheye is NOT a Mitsuba sensor: every ray comes from
:meth:`fdn.geometry.camera.FisheyeCamera.pixel_rays` (the same camera model the network
trains with, WoodScape radial_poly, Eq. (3)), rotated into the world with
``T_world_camera = T_world_vehicle(t) @ T_vehicle_camera``, origin at the camera
centre. From those rays:

* ``distance``: one ray through each pixel centre, ``scene.ray_intersect(ray).t``
  (unit directions, so t is the Euclidean distance ||X_c|| in metres), float32;
  0 where the ray misses (sky) and for pixels outside the field of view.
* ``dynamic``: the pixel-centre ray hits a moving object (per-shape id lookup).
* ``surface``: index of the hit surface (static surfaces first, then moving
  objects, in world order), -1 for none (used by tests to find markers).
* ``rgb``: ``shading="albedo"``: the surface albedo (texture colour), noise-free,
  a constant sky colour for misses, averaged in linear RGB over
  ``albedo_samples`` = K deterministic stratified sub-pixel rays (a sqrt(K) x
  sqrt(K) grid of cell centres inside the pixel square, exact rays from
  ``camera.rays``): a box-filtered pixel like a real sensor (and like path
  shading). Default K = DEFAULT_ALBEDO_SAMPLES = 16: with one pixel-centre ray
  the band-limited textures alias at small sizes and every frame samples them
  differently, so a frame warped with the true distance and pose cannot match
  the next one (the photometric error at the true distance and pose is 2-3x
  higher with one ray: the figures are in the README's "What the harness
  proves"). ``albedo_samples=1`` is the pixel-centre lookup (exactly the
  texture at the centre ray's hit). Distance, dynamic mask and surface always
  come from the pixel-centre ray;
  ``shading="path"``: path tracing (Mitsuba ``path`` integrator) under an
  analytic sun and sky (Mitsuba ``sunsky``), ``spp`` jittered samples per pixel
  (box filter), optional albedo-demodulated edge-aware denoising, a fixed
  exposure and tone curve (see :func:`tonemap`), 8-bit sRGB quantisation.

Precision: Mitsuba stores geometry in float32. The scene is translated by a
fixed integer-metre ``origin`` (the centre of the static geometry's bounding
box) before it is handed to Mitsuba so that coordinates stay small; ray
origins are shifted by the same amount in float64 before rounding.

Exposure and tone mapping (path shading): radiance is scene-referred (the
sunsky emitter's units). A fixed exposure per renderer (never per frame, so
brightness constancy between frames holds for the photometric loss) maps the
radiance of a white horizontal Lambertian surface under this sun and sky to
1.0 (like a photographer metering an incident-light reading in full sun);
an albedo-a surface in full sun is then a, surfaces in shadow get their sky and
bounce light only. ``exposure_ev`` offsets that metering by whole or fractional
stops (linear radiance times 2^ev, before the tone curve), the same for every
frame: +1 opens the shadows (a residential frame has ~half its pixels below
30/255 at 0) at the cost of compressing more of the sunlit surfaces into the
shoulder. The tone curve :func:`tonemap` is the identity up to
TONE_KNEE = 0.6 and a C1 exponential shoulder towards 1 above it (sunlit
highlights and the sky near the sun compress instead of clipping). Then the
sRGB transfer function and rounding to 8 bits; ``rgb`` is exactly what is
written to the PNG (k / 255).

Determinism: the sampler seeds (which also place the sub-pixel samples) of
frame ``i`` are derived from ``(seed, i, pass)`` with
``numpy.random.SeedSequence`` and passed to Dr.Jit as opaque values; the same
world, camera and options give bit-identical output on the same machine and
Mitsuba variant.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

__all__ = [
    "Renderer",
    "AnalyticSphere",
    "SensorEffects",
    "select_variant",
    "srgb_encode",
    "srgb_decode",
    "tonemap",
    "check_exposure_ev",
    "MAX_EXPOSURE_EV",
    "DEFAULT_SPP",
    "DEFAULT_ALBEDO_SAMPLES",
    "subpixel_offsets",
    "SKY_ALBEDO_SRGB",
    "frame_memory_bytes",
]

#: Default samples per pixel of path shading (see benchmarks/results/render.json
#: for the measured noise floor at 640x483 with the denoiser on).
DEFAULT_SPP = 16
#: Default sub-pixel rays per pixel of ``albedo`` shading (a 4 x 4 stratified grid).
DEFAULT_ALBEDO_SAMPLES = 16
#: Sky colour used for misses in ``albedo`` shading (sRGB, [0, 1]).
SKY_ALBEDO_SRGB = (0.55, 0.70, 0.90)
#: Largest wavefront handed to Mitsuba at once (rays); bounds the memory.
MAX_WAVEFRONT = 1 << 20
# Peak memory of one frame (fdn.memory's estimate, checked before a render writes anything):
# maximum resident set size of one-frame renders of the city preset, 64x48 against 640x480
# (AMD EPYC, 2 threads, at 06e61cd), rounded up. Path shading: 224 B per pixel (ray tables,
# accumulators, the denoiser) + 126 B per wavefront lane (Dr.Jit's arrays, per_pass x pixels
# lanes); albedo shading: 238 B per pixel + 140 B per sub-pixel ray; the scene, Mitsuba and
# torch themselves about 0.55 GB.
_PIXEL_BYTES, _LANE_BYTES, _SUBPIXEL_BYTES, _BASE_BYTES = 250, 130, 150, 0.55e9
#: Sky parameters of the sunsky emitter (clear sky, grey ground).
SKY_TURBIDITY = 3.0
SKY_GROUND_ALBEDO = 0.15

_VARIANT: str | None = None


def select_variant(variant: str | None = None):
    """Set (once) and return the Mitsuba module with a vectorised RGB variant.

    ``variant`` or env ``FDN_MITSUBA_VARIANT`` override; otherwise ``cuda_ad_rgb``
    when a CUDA device is usable, else ``llvm_ad_rgb``. Scalar variants are
    refused (far too slow for whole images).
    """
    global _VARIANT
    import mitsuba as mi

    wanted = variant or os.environ.get("FDN_MITSUBA_VARIANT")
    current = mi.variant()
    if wanted is None and current in ("cuda_ad_rgb", "llvm_ad_rgb"):
        _VARIANT = current
        return mi
    if wanted is None:
        wanted = "llvm_ad_rgb"
        if "cuda_ad_rgb" in mi.variants() and torch.cuda.is_available():
            try:
                mi.set_variant("cuda_ad_rgb")
                _VARIANT = "cuda_ad_rgb"
                return mi
            except Exception:  # no usable CUDA / OptiX driver: fall back to LLVM
                pass
    if wanted.startswith("scalar"):
        raise ValueError(f"Mitsuba variant {wanted!r}: scalar variants are too slow; use llvm_ad_rgb or cuda_ad_rgb")
    if current != wanted:
        mi.set_variant(wanted)
    _VARIANT = wanted
    return mi


# ----------------------------------------------------------------------------- colour


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer function: linear [0, 1] -> encoded [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """Inverse sRGB transfer function: encoded [0, 1] -> linear [0, 1]."""
    x = np.clip(encoded, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


#: The exposure offsets a render accepts, stops (2^8 = 256: beyond it a frame is black or white).
MAX_EXPOSURE_EV = 8.0


def check_exposure_ev(value: Any, shading: str = "path") -> float:
    """``value`` as a float within +-MAX_EXPOSURE_EV stops (and 0 unless ``shading`` is "path"),
    else ValueError saying so."""
    try:
        ev = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"exposure_ev must be a number of stops, got {value!r}") from None
    if not math.isfinite(ev) or abs(ev) > MAX_EXPOSURE_EV:
        raise ValueError(f"exposure_ev must be within +-{MAX_EXPOSURE_EV:g} stops, got {value!r}")
    if ev != 0.0 and shading != "path":
        raise ValueError(f"exposure_ev applies to path shading only (got {ev:g} with {shading!r} shading)")
    return ev


#: Tone curve: identity up to this (exposed, linear) value, then an exponential
#: shoulder that approaches 1 with continuous slope.
TONE_KNEE = 0.6


def tonemap(exposed: np.ndarray) -> np.ndarray:
    """Scene-referred (already exposed) linear RGB -> display linear [0, 1].

    y = x for x <= k, y = k + (1 - k)(1 - exp(-(x - k) / (1 - k))) above, with
    k = TONE_KNEE: linear (so brightness ratios are physical) for most of the
    range and a C1 shoulder instead of hard clipping for sunlit highlights.
    """
    x = np.maximum(exposed, 0.0)
    k = TONE_KNEE
    return np.where(x <= k, x, k + (1.0 - k) * (1.0 - np.exp(-(x - k) / (1.0 - k))))


@dataclass(frozen=True)
class SensorEffects:
    """Optional sensor effects, all off by default (applied to path and albedo shading).

    noise_sigma: std of additive Gaussian noise on the encoded [0, 1] image;
    jpeg_quality: JPEG round trip at this quality (None = off);
    vignetting: strength v of the radial fall-off of linear irradiance,
    gain = 1 - v (theta / theta_image)^2 (theta_image: the largest incidence
    angle in the image).
    The random noise is seeded per frame like the sampler (deterministic).
    """

    noise_sigma: float = 0.0
    jpeg_quality: int | None = None
    vignetting: float = 0.0

    def active(self) -> bool:
        return self.noise_sigma > 0 or self.jpeg_quality is not None or self.vignetting > 0


# ----------------------------------------------------------------------------- world adapter


@dataclass
class _MeshSpec:
    """One Mitsuba mesh: a world Surface, static (world frame) or of a moving object (object frame)."""

    surface: Any  # synth.world.Surface
    moving: Any = None  # the synth.world.MovingObject or None
    object_id: int = 0


@dataclass(frozen=True)
class AnalyticSphere:
    """An exact (non-tessellated) static sphere for validation scenes.

    centre [3] world metres, radius metres, texture: key of world.textures
    (Mitsuba's spherical uv). Rendered with Mitsuba's ``sphere`` shape, whose
    intersection is the closed-form ray-sphere root; surface index after all
    world surfaces, in the order given. Not part of scene.ply.
    """

    centre: tuple[float, float, float]
    radius: float
    texture: str


def world_T_world_vehicle(world: Any, time_s: float) -> np.ndarray:
    """T_world_vehicle(t) [4, 4] float64 of the world's ego trajectory."""
    return np.asarray(world.ego.T_world_vehicle(float(time_s)), dtype=np.float64)


# ----------------------------------------------------------------------------- renderer


def frame_memory_bytes(width: int, height: int, shading: str = "path", spp: int = DEFAULT_SPP,
                       albedo_samples: int = DEFAULT_ALBEDO_SAMPLES) -> float:  # fmt: skip
    """Estimated peak memory (bytes) of rendering one ``width`` x ``height`` frame (the measured per-pixel
    and per-lane costs above); frames are rendered one at a time, so a sequence needs no more."""
    n_pix = int(width) * int(height)
    if shading == "albedo":
        per_pixel = _PIXEL_BYTES + (_SUBPIXEL_BYTES * albedo_samples if albedo_samples > 1 else 0)
        return _BASE_BYTES + float(n_pix) * per_pixel
    per_pass = max(1, min(int(spp), MAX_WAVEFRONT // max(1, n_pix)))  # as Renderer._path_radiance
    return _BASE_BYTES + float(n_pix) * _PIXEL_BYTES + float(per_pass * n_pix) * _LANE_BYTES


def subpixel_offsets(samples: int) -> np.ndarray:
    """Stratified sub-pixel offsets [K, 2] (du, dv) in pixels, in (-0.5, 0.5).

    K = n^2 cell centres of an n x n grid over the pixel square
    [-0.5, 0.5]^2 around the (integer) pixel centre, row-major (dv outer);
    K = 1 is the pixel centre itself. Deterministic: no random jitter, so
    albedo renders stay bit-identical and free of sampling noise.
    """
    n = int(round(math.sqrt(samples)))
    if samples < 1 or n * n != samples:
        raise ValueError(f"albedo_samples must be a perfect square >= 1 (1, 4, 9, 16, ...), got {samples}")
    c = (np.arange(n) + 0.5) / n - 0.5
    dv, du = np.meshgrid(c, c, indexing="ij")
    return np.stack([du.ravel(), dv.ravel()], -1)


def _seed32(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0])


class Renderer:
    """Renders frames of a World through a fdn.geometry.camera model.

    Args:
        world: synth.world.World (static surfaces, moving objects, textures,
            ego trajectory, sun direction).
        camera: fdn.geometry.camera.FisheyeCamera (or any CameraModel with pixel_rays,
            rays and T_vehicle_camera) at the rendered size.
        shading: "path" (default) or "albedo".
        spp: samples per pixel of path shading (default DEFAULT_SPP).
        albedo_samples: stratified sub-pixel rays per pixel of albedo shading
            (a perfect square; default DEFAULT_ALBEDO_SAMPLES; 1 = pixel centre).
        seed: base seed of the sampler and the sub-pixel jitter.
        max_depth: path length of the path tracer (3 = direct + one indirect bounce).
        denoise: albedo-demodulated cross-bilateral filter on path shading.
        sensor: optional SensorEffects (off by default).
        variant: Mitsuba variant override (see select_variant).
        spheres: extra exact spheres (AnalyticSphere) for analytic validation scenes.
        exposure_ev: path shading: stops added to the metered exposure (linear
            radiance x 2^exposure_ev before the tone curve); 0 for albedo shading.
    """

    def __init__(
        self,
        world: Any,
        camera: Any,
        shading: str = "path",
        spp: int | None = None,
        seed: int = 0,
        max_depth: int = 3,
        denoise: bool = True,
        sensor: SensorEffects | None = None,
        variant: str | None = None,
        spheres: Sequence[AnalyticSphere] = (),
        albedo_samples: int | None = None,
        exposure_ev: float = 0.0,
    ) -> None:
        if shading not in ("path", "albedo"):
            raise ValueError(f"shading must be 'path' or 'albedo', got {shading!r}")
        self.exposure_ev = check_exposure_ev(exposure_ev, shading)
        spp = DEFAULT_SPP if spp is None else int(spp)
        if spp < 1:
            raise ValueError(f"spp must be >= 1, got {spp}")
        albedo_samples = DEFAULT_ALBEDO_SAMPLES if albedo_samples is None else int(albedo_samples)
        self._subpixel = subpixel_offsets(albedo_samples)  # validates
        self.albedo_samples = albedo_samples
        self.mi = select_variant(variant)
        import drjit as dr

        self.dr = dr
        self.world = world
        self.camera = camera
        self.shading = shading
        self.spp = spp
        self.seed = int(seed)
        self.max_depth = int(max_depth)
        self.denoise = bool(denoise)
        self.sensor = sensor or SensorEffects()
        self.width, self.height = int(camera.width), int(camera.height)
        self.T_vehicle_camera = np.asarray(camera.T_vehicle_camera, dtype=np.float64)
        self.spheres = tuple(spheres)

        rays, valid = camera.pixel_rays(dtype=torch.float64)
        self._rays_cam = rays.detach().cpu().numpy().astype(np.float64)  # [H, W, 3]
        self.valid = valid.detach().cpu().numpy().astype(bool)  # [H, W]
        self._corner_rays: np.ndarray | None = None
        self._subpixel_rays: tuple[np.ndarray, np.ndarray] | None = None
        self._build_scene()

    # ------------------------------------------------------------------ scene
    def _build_scene(self) -> None:
        mi = self.mi
        world = self.world
        specs = [_MeshSpec(s) for s in world.static]
        specs += [_MeshSpec(s, m, int(m.object_id)) for m in world.moving for s in m.surfaces]
        if not specs and not self.spheres:
            raise ValueError("world has no surfaces")
        self._specs = specs
        if world.static:
            allv = np.concatenate([s.vertices for s in world.static])
            self.origin = np.round(0.5 * (allv.min(0) + allv.max(0)))
        else:
            self.origin = np.zeros(3)

        # One two-sided diffuse BSDF per texture: the texture is sRGB-encoded
        # reflectance, linearised here; bilinear, repeat wrap.
        bsdfs: dict[str, Any] = {}
        for key in sorted({spec.surface.texture for spec in specs} | {sp.texture for sp in self.spheres}):
            if key not in world.textures:
                raise KeyError(f"texture {key!r} not in world.textures")
            lin = srgb_decode(np.asarray(world.textures[key], dtype=np.float64)).astype(np.float32)
            bsdfs[key] = mi.load_dict(
                {
                    "type": "twosided",
                    "material": {
                        "type": "diffuse",
                        "reflectance": {
                            "type": "bitmap",
                            "bitmap": mi.Bitmap(np.ascontiguousarray(lin)),
                            "raw": True,
                            "wrap_mode": "repeat",
                            "filter_type": "bilinear",
                        },
                    },
                }
            )

        scene_dict: dict[str, Any] = {"type": "scene"}
        self._mesh_keys: list[str] = []
        for i, spec in enumerate(specs):
            surf = spec.surface
            props = mi.Properties()
            props["bsdf"] = bsdfs[surf.texture]
            key = f"s{i:05d}"
            mesh = mi.Mesh(key, len(surf.vertices), len(surf.faces), props=props, has_vertex_texcoords=True)
            p = mi.traverse(mesh)
            v = surf.vertices - self.origin if spec.moving is None else self._moving_vertices(spec, 0.0)
            p["vertex_positions"] = mi.Float(v.astype(np.float32).ravel())
            p["faces"] = mi.UInt32(surf.faces.astype(np.uint32).ravel())
            # Mitsuba's bitmap lookup: v = 0 is the first row, texel centres at
            # (i + 0.5) / size, the image convention the world's uv use.
            p["vertex_texcoords"] = mi.Float(surf.uv.astype(np.float32).ravel())
            p.update()
            scene_dict[key] = mesh
            self._mesh_keys.append(key)

        for j, sp in enumerate(self.spheres):
            if not sp.radius > 0:
                raise ValueError(f"AnalyticSphere {j}: radius must be > 0, got {sp.radius}")
            key = f"s{len(specs) + j:05d}"
            scene_dict[key] = {
                "type": "sphere",
                "center": (np.asarray(sp.centre, dtype=np.float64) - self.origin).tolist(),
                "radius": float(sp.radius),
                "bsdf": bsdfs[sp.texture],
            }
            self._mesh_keys.append(key)

        self.sun_direction = np.asarray(world.sun_direction, dtype=np.float64)
        self.sun_direction = self.sun_direction / np.linalg.norm(self.sun_direction)
        if self.shading == "path":
            scene_dict["sky"] = self._sky_dict()
            scene_dict["integrator"] = {"type": "path", "max_depth": self.max_depth, "rr_depth": 8}
        self.scene = mi.load_dict(scene_dict)
        self._params = mi.traverse(self.scene)
        self._moving_specs = [(i, s) for i, s in enumerate(specs) if s.moving is not None]

        # shape registry id (what ShapePtr holds) -> surface index
        dr = self.dr
        id_to_index = {}
        for shape in self.scene.shapes():
            sid = int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0])
            id_to_index[sid] = self._mesh_keys.index(shape.id())
        self._id_lut = np.full(max(id_to_index) + 2, -1, dtype=np.int32)
        for sid, idx in id_to_index.items():
            self._id_lut[sid] = idx
        # index -1 (no surface) picks the trailing entry
        n_sph = len(self.spheres)
        self._is_moving = np.array([s.moving is not None for s in specs] + [False] * (n_sph + 1), dtype=bool)
        self._object_ids = np.array([s.object_id for s in specs] + [0] * (n_sph + 1), dtype=np.int32)
        if self.shading == "path":
            self._exposure = self._calibrate_exposure() * 2.0**self.exposure_ev

    def _sky_dict(self) -> dict:
        """Mitsuba's analytic sun and sky (Hosek-Wilkie sky + sun disk), towards world.sun_direction."""
        return {
            "type": "sunsky",
            "sun_direction": self.sun_direction.tolist(),
            "turbidity": SKY_TURBIDITY,
            "albedo": SKY_GROUND_ALBEDO,
        }

    def _moving_vertices(self, spec: _MeshSpec, time_s: float) -> np.ndarray:
        T = np.asarray(spec.moving.T_world_object(float(time_s)), dtype=np.float64)
        v = spec.surface.vertices @ T[:3, :3].T + T[:3, 3]
        return v - self.origin

    def _calibrate_exposure(self) -> float:
        """Exposure = 1 / radiance of a white horizontal Lambertian under this sun and sky.

        With it, an albedo-a horizontal surface in full sun maps to a (before the
        tone curve): a fixed, physically anchored exposure (like a photographer's
        'sunny 16' for this sky) that does not change from frame to frame.
        Computed by path tracing a white plane at a grid of directions.
        """
        mi, dr = self.mi, self.dr
        props = mi.Properties()
        props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}})
        plane = mi.Mesh("white", 4, 2, props=props)
        p = mi.traverse(plane)
        s = 1e5
        p["vertex_positions"] = mi.Float(np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], np.float32).ravel())
        p["faces"] = mi.UInt32(np.array([0, 1, 2, 0, 2, 3], np.uint32))
        p.update()
        scene = mi.load_dict(
            {
                "type": "scene",
                "plane": plane,
                "sky": self._sky_dict(),
                "integrator": {"type": "path", "max_depth": 2},
            }
        )
        n = 1 << 16
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(12345, n)
        zeros = dr.zeros(mi.Float, n)
        ray = mi.Ray3f(mi.Point3f(zeros, zeros, zeros + 1.0), mi.Vector3f(zeros, zeros, zeros - 1.0))
        L, _, _ = scene.integrator().sample(scene, sampler, ray)
        L = np.array(L).reshape(3, -1).mean(axis=1)
        lum = float(0.2126 * L[0] + 0.7152 * L[1] + 0.0722 * L[2])
        if not lum > 0:
            raise RuntimeError("exposure calibration failed (sun below the horizon?)")
        return 1.0 / lum

    # ------------------------------------------------------------------ geometry
    def T_world_camera(self, time_s: float) -> np.ndarray:
        """T_world_camera(t) = T_world_vehicle(t) @ T_vehicle_camera, [4, 4] float64."""
        return world_T_world_vehicle(self.world, time_s) @ self.T_vehicle_camera

    def world_rays(self, time_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pixel-centre rays handed to Mitsuba.

        Returns (origin [3] float64 world, directions [H, W, 3] float32 world, unit,
        exactly the float32 values traced; valid [H, W] bool).
        """
        T = self.T_world_camera(time_s)
        d = (self._rays_cam @ T[:3, :3].T).astype(np.float32)
        return T[:3, 3].copy(), d, self.valid

    def set_time(self, time_s: float) -> None:
        """Move the moving objects to time ``time_s`` (one BVH rebuild)."""
        if not self._moving_specs:
            return
        mi = self.mi
        for i, spec in self._moving_specs:
            v = self._moving_vertices(spec, time_s)
            self._params[f"{self._mesh_keys[i]}.vertex_positions"] = mi.Float(v.astype(np.float32).ravel())
        self._params.update()

    def _make_ray(self, origin_world: np.ndarray, dirs: np.ndarray):
        mi = self.mi
        o = (origin_world - self.origin).astype(np.float32)
        d = np.ascontiguousarray(dirs.reshape(-1, 3).astype(np.float32))
        n = len(d)
        ox = mi.Float(np.full(n, o[0], np.float32))
        oy = mi.Float(np.full(n, o[1], np.float32))
        oz = mi.Float(np.full(n, o[2], np.float32))
        return mi.Ray3f(mi.Point3f(ox, oy, oz), mi.Vector3f(mi.Float(d[:, 0]), mi.Float(d[:, 1]), mi.Float(d[:, 2])))

    def _trace_geometry(self, origin_world: np.ndarray, dirs: np.ndarray, want_albedo: bool, want_normal: bool = False):
        """ray_intersect for [N, 3] float32 world directions (chunked).

        Returns t [N] float32 (0 = miss), surface index [N] int32 (-1 = miss),
        optional linear albedo [N, 3] and world normals [N, 3].
        """
        mi, dr = self.mi, self.dr
        dirs = dirs.reshape(-1, 3)
        n = len(dirs)
        t_out = np.zeros(n, np.float32)
        idx_out = np.full(n, -1, np.int32)
        alb_out = np.zeros((n, 3), np.float32) if want_albedo else None
        nrm_out = np.zeros((n, 3), np.float32) if want_normal else None
        for a in range(0, n, MAX_WAVEFRONT):
            b = min(n, a + MAX_WAVEFRONT)
            ray = self._make_ray(origin_world, dirs[a:b])
            si = self.scene.ray_intersect(ray)
            hit = si.is_valid()
            t = dr.select(hit, si.t, 0.0)
            sid = dr.select(hit, dr.reinterpret_array(mi.UInt32, si.shape), 0)
            outs = [t, sid]
            if want_albedo:
                outs.append(si.bsdf(ray).eval_diffuse_reflectance(si, hit))
            if want_normal:
                outs.append(si.n)
            dr.eval(*outs)
            t_out[a:b] = np.array(outs[0])
            sid_np = np.array(outs[1]).astype(np.int64)
            sid_np = np.clip(sid_np, 0, len(self._id_lut) - 1)
            idx = self._id_lut[sid_np]
            idx_out[a:b] = np.where(t_out[a:b] > 0, idx, -1)
            k = 2
            if want_albedo:
                alb_out[a:b] = np.array(outs[k]).reshape(3, -1).T
                k += 1
            if want_normal:
                nrm_out[a:b] = np.array(outs[k]).reshape(3, -1).T
        return t_out, idx_out, alb_out, nrm_out

    # ------------------------------------------------------------------ frames
    def frame(self, time_s: float, index: int | None = None) -> dict[str, np.ndarray]:
        """Render the frame at ``time_s`` seconds.

        ``index`` (frame number) seeds the sampler; default round(time_s * 1e6).
        Returns dict(rgb [H, W, 3] float32 sRGB in [0, 1] (8-bit quantised: k/255),
        distance [H, W] float32 metres (0 = no surface / outside the FOV),
        dynamic [H, W] bool, valid [H, W] bool, surface [H, W] int32 index into
        world.static + surfaces of world.moving (-1 = none), object_id [H, W] int32
        (MovingObject.object_id, 0 = static or none), rgb8 [H, W, 3] uint8 (what is
        written to disk), T_world_camera [4, 4] float64).
        """
        if index is None:
            index = int(round(time_s * 1e6))
        H, W = self.height, self.width
        self.set_time(time_s)
        origin, dirs, valid = self.world_rays(time_s)
        flat_valid = valid.reshape(-1)
        want_albedo = self.shading == "albedo" and self.albedo_samples == 1
        t, idx, alb, _ = self._trace_geometry(origin, dirs, want_albedo=want_albedo)
        t = np.where(flat_valid, t, 0.0).astype(np.float32)
        idx = np.where(flat_valid & (t > 0), idx, -1).astype(np.int32)
        distance = t.reshape(H, W)
        surface = idx.reshape(H, W)
        dynamic = self._is_moving[surface]  # index -1 -> the trailing False
        if self.shading == "albedo":
            if self.albedo_samples == 1:
                lin = np.where((surface >= 0)[..., None], alb.reshape(H, W, 3), srgb_decode(np.asarray(SKY_ALBEDO_SRGB)))
            else:
                lin = self._albedo_supersampled(time_s, origin)
            enc = srgb_encode(lin)
        else:
            enc = srgb_encode(tonemap(self._path_radiance(time_s, index, origin, distance, surface) * self._exposure))
        enc = np.where(valid[..., None], enc, 0.0)
        enc = self._apply_sensor(enc, index)
        rgb8 = np.round(np.clip(enc, 0.0, 1.0) * 255.0).astype(np.uint8)
        return {
            "rgb": rgb8.astype(np.float32) / 255.0,
            "rgb8": rgb8,
            "distance": distance,
            "dynamic": dynamic & valid,
            "valid": valid.copy(),
            "surface": surface,
            "object_id": np.where(valid, self._object_ids[surface], 0).astype(np.int32),
            "T_world_camera": self.T_world_camera(time_s),
        }

    def _albedo_supersampled(self, time_s: float, origin: np.ndarray) -> np.ndarray:
        """Linear albedo [H, W, 3]: mean over the K sub-pixel rays (sky colour for misses).

        Sub-pixel rays outside the field of view do not count; a valid pixel
        keeps at least its samples inside (pixels whose centre is invalid are
        blanked by the caller).
        """
        H, W = self.height, self.width
        if self._subpixel_rays is None:
            uv = np.stack(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64), indexing="xy"), -1)
            uv = uv[None] + self._subpixel[:, None, None, :]  # [K, H, W, 2]
            r, ok = self.camera.rays(torch.from_numpy(uv))
            r = r.detach().cpu().numpy().astype(np.float64)
            ok = ok.detach().cpu().numpy().astype(bool) & np.isfinite(r).all(-1)
            # float32 is ample: these rays only place the anti-aliasing samples (distance uses the centre ray)
            self._subpixel_rays = (np.where(ok[..., None], r, 0.0).reshape(-1, 3).astype(np.float32), ok.reshape(-1))
        rays_cam, ok = self._subpixel_rays
        R = self.T_world_camera(time_s)[:3, :3]
        dirs = (rays_cam @ R.T).astype(np.float32)
        t, idx, alb, _ = self._trace_geometry(origin, dirs, want_albedo=True)
        sky = srgb_decode(np.asarray(SKY_ALBEDO_SRGB))
        lin = np.where((ok & (t > 0))[:, None], alb.astype(np.float64), sky)
        w = ok.astype(np.float64).reshape(-1, H * W, 1)
        total = (lin.reshape(-1, H * W, 3) * w).sum(0)
        count = w.sum(0)
        return (total / np.maximum(count, 1.0)).reshape(H, W, 3)

    def _corner_setup(self) -> None:
        """Exact camera rays at the (H+1) x (W+1) pixel corners (camera.rays, once)."""
        H, W = self.height, self.width
        vv, uu = np.meshgrid(np.arange(H + 1) - 0.5, np.arange(W + 1) - 0.5, indexing="ij")
        r, ok = self.camera.rays(torch.from_numpy(np.stack([uu, vv], -1)))
        r = r.detach().cpu().numpy().astype(np.float64)
        ok = ok.detach().cpu().numpy().astype(bool) & np.isfinite(r).all(-1)
        self._corner_rays = np.where(ok[..., None], r, 0.0).reshape(-1, 3)
        self._jitter_ok = (ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]).reshape(-1)

    def _path_radiance(
        self, time_s: float, index: int, origin: np.ndarray, distance: np.ndarray, surface: np.ndarray
    ) -> np.ndarray:
        """Mean linear radiance [H, W, 3] over spp jittered samples per pixel (+ denoising).

        Sample s of pixel p is lane p * k + s of a Dr.Jit wavefront (k samples per
        pass): its sub-pixel position comes from the sampler (seeded per frame and
        pass with an opaque seed, so no recompilation), its direction is the
        bilinear interpolation of the exact rays at the pixel's four corners,
        normalised (error O(pixel^2 x curvature of the ray field), far below a
        pixel; it only places anti-aliasing samples, distance uses the exact
        centre rays). Pixels with a corner outside the field of view keep the
        centre ray. Samples are summed per pixel with dr.block_sum.
        """
        mi, dr = self.mi, self.dr
        H, W = self.height, self.width
        n_pix = H * W
        if self._corner_rays is None:
            self._corner_setup()
        frame_seed = _seed32(self.seed, index, 0x5EED)
        R = self.T_world_camera(time_s)[:3, :3]
        # world-frame corner / centre rays: data arrays (not literals), one upload per frame
        cw = (self._corner_rays @ R.T).astype(np.float32)
        zw = (self._rays_cam.reshape(-1, 3) @ R.T).astype(np.float32)
        corners = mi.Vector3f(mi.Float(cw[:, 0].copy()), mi.Float(cw[:, 1].copy()), mi.Float(cw[:, 2].copy()))
        centres = mi.Vector3f(mi.Float(zw[:, 0].copy()), mi.Float(zw[:, 1].copy()), mi.Float(zw[:, 2].copy()))
        jitter_ok = mi.Bool(self._jitter_ok)
        o = (origin - self.origin).astype(np.float32)
        o_opaque = mi.Point3f(dr.opaque(mi.Float, float(o[0])), dr.opaque(mi.Float, float(o[1])), dr.opaque(mi.Float, float(o[2])))
        per_pass = max(1, min(self.spp, MAX_WAVEFRONT // max(1, n_pix)))
        acc = np.zeros((n_pix, 3), np.float64)
        acc_alb = np.zeros((n_pix, 3), np.float64)
        acc_hit = np.zeros(n_pix, np.float64)
        integrator = self.scene.integrator()
        sampler = mi.load_dict({"type": "independent"})
        done = 0
        pass_no = 0
        while done < self.spp:
            k = min(per_pass, self.spp - done)
            sampler.seed(dr.opaque(mi.UInt32, _seed32(frame_seed, pass_no)), k * n_pix)
            lane = dr.arange(mi.UInt32, k * n_pix)
            pix = lane // k
            y = pix // W
            x = pix - y * W
            c00 = y * (W + 1) + x
            j = sampler.next_2d()
            r00 = dr.gather(mi.Vector3f, corners, c00)
            r01 = dr.gather(mi.Vector3f, corners, c00 + 1)
            r10 = dr.gather(mi.Vector3f, corners, c00 + (W + 1))
            r11 = dr.gather(mi.Vector3f, corners, c00 + (W + 2))
            d = dr.lerp(dr.lerp(r00, r01, j.x), dr.lerp(r10, r11, j.x), j.y)
            d = dr.select(dr.gather(mi.Bool, jitter_ok, pix), dr.normalize(d), dr.gather(mi.Vector3f, centres, pix))
            ray = mi.Ray3f(o_opaque, d)
            L, _, _ = integrator.sample(self.scene, sampler, ray)
            si = self.scene.ray_intersect(ray)
            hit = si.is_valid()
            alb = si.bsdf(ray).eval_diffuse_reflectance(si, hit)
            L = dr.select(dr.isfinite(L.x) & dr.isfinite(L.y) & dr.isfinite(L.z), L, 0.0)
            hitf = dr.select(hit, 1.0, 0.0)
            # one kernel for everything: block_sum evaluates its input channel by
            # channel, which would otherwise re-run the path tracer per channel
            dr.eval(L, alb, hitf)
            Ls = dr.block_sum(L, k)
            As = dr.block_sum(alb, k)
            Hs = dr.block_sum(hitf, k)
            dr.eval(Ls, As, Hs)
            acc += np.array(Ls).reshape(3, n_pix).T
            acc_alb += np.array(As).reshape(3, n_pix).T
            acc_hit += np.array(Hs).reshape(n_pix)
            done += k
            pass_no += 1
        radiance = (acc / self.spp).reshape(H, W, 3)
        albedo = (acc_alb / self.spp).reshape(H, W, 3)
        coverage = (acc_hit / self.spp).reshape(H, W)
        # the un-denoised estimate and the denoiser's guides, for noise measurements and
        # for timing the denoiser on its own (benchmarks/bench_render.py)
        self.last_raw_radiance = radiance
        self.last_albedo, self.last_coverage = albedo, coverage
        if self.denoise and self.spp < 4096:
            radiance = denoise_demodulated(radiance, albedo, coverage, distance, surface)
        return radiance

    def _apply_sensor(self, enc: np.ndarray, index: int) -> np.ndarray:
        s = self.sensor
        if not s.active():
            return enc
        out = enc.astype(np.float64)
        if s.vignetting > 0:
            theta = np.arccos(np.clip(self._rays_cam[..., 2], -1.0, 1.0))
            tmax = float(getattr(self.camera, "theta_image", getattr(self.camera, "theta_max", np.pi)))
            gain = np.clip(1.0 - s.vignetting * (theta / tmax) ** 2, 0.0, 1.0)[..., None]
            out = srgb_encode(srgb_decode(out) * gain)  # a loss of irradiance: linear light
        if s.noise_sigma > 0:
            rng = np.random.default_rng(_seed32(self.seed, index, 0x0015E))
            out = out + rng.normal(0.0, s.noise_sigma, out.shape)
        out = np.clip(out, 0.0, 1.0)
        if s.jpeg_quality is not None:
            import cv2

            q = int(s.jpeg_quality)
            if not 1 <= q <= 100:
                raise ValueError(f"jpeg_quality must be in [1, 100], got {q}")
            img8 = np.round(out * 255).astype(np.uint8)[:, :, ::-1]
            ok, buf = cv2.imencode(".jpg", img8, [cv2.IMWRITE_JPEG_QUALITY, q])
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].astype(np.float64) / 255.0
        return np.where(self.valid[..., None], out, 0.0)


# ----------------------------------------------------------------------------- denoiser


def denoise_demodulated(
    radiance: np.ndarray,
    albedo: np.ndarray,
    coverage: np.ndarray,
    distance: np.ndarray,
    surface: np.ndarray,
    radius: int = 3,
    sigma_spatial: float = 2.0,
    sigma_distance: float = 0.02,
) -> np.ndarray:
    """Albedo-demodulated cross-bilateral filter (CPU, vectorised with torch).

    The noisy path-traced radiance L [H, W, 3] is divided by the pixel's albedo
    (the texture, which is noise-free), the remaining irradiance term is
    smoothed with weights exp(-|dp|^2 / 2 s_p^2) exp(-(dD / D)^2 / 2 s_D^2)
    restricted to the same surface, and multiplied back by the albedo: texture
    detail stays sharp, only the smooth illumination is filtered. Pixels not
    fully covered by geometry (sky, silhouettes) are left untouched.

    Inputs: radiance, albedo [H, W, 3]; coverage [H, W] (fraction of samples that
    hit geometry); distance [H, W] metres; surface [H, W] int (-1 = none).
    Returns the filtered radiance [H, W, 3] float64. Neighbours outside the
    image do not count (as if on another surface).

    One pass per tap of the (2 radius + 1)^2 window over shifted views of the
    padded maps, accumulating the weighted sum and the weight in float32: the
    memory stays O(H W) (the earlier unfold of all taps at once held 49 copies of
    the image and took 5-10x longer at 640x483).
    """
    H, W, _ = radiance.shape
    r = int(radius)
    full = (coverage >= 1.0 - 1e-6) & (surface >= 0) & (albedo.min(axis=2) > 1e-3)
    irr = np.where(full[..., None], radiance / np.maximum(albedo, 1e-3), 0.0)
    pad = torch.nn.functional.pad
    # padded maps [.., H + 2r, W + 2r]: outside the image a surface id (-3) that never
    # matches a pixel's own (>= 0 where filtered, -2 elsewhere)
    p_irr = pad(torch.from_numpy(np.ascontiguousarray(irr.transpose(2, 0, 1))).float()[None], (r,) * 4)[0]
    p_d = pad(torch.from_numpy(np.where(full, distance, 0.0)).float()[None, None], (r,) * 4)[0, 0]
    p_s = pad(torch.from_numpy(np.where(full, surface, -2).astype(np.float32))[None, None], (r,) * 4, value=-3.0)[0, 0]
    d_centre = p_d[r:r + H, r:r + W]
    s_centre = p_s[r:r + H, r:r + W]
    d0 = d_centre.clamp_min(1e-6)
    two_var = 2 * sigma_distance**2
    num = torch.zeros(3, H, W)
    den = torch.zeros(H, W)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            w_sp = float(np.exp(-(dx**2 + dy**2) / (2 * sigma_spatial**2)))
            rows, cols = slice(r + dy, r + dy + H), slice(r + dx, r + dx + W)
            w = torch.exp(-(((p_d[rows, cols] - d0) / d0) ** 2) / two_var)
            w.mul_(w_sp).mul_(p_s[rows, cols] == s_centre)
            num.addcmul_(p_irr[:, rows, cols], w)
            den.add_(w)
    filtered = num / den.clamp_min(1e-12)
    out = filtered.numpy().transpose(1, 2, 0).astype(np.float64) * albedo
    return np.where(full[..., None], out, radiance)
