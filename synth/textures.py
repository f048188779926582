"""Procedural, tileable, band-limited albedo textures (vectorised numpy, deterministic per seed).

Why band-limited: the renderer shoots about one ray per pixel and Mitsuba's bitmap lookup is
bilinear without mip-mapping, so texture detail finer than a pixel footprint aliases into
temporally unstable noise on distant surfaces, which would corrupt photometric
self-supervision.  Every texture is therefore synthesised and then low-pass filtered in the
Fourier domain of its (periodic) tile:

* the finest wavelength kept is ``MIN_WAVELENGTH_M`` = 4 cm physically (and never shorter than
  4 texels), i.e. the radial cutoff is ``cutoff_cycles = min(tile_m / 0.04, n / 4)`` cycles per
  tile; a raised-cosine taper from 0.6 to 1.0 of the cutoff avoids ringing and leaves no energy
  above the cutoff (the final fit into [0.01, 0.97] is affine, not a clip, so it keeps that);
* noise is fractal (multi-octave): random Fourier coefficients with amplitude ~ f^-beta; beta = 1
  (pink) gives equal energy per octave, beta > 1 (patches, stains) favours coarse scales, so
  near surfaces keep texture at every scale down to 4 cm for the photometric loss (a 4 cm feature
  spans ~7 px at 2 m with the WoodScape fisheye at 1280 px, k1 = 340 px/rad) while the amplitude of
  the finest octave, which is what aliases on far surfaces, stays a fraction of the total (about
  20 % of the energy of asphalt lies below 8 cm; regular patterns such as brick courses of 7.7 cm
  carry more).  Beyond ~7 m (1280 px) a pixel is wider than half the finest wavelength; the
  renderer's jittered samples per pixel do the remaining prefiltering;
* texel density stays modest (128-512 px per tile, about 4-16 mm per texel): asphalt 4 m / 512 px,
  sidewalk slabs, plaza pavers, concrete, grass, bricks, plaster, foliage 2 m / 256 px, siding 3 m,
  bark 1 m / 128 px, car paint 2 m / 128 px.  Window, door and sign textures are one object per
  tile (their quads map [0, 1]^2); their tile_m is nominal.

Tileability is exact: the noise is a Fourier series on the tile and the patterns (bricks,
slabs, windows) have an integer number of periods per tile.  Values are sRGB-encoded albedo
in [0, 1] as float32 [H, W, 3].  ``make_textures`` builds the whole set in well under 2 s.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np

MIN_WAVELENGTH_M = 0.04
TAPER_START = 0.6  # fraction of the cutoff where the raised-cosine roll-off begins
LOW, HIGH = 0.01, 0.97  # albedo range (sRGB-encoded) after the final affine fit


@dataclass(frozen=True)
class TextureSpec:
    tile_m: float     # physical size of one (square) tile
    size_px: int      # texels per tile side

    @property
    def cutoff_cycles(self) -> float:
        """Radial cutoff in cycles per tile (see module docstring)."""
        return min(self.tile_m / MIN_WAVELENGTH_M, self.size_px / 4.0)


@lru_cache(maxsize=32)
def _radial_frequency(n: int) -> np.ndarray:
    """|f| in cycles per tile on the rfft2 grid [n, n//2+1]."""
    fy = np.fft.fftfreq(n, 1.0 / n)[:, None]
    fx = np.fft.rfftfreq(n, 1.0 / n)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f.setflags(write=False)  # cached: shared between callers
    return f


@lru_cache(maxsize=64)
def lowpass_window(n: int, cutoff_cycles: float) -> np.ndarray:
    """Raised-cosine radial window [n, n//2+1]: 1 below TAPER_START*cutoff, 0 at and above cutoff."""
    f = _radial_frequency(n)
    x = np.clip((f - TAPER_START * cutoff_cycles) / ((1 - TAPER_START) * cutoff_cycles), 0.0, 1.0)
    window = 0.5 * (1.0 + np.cos(np.pi * x))
    window.setflags(write=False)  # cached: shared between callers
    return window


@lru_cache(maxsize=64)
def _fractal_amplitude(n: int, cutoff_cycles: float, beta: float, lowest_cycles: float) -> np.ndarray:
    f = _radial_frequency(n)
    amplitude = np.where(f >= lowest_cycles, np.maximum(f, 1e-9) ** (-beta), 0.0) * lowpass_window(n, cutoff_cycles)
    amplitude.setflags(write=False)
    return amplitude


def lowpass(image: np.ndarray, cutoff_cycles: float) -> np.ndarray:
    """Band-limit a periodic tile [n, n] or [n, n, C] (float) to `cutoff_cycles` per tile."""
    n = image.shape[0]
    window = lowpass_window(n, cutoff_cycles)
    if image.ndim == 3:
        window = window[..., None]
    spectrum = np.fft.rfft2(image, axes=(0, 1)) * window
    return np.fft.irfft2(spectrum, s=(n, n), axes=(0, 1))


def fractal_noise(rng: np.random.Generator, n: int, cutoff_cycles: float, beta: float = 1.0,
                  lowest_cycles: float = 1.0, channels: int = 1) -> np.ndarray:
    """Tileable band-limited fractal noise [n, n, channels], zero mean, unit std.

    Random complex Fourier coefficients with amplitude f^-beta for lowest_cycles <= f, tapered to 0
    at cutoff_cycles (a pink spectrum = equal energy per octave for beta = 1).
    """
    amplitude = _fractal_amplitude(n, float(cutoff_cycles), float(beta), float(lowest_cycles))
    shape = (channels,) + amplitude.shape
    coeff = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) * amplitude[None]
    field = np.fft.irfft2(coeff, s=(n, n), axes=(1, 2))
    field = np.moveaxis(field, 0, -1)
    std = field.std(axis=(0, 1), keepdims=True)
    return field / np.maximum(std, 1e-12)


def _smooth_pulse(distance: np.ndarray, half_width: float, softness: float) -> np.ndarray:
    """1 inside |distance| < half_width, 0 outside, with a smoothstep edge of `softness` (same units)."""
    x = np.clip((half_width - np.abs(distance)) / max(softness, 1e-9) + 0.5, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel-centre coordinates u (columns), v (rows) in [0, 1) of a tile."""
    c = (np.arange(n) + 0.5) / n
    return np.meshgrid(c, c, indexing="xy")


def _colour(base: np.ndarray, shade: np.ndarray) -> np.ndarray:
    """base [3] modulated by shade [n,n,1 or 3] (multiplicative around 1)."""
    return base[None, None, :] * shade


def _jitter(rng: np.random.Generator, rgb: tuple[float, float, float], amount: float = 0.06) -> np.ndarray:
    return np.clip(np.asarray(rgb) * (1.0 + amount * rng.standard_normal(3)), 0.02, 0.95)


# ----------------------------------------------------------------------------- generators
# Each generator: (rng, spec) -> [n, n, 3] float64 (before the final low-pass and clip).

def _asphalt(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    grain = fractal_noise(rng, n, cut, beta=0.6, lowest_cycles=4)
    patches = fractal_noise(rng, n, cut, beta=1.6)
    stones = np.maximum(fractal_noise(rng, n, cut, beta=0.3, lowest_cycles=20), 1.2) - 1.2
    shade = 1.0 + 0.10 * grain + 0.07 * patches + 0.25 * stones
    return _colour(_jitter(rng, (0.20, 0.20, 0.21), 0.08), shade)


def _slabs(rng, spec, slabs_per_tile: int, base, joint_m: float = 0.012):
    n, cut = spec.size_px, spec.cutoff_cycles
    u, v = _grid(n)
    pu, pv = (u * slabs_per_tile) % 1.0, (v * slabs_per_tile) % 1.0
    slab_m = spec.tile_m / slabs_per_tile
    du = np.minimum(pu, 1 - pu) * slab_m
    dv = np.minimum(pv, 1 - pv) * slab_m
    joint = np.maximum(_smooth_pulse(du, joint_m, 0.01), _smooth_pulse(dv, joint_m, 0.01))
    iu, iv = np.floor(u * slabs_per_tile).astype(int), np.floor(v * slabs_per_tile).astype(int)
    per_slab = 1.0 + 0.06 * rng.standard_normal((slabs_per_tile, slabs_per_tile))[iv, iu]
    noise = fractal_noise(rng, n, cut, beta=0.9, lowest_cycles=2)[..., 0]
    shade = per_slab * (1.0 + 0.08 * noise) * (1.0 - 0.35 * joint)
    return _colour(_jitter(rng, base, 0.05), shade[..., None])


def _sidewalk(rng, spec):
    return _slabs(rng, spec, 4, (0.55, 0.54, 0.52))


def _plaza(rng, spec):
    return _slabs(rng, spec, 8, (0.50, 0.46, 0.42), joint_m=0.008)


def _concrete(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    noise = fractal_noise(rng, n, cut, beta=1.0, lowest_cycles=1)
    fine = fractal_noise(rng, n, cut, beta=0.4, lowest_cycles=8)
    return _colour(_jitter(rng, (0.62, 0.61, 0.58), 0.04), 1.0 + 0.08 * noise + 0.05 * fine)


def _bricks(base):
    def make(rng, spec):
        n, cut = spec.size_px, spec.cutoff_cycles
        u, v = _grid(n)
        cols, rows = 8, 26           # 0.25 m x 0.077 m courses on a 2 m tile
        row = np.floor(v * rows)
        shift = 0.5 * (row % 2)
        pu = (u * cols + shift) % 1.0
        pv = (v * rows) % 1.0
        du = np.minimum(pu, 1 - pu) * spec.tile_m / cols
        dv = np.minimum(pv, 1 - pv) * spec.tile_m / rows
        mortar = np.maximum(_smooth_pulse(du, 0.006, 0.008), _smooth_pulse(dv, 0.006, 0.008))
        brick_id = (np.floor(u * cols + shift).astype(int) % cols) + cols * row.astype(int)
        tint = 1.0 + 0.10 * rng.standard_normal((cols * rows, 3))
        tint[:, 1:] = tint[:, :1] * (1 + 0.3 * (tint[:, 1:] - 1))  # mostly brightness variation
        noise = fractal_noise(rng, n, cut, beta=0.8, lowest_cycles=2)
        brick = _colour(_jitter(rng, base, 0.06), tint[brick_id] * (1 + 0.07 * noise))
        mortar_rgb = np.array([0.62, 0.60, 0.56])[None, None] * (1 + 0.05 * noise)
        return brick * (1 - mortar[..., None]) + mortar_rgb * mortar[..., None]
    return make


def _plaster(base):
    def make(rng, spec):
        n, cut = spec.size_px, spec.cutoff_cycles
        noise = fractal_noise(rng, n, cut, beta=1.2, lowest_cycles=1)
        fine = fractal_noise(rng, n, cut, beta=0.5, lowest_cycles=10)
        return _colour(_jitter(rng, base, 0.05), 1.0 + 0.05 * noise + 0.04 * fine)
    return make


def _siding(base):
    def make(rng, spec):  # horizontal wooden boards (residential houses), 20 boards per 3 m tile
        n, cut = spec.size_px, spec.cutoff_cycles
        u, v = _grid(n)
        boards = 20
        pv = (v * boards) % 1.0
        shadow = 1.0 - 0.25 * _smooth_pulse((1 - pv) * spec.tile_m / boards, 0.01, 0.015)
        grain = fractal_noise(rng, n, cut, beta=0.8, lowest_cycles=2)
        return _colour(_jitter(rng, base, 0.05), (shadow[..., None]) * (1 + 0.05 * grain))
    return make


def _roof_tiles(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    u, v = _grid(n)
    rows, cols = 10, 7
    row = np.floor(v * rows)
    pv = (v * rows) % 1.0
    pu = (u * cols + 0.5 * (row % 2)) % 1.0
    edge = _smooth_pulse((1 - pv) * spec.tile_m / rows, 0.012, 0.02)
    gap = _smooth_pulse(np.minimum(pu, 1 - pu) * spec.tile_m / cols, 0.006, 0.01)
    noise = fractal_noise(rng, n, cut, beta=1.0, lowest_cycles=2)
    shade = (1 - 0.3 * edge - 0.3 * gap) * (1 + 0.06 * noise[..., 0])
    return _colour(_jitter(rng, (0.45, 0.20, 0.14), 0.08), shade[..., None])


def _roof_flat(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    noise = fractal_noise(rng, n, cut, beta=0.5, lowest_cycles=4)
    return _colour(_jitter(rng, (0.38, 0.37, 0.36), 0.05), 1 + 0.12 * noise)


def _window(rng, spec):
    """One tile = one window: frame border, two sashes, a transom, glass brighter towards the top.

    Row 0 (v = 0) is the bottom of the window quad (its uv (0, 0) corner)."""
    n, cut = spec.size_px, spec.cutoff_cycles
    u, v = _grid(n)
    frame_w = 0.07
    border = 1 - (_smooth_pulse(u - 0.5, 0.5 - frame_w, 0.02) * _smooth_pulse(v - 0.5, 0.5 - frame_w, 0.02))
    mullion = _smooth_pulse(u - 0.5, 0.025, 0.02) * (v < 0.68) + _smooth_pulse(v - 0.68, 0.02, 0.02)
    frame = np.clip(border + mullion, 0, 1)
    glass_noise = fractal_noise(rng, n, cut, beta=1.5, lowest_cycles=1)[..., 0]
    glass = (0.12 + 0.10 * v + 0.03 * glass_noise)[..., None] * np.array([0.85, 0.95, 1.1])
    frame_rgb = _jitter(rng, (0.85, 0.84, 0.80), 0.04)[None, None]
    return glass * (1 - frame[..., None]) + frame_rgb * frame[..., None]


def _door(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    u, v = _grid(n)
    panel = _smooth_pulse(u - 0.5, 0.38, 0.03) * (_smooth_pulse(v - 0.27, 0.18, 0.03) + _smooth_pulse(v - 0.70, 0.20, 0.03))
    grain = fractal_noise(rng, n, cut, beta=0.9, lowest_cycles=2)
    base = _jitter(rng, (0.30, 0.18, 0.10), 0.15)
    return _colour(base, (1 - 0.25 * panel[..., None]) * (1 + 0.06 * grain))


def _foliage(base):
    def make(rng, spec):
        n, cut = spec.size_px, spec.cutoff_cycles
        clumps = fractal_noise(rng, n, cut, beta=0.8, lowest_cycles=3)
        leaves = fractal_noise(rng, n, cut, beta=0.2, lowest_cycles=15)
        light = np.tanh(0.8 * clumps[..., :1] + 0.6 * leaves[..., :1])
        hue = 1 + 0.08 * fractal_noise(rng, n, cut, beta=1.2, channels=3)
        return _colour(_jitter(rng, base, 0.06), (1 + 0.45 * light) * hue)
    return make


def _grass(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    blades = fractal_noise(rng, n, cut, beta=0.3, lowest_cycles=20)[..., :1]
    patches = fractal_noise(rng, n, cut, beta=1.5, lowest_cycles=1, channels=3)
    shade = (1 + 0.18 * blades) * (1 + 0.10 * patches)
    return _colour(_jitter(rng, (0.16, 0.30, 0.08), 0.06), shade)


def _bark(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    u, v = _grid(n)
    streaks = fractal_noise(rng, n, cut, beta=0.9, lowest_cycles=2)[..., 0]
    # stretch vertically: bark furrows run along the trunk (v); take a 1-D profile in u
    furrow = np.sin(2 * np.pi * (6 * u + 0.15 * streaks))
    shade = (1 + 0.18 * furrow + 0.08 * streaks)[..., None]
    return _colour(_jitter(rng, (0.28, 0.22, 0.16), 0.08), shade)


def _car_paint(base):
    def make(rng, spec):
        n, cut = spec.size_px, spec.cutoff_cycles
        noise = fractal_noise(rng, n, cut, beta=1.5, lowest_cycles=1)
        return _colour(_jitter(rng, base, 0.04), 1 + 0.04 * noise)
    return make


def _car_glass(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    u, v = _grid(n)
    noise = fractal_noise(rng, n, cut, beta=1.5, lowest_cycles=1)
    # a periodic top-to-bottom reflection gradient (tileable), darker in the middle of the tile
    gradient = 0.5 - 0.5 * np.cos(2 * np.pi * v)
    return (0.08 + 0.06 * gradient[..., None] + 0.02 * noise) * np.array([0.9, 1.0, 1.1])[None, None]


def _tyre(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    u, v = _grid(n)
    tread = _smooth_pulse(((u * 16) % 1.0) - 0.5, 0.15, 0.1)
    noise = fractal_noise(rng, n, cut, beta=0.8, lowest_cycles=2)
    return np.full((n, n, 3), 0.06) * (1 + 0.3 * tread[..., None] + 0.1 * noise)


def _marking(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    wear = fractal_noise(rng, n, cut, beta=1.0, lowest_cycles=2)
    fine = fractal_noise(rng, n, cut, beta=0.3, lowest_cycles=10)
    shade = np.clip(1 - 0.08 * np.maximum(wear, 0) - 0.05 * fine, 0.5, 1.2)
    return _colour(np.array([0.80, 0.80, 0.77]), shade)


def _metal(rng, spec):
    n, cut = spec.size_px, spec.cutoff_cycles
    noise = fractal_noise(rng, n, cut, beta=1.2, lowest_cycles=1)
    return _colour(_jitter(rng, (0.42, 0.43, 0.44), 0.05), 1 + 0.06 * noise)


def _sign(rng, spec):
    """Round red-bordered sign on white (tile = the sign plate)."""
    n, cut = spec.size_px, spec.cutoff_cycles
    u, v = _grid(n)
    r = np.hypot(u - 0.5, v - 0.5)
    ring = _smooth_pulse(r - 0.40, 0.07, 0.02)
    bar = _smooth_pulse(v - 0.5, 0.07, 0.02) * _smooth_pulse(u - 0.5, 0.25, 0.02)
    white = np.array([0.85, 0.85, 0.85])
    red = np.array([0.70, 0.06, 0.05])
    grey = np.array([0.45, 0.45, 0.46])
    inside = (r < 0.47).astype(float)
    inside = lowpass(inside, cut)
    img = white[None, None] * (1 - ring[..., None]) + red[None, None] * ring[..., None]
    img = img * (1 - bar[..., None]) + red[None, None] * bar[..., None]
    return img * inside[..., None] + grey[None, None] * (1 - inside[..., None])


def _checker(rng, spec):
    """Analytic validation texture: 8x8 smooth checkerboard plus fractal noise."""
    n, cut = spec.size_px, spec.cutoff_cycles
    u, v = _grid(n)
    # shifted by half a check so that the tile border runs through check centres, not edges
    check = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * (4 * u + 0.25)) * np.sin(2 * np.pi * (4 * v + 0.25)))
    noise = fractal_noise(rng, n, cut, beta=1.0, lowest_cycles=1)
    return (0.25 + 0.45 * check)[..., None] * np.ones(3) * (1 + 0.15 * noise)


Generator = Callable[[np.random.Generator, TextureSpec], np.ndarray]

FACADE_TEXTURES = ("brick_red", "brick_yellow", "plaster_white", "plaster_ochre", "plaster_grey", "siding_blue", "siding_white")
CAR_PAINTS = ("paint_red", "paint_blue", "paint_silver", "paint_black", "paint_white", "paint_green")

CATALOGUE: dict[str, tuple[TextureSpec, Generator]] = {
    "asphalt": (TextureSpec(4.0, 512), _asphalt),
    "marking": (TextureSpec(1.0, 128), _marking),
    "sidewalk": (TextureSpec(2.0, 256), _sidewalk),
    "plaza": (TextureSpec(2.0, 256), _plaza),
    "concrete": (TextureSpec(2.0, 256), _concrete),
    "grass": (TextureSpec(2.0, 256), _grass),
    "brick_red": (TextureSpec(2.0, 256), _bricks((0.50, 0.22, 0.15))),
    "brick_yellow": (TextureSpec(2.0, 256), _bricks((0.70, 0.58, 0.38))),
    "plaster_white": (TextureSpec(2.0, 256), _plaster((0.80, 0.78, 0.72))),
    "plaster_ochre": (TextureSpec(2.0, 256), _plaster((0.72, 0.56, 0.34))),
    "plaster_grey": (TextureSpec(2.0, 256), _plaster((0.55, 0.56, 0.57))),
    "siding_blue": (TextureSpec(3.0, 256), _siding((0.42, 0.52, 0.62))),
    "siding_white": (TextureSpec(3.0, 256), _siding((0.80, 0.80, 0.76))),
    "roof_tiles": (TextureSpec(2.0, 256), _roof_tiles),
    "roof_flat": (TextureSpec(4.0, 256), _roof_flat),
    "window": (TextureSpec(1.5, 128), _window),
    "door": (TextureSpec(2.0, 128), _door),
    "foliage": (TextureSpec(2.0, 256), _foliage((0.16, 0.28, 0.09))),
    "foliage_dark": (TextureSpec(2.0, 256), _foliage((0.10, 0.20, 0.08))),
    "hedge": (TextureSpec(2.0, 256), _foliage((0.12, 0.24, 0.07))),
    "bark": (TextureSpec(1.0, 128), _bark),
    "paint_red": (TextureSpec(2.0, 128), _car_paint((0.55, 0.05, 0.05))),
    "paint_blue": (TextureSpec(2.0, 128), _car_paint((0.08, 0.15, 0.45))),
    "paint_silver": (TextureSpec(2.0, 128), _car_paint((0.60, 0.61, 0.62))),
    "paint_black": (TextureSpec(2.0, 128), _car_paint((0.05, 0.05, 0.06))),
    "paint_white": (TextureSpec(2.0, 128), _car_paint((0.85, 0.85, 0.84))),
    "paint_green": (TextureSpec(2.0, 128), _car_paint((0.10, 0.30, 0.18))),
    "car_glass": (TextureSpec(2.0, 128), _car_glass),
    "tyre": (TextureSpec(2.0, 128), _tyre),
    "metal": (TextureSpec(2.0, 128), _metal),
    "sign": (TextureSpec(0.6, 128), _sign),
    "checker": (TextureSpec(2.0, 256), _checker),
}


def make_texture(name: str, rng: np.random.Generator) -> np.ndarray:
    """One texture [n, n, 3] float32 in [0, 1], band-limited to its spec's cutoff."""
    if name not in CATALOGUE:
        raise KeyError(f"unknown texture {name!r}; known: {sorted(CATALOGUE)}")
    spec, generator = CATALOGUE[name]
    image = lowpass(generator(rng, spec), spec.cutoff_cycles)
    # fit into [LOW, HIGH] with an affine map towards the mean (keeps the spectrum band-limited,
    # unlike clipping); the final clip only guards rounding
    mean = image.mean(axis=(0, 1), keepdims=True)
    lo, hi = image.min(), image.max()
    scale = 1.0
    if hi > HIGH:
        scale = min(scale, float(np.min((HIGH - mean) / np.maximum(image.max(axis=(0, 1), keepdims=True) - mean, 1e-9))))
    if lo < LOW:
        scale = min(scale, float(np.min((mean - LOW) / np.maximum(mean - image.min(axis=(0, 1), keepdims=True), 1e-9))))
    image = mean + scale * (image - mean)
    return np.clip(image, 0.0, 1.0).astype(np.float32)


def make_textures(rng: np.random.Generator, names: tuple[str, ...] | list[str] | None = None
                  ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Textures and their tile sizes (metres) for `names` (default: the whole catalogue).

    Each texture draws from its own child generator (spawned in catalogue order), so the set is
    deterministic per rng state and one texture does not change when another is added.
    """
    keys = list(CATALOGUE) if names is None else list(names)
    children = dict(zip(CATALOGUE, rng.spawn(len(CATALOGUE))))
    textures = {k: make_texture(k, children[k]) for k in keys}
    tiles = {k: CATALOGUE[k][0].tile_m for k in keys}
    return textures, tiles
