"""Central fisheye models beside WoodScape's polynomial: Kannala-Brandt, unified (Mei), extended unified, double sphere.

Each maps a camera-frame point X = (x, y, z) to normalised coordinates (mx, my) and then
to pixels u = fx mx + cx, v = fy my + cy (pixel centres on integers, CONVENTIONS.md),
behind the same interface as fdn.geometry.camera.FisheyeCamera (project, rays,
pixel_rays, resized, cropped, field of view, extrinsic):

* :class:`KannalaBrandtCamera` (Kannala & Brandt 2006; OpenCV's ``cv2.fisheye``):
  theta = atan2(r, z), r = |(x, y)|, d(theta) = theta (1 + k1 theta^2 + k2 theta^4 +
  k3 theta^6 + k4 theta^8), (mx, my) = d (x, y) / r;
* :class:`UnifiedCamera` (Mei & Rives 2007, KITTI-360's side cameras): (mx, my) =
  (x, y) / (z + xi |X|), then optional radial-tangential distortion (k1, k2, p1, p2);
* :class:`ExtendedUnifiedCamera` (Khomutenko et al. 2016): (mx, my) = (x, y) /
  (alpha rho + (1 - alpha) z), rho = sqrt(beta (x^2 + y^2) + z^2);
* :class:`DoubleSphereCamera` (Usenko et al. 2018): d1 = |X|, d2 = |(x, y, xi d1 + z)|,
  (mx, my) = (x, y) / (alpha d2 + (1 - alpha) (xi d1 + z)).

Unprojection is each paper's closed form (Kannala-Brandt: Newton on d(theta); Mei with
distortion: the distortion inverted by fixed-point iteration, as OpenCV's
undistortPoints does, then the closed form). A point projects validly where the model is
defined (the conditions of Usenko et al. 2018, Sec. 3), where its incidence angle is at
most ``theta_max`` (the first angle at which the model's radius stops growing or its
domain ends) and where it lands in the image. Resizing by (sx, sy) is exact for all of
them: fx' = sx fx, cx' = sx (cx + 0.5) - 0.5; a crop moves the principal point.

Calibrations are the WoodScape JSON layout with ``intrinsic.model`` naming the model
(:meth:`CentralCamera.from_dict`, :meth:`CentralCamera.to_woodscape`); OpenCV's and
KITTI-360's files are read by fdn.sources.calibration.
"""

from __future__ import annotations

import math
import os
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from fdn.geometry.camera import CalibrationError, CameraModel, Extrinsic, _field, _mapping_field, _number, _source_name

__all__ = ["CENTRAL_MODELS", "CentralCamera", "DoubleSphereCamera", "ExtendedUnifiedCamera", "KannalaBrandtCamera",
           "UnifiedCamera", "fit_kannala_brandt", "on_image_of"]

_TINY = 1e-30
_SCAN = 4097  # samples of [0, pi] when theta_max is searched


class CentralCamera(Extrinsic, CameraModel):
    """A central camera model u = fx mx(X) + cx, v = fy my(X) + cy (see the module docstring).

    Subclasses give ``MODEL`` (the calibration's ``intrinsic.model``), ``PARAMS`` (their
    parameter names, in order), :meth:`_normalised` and :meth:`_unit_ray`.
    """

    MODEL = ""
    PARAMS: tuple[str, ...] = ()
    DEFAULTS: dict[str, float] = {}

    def __init__(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                 params: Mapping[str, float] | Sequence[float] = (), *, quaternion: Sequence[float] | None = None,
                 translation: Sequence[float] | None = None, name: str = "",
                 source: str | os.PathLike | None = None) -> None:  # fmt: skip
        CameraModel.__init__(self)
        self.source = _source_name(source)
        src = self.source
        for fname, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0 or int(value) != value:
                raise CalibrationError(f"{src}: field 'intrinsic.{fname}' must be a positive integer, got {value!r}")
        self.width, self.height = int(width), int(height)
        for fname, value in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
            if not math.isfinite(float(value)):
                raise CalibrationError(f"{src}: field 'intrinsic.{fname}' must be finite, got {value!r}")
        if fx <= 0 or fy <= 0:
            raise CalibrationError(f"{src}: fields 'intrinsic.fx', 'intrinsic.fy' must be positive, got {fx!r}, {fy!r}")
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        values = dict(params) if isinstance(params, Mapping) else dict(zip(self.PARAMS, params))
        unknown = sorted(set(values) - set(self.PARAMS))
        if unknown:
            raise CalibrationError(f"{src}: field 'intrinsic.{unknown[0]}' is not a parameter of {self.MODEL} "
                                   f"(parameters: {', '.join(self.PARAMS)})")  # fmt: skip
        self.params: dict[str, float] = {}
        for p in self.PARAMS:
            value = values.get(p, self.DEFAULTS.get(p))
            if value is None:
                raise CalibrationError(f"{src}: missing field 'intrinsic.{p}' ({self.MODEL})")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise CalibrationError(f"{src}: field 'intrinsic.{p}' must be a finite number, got {value!r}")
            self.params[p] = float(value)
        self._check_params()
        self.name = str(name)
        self._set_extrinsic(quaternion, translation, src)
        self.theta_max = self._theta_max()
        self.theta_image = self._theta_image()
        # the figures fdn camera / fdn doctor print (fdn.geometry.camera_info), in pixels of the x axis
        self.rho_limit = float(self.rho_numpy(self.theta_max))
        dx = max(abs(-0.5 - self.cx), abs(self.width - 0.5 - self.cx))
        dy = max(abs(-0.5 - self.cy), abs(self.height - 0.5 - self.cy)) * self.fx / self.fy
        self.image_radius = float(math.hypot(dx, dy))

    # -- the model (subclasses) -------------------------------------------------
    def _check_params(self) -> None:
        """CalibrationError naming the field of a parameter out of the model's range."""

    def _normalised(self, x: Tensor, y: Tensor, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Camera-frame coordinates -> normalised (mx, my) and the model's domain [...] (bool)."""
        raise NotImplementedError

    def _unit_ray(self, mx: Tensor, my: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised coordinates -> unit rays [..., 3] and the model's domain [...] (bool)."""
        raise NotImplementedError

    # -- projection -------------------------------------------------------------
    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Camera-frame points [..., 3] -> uv [..., 2], valid [...] (domain, theta <= theta_max, in the image)."""
        x, y, z = points.unbind(-1)
        mx, my, ok = self._normalised(x, y, z)
        uv = torch.stack([self.fx * mx + self.cx, self.fy * my + self.cy], dim=-1)
        theta = torch.atan2(torch.sqrt((x * x + y * y).clamp_min(_TINY)), z)
        nonzero = (x * x + y * y + z * z) > _TINY
        valid = ok & nonzero & (theta <= self.theta_max) & self.in_image(uv) & torch.isfinite(uv).all(dim=-1)
        return uv, valid

    def rays(self, uv: Tensor) -> tuple[Tensor, Tensor]:
        """Unit rays [..., 3] of pixel coordinates uv [..., 2]; valid inside the domain and theta <= theta_max."""
        mx = (uv[..., 0] - self.cx) / self.fx
        my = (uv[..., 1] - self.cy) / self.fy
        directions, ok = self._unit_ray(mx, my)
        theta = torch.arccos(directions[..., 2].clamp(-1.0, 1.0))
        valid = ok & (theta <= self.theta_max + 1e-9) & torch.isfinite(directions).all(dim=-1)
        return torch.where(valid[..., None], directions, torch.zeros_like(directions)), valid

    def _pixel_rays_numpy(self) -> tuple[np.ndarray, np.ndarray]:
        uv = torch.from_numpy(self.pixel_grid())
        directions, valid = self.rays(uv)
        return directions.numpy(), valid.numpy()

    def pixel_theta(self) -> np.ndarray:
        """Incidence angle [H, W] (radians, float64) of every pixel centre."""
        directions, _ = self.pixel_rays(dtype=torch.float64)
        return np.arccos(np.clip(directions[..., 2].numpy(), -1.0, 1.0))

    # -- field of view ------------------------------------------------------------
    def radius_of_theta(self, theta: np.ndarray | float) -> np.ndarray:
        """Normalised image radius |(mx, my)| of the direction (sin theta, 0, cos theta), float64 (NaN outside the domain)."""
        t = torch.as_tensor(np.asarray(theta, dtype=np.float64))
        mx, my, ok = self._normalised(torch.sin(t), torch.zeros_like(t), torch.cos(t))
        r = torch.hypot(mx, my)
        return torch.where(ok, r, torch.full_like(r, math.nan)).numpy()

    @property
    def aspect_ratio(self) -> float:
        """fy / fx: how much taller than wide a pixel's footprint is (WoodScape's aspect_ratio)."""
        return self.fy / self.fx

    def rho_numpy(self, theta: np.ndarray | float) -> np.ndarray:
        """Image radius in pixels (x axis) of the incidence angle theta: fx |(mx, my)| (NaN outside the domain)."""
        return self.fx * self.radius_of_theta(theta)

    def _theta_max(self) -> float:
        """The first angle in (0, pi] where the model's domain ends or its radius stops growing (else pi)."""
        grid = np.linspace(0.0, math.pi, _SCAN)
        r = self.radius_of_theta(grid)
        good = np.isfinite(r[1:]) & (np.diff(r) > 0) & np.isfinite(r[:-1])
        bad = np.nonzero(~good)[0]
        if bad.size == 0:
            return math.pi
        lo, hi = grid[bad[0]], grid[bad[0] + 1]

        def fine(t: float) -> bool:
            a, b = self.radius_of_theta(np.array([t - 1e-9, t]))
            return bool(np.isfinite(a) and np.isfinite(b) and b > a)

        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if fine(mid) else (lo, mid)
        return float(lo)

    def _theta_image(self) -> float:
        """The largest incidence angle the image shows (its farthest corner's, at most theta_max)."""
        corners = torch.tensor([[-0.5, -0.5], [self.width - 0.5, -0.5], [-0.5, self.height - 0.5],
                                [self.width - 0.5, self.height - 0.5]], dtype=torch.float64)  # fmt: skip
        directions, valid = self.rays(corners)
        if not bool(valid.all()):
            return self.theta_max
        return float(torch.arccos(directions[:, 2].clamp(-1, 1)).max())

    def fov_degrees(self) -> dict[str, float]:
        """Horizontal, vertical and diagonal field of view (degrees) through the principal point."""

        def angle(u: float, v: float) -> float:
            d, ok = self.rays(torch.tensor([[u, v]], dtype=torch.float64))
            return math.degrees(float(torch.arccos(d[0, 2].clamp(-1, 1)))) if bool(ok[0]) else math.degrees(self.theta_max)

        return {
            "horizontal": angle(-0.5, self.cy) + angle(self.width - 0.5, self.cy),
            "vertical": angle(self.cx, -0.5) + angle(self.cx, self.height - 0.5),
            "diagonal": 2 * math.degrees(self.theta_image),
        }

    # -- exact image transforms ------------------------------------------------------
    def _copy(self, **changes: Any) -> "CentralCamera":
        args: dict[str, Any] = dict(width=self.width, height=self.height, fx=self.fx, fy=self.fy, cx=self.cx,
                                    cy=self.cy, params=dict(self.params), quaternion=self._quaternion,
                                    translation=self._translation, name=self.name, source=self.source)  # fmt: skip
        args.update(changes)
        return type(self)(**args)

    def resized(self, width: int, height: int) -> "CentralCamera":
        """The image resized to (width, height): fx' = sx fx, cx' = sx (cx + 0.5) - 0.5 (and y alike)."""
        width, height = self._check_size(width, height)
        sx, sy = width / self.width, height / self.height
        return self._copy(width=width, height=height, fx=sx * self.fx, fy=sy * self.fy,
                          cx=sx * (self.cx + 0.5) - 0.5, cy=sy * (self.cy + 0.5) - 0.5)  # fmt: skip

    def cropped(self, x0: int, y0: int, width: int, height: int) -> "CentralCamera":
        """The crop [x0, x0 + width) x [y0, y0 + height): cx' = cx - x0, cy' = cy - y0."""
        self._check_crop(x0, y0, width, height)
        return self._copy(width=int(width), height=int(height), cx=self.cx - x0, cy=self.cy - y0)

    # -- calibration files ------------------------------------------------------------
    def to_woodscape(self) -> dict[str, Any]:
        """The calibration in the WoodScape JSON layout, ``intrinsic.model`` naming the model (round-trips)."""
        out: dict[str, Any] = {}
        if self._quaternion is not None:
            out["extrinsic"] = {"quaternion": list(self._quaternion), "translation": list(self._translation)}
        out["intrinsic"] = {"model": self.MODEL, "width": float(self.width), "height": float(self.height),
                            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, **self.params}  # fmt: skip
        out["name"] = self.name
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str | os.PathLike | None = None) -> "CentralCamera":
        """A WoodScape-layout calibration dict whose ``intrinsic.model`` is one of :data:`CENTRAL_MODELS`."""
        src = _source_name(source)
        intrinsic = _mapping_field(data, "intrinsic", src)  # a list: "must be an object", not "model is None"
        model = intrinsic.get("model")
        if model not in CENTRAL_MODELS:
            raise CalibrationError(f"{src}: field 'intrinsic.model' is {model!r}; the models are radial_poly, "
                                   f"{', '.join(CENTRAL_MODELS)}")  # fmt: skip
        kind = CENTRAL_MODELS[model]
        numbers = {k: _number(intrinsic, k, src, "intrinsic.") for k in ("width", "height", "fx", "fy", "cx", "cy")}
        params = {p: _number(intrinsic, p, src, "intrinsic.") for p in kind.PARAMS if p in intrinsic or p not in kind.DEFAULTS}
        extra = sorted(set(intrinsic) - {"model", "width", "height", "fx", "fy", "cx", "cy", *kind.PARAMS})
        if extra:
            raise CalibrationError(f"{src}: field 'intrinsic.{extra[0]}' is not a parameter of {model} "
                                   f"(parameters: {', '.join(kind.PARAMS)})")  # fmt: skip
        quaternion = translation = None
        if "extrinsic" in data:
            extrinsic = _mapping_field(data, "extrinsic", src)
            quaternion = _field(extrinsic, "quaternion", src, "extrinsic.")
            translation = _field(extrinsic, "translation", src, "extrinsic.")
        return kind(numbers["width"], numbers["height"], numbers["fx"], numbers["fy"], numbers["cx"], numbers["cy"],
                    params, quaternion=quaternion, translation=translation, name=str(data.get("name", "")),
                    source=source)  # fmt: skip

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v:.4g}" for k, v in self.params.items())
        return (f"{type(self).__name__}({self.name or 'unnamed'} {self.width}x{self.height}, fx={self.fx:.4g}, "
                f"fy={self.fy:.4g}, cx={self.cx:.3f}, cy={self.cy:.3f}, {params}, "
                f"theta_image={math.degrees(self.theta_image):.1f} deg)")  # fmt: skip

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CentralCamera):
            return NotImplemented
        return type(self) is type(other) and self.to_woodscape() == other.to_woodscape()

    __hash__ = None  # type: ignore[assignment]


def _visible_w(alpha: float) -> float:
    """Usenko et al. (2018), Eq. (13) / (44): w = alpha / (1 - alpha) for alpha <= 0.5, else (1 - alpha) / alpha."""
    return alpha / (1.0 - alpha) if alpha <= 0.5 else (1.0 - alpha) / alpha


class KannalaBrandtCamera(CentralCamera):
    """Kannala-Brandt with four coefficients (OpenCV ``cv2.fisheye``): d(theta) = theta (1 + k1 theta^2 + ... + k4 theta^8)."""

    MODEL = "kannala_brandt"
    PARAMS = ("k1", "k2", "k3", "k4")

    def _d(self, theta: Tensor) -> Tensor:
        k1, k2, k3, k4 = (self.params[k] for k in self.PARAMS)
        t2 = theta * theta
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _dd(self, theta: Tensor) -> Tensor:
        k1, k2, k3, k4 = (self.params[k] for k in self.PARAMS)
        t2 = theta * theta
        return 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    def _normalised(self, x: Tensor, y: Tensor, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        r = torch.sqrt((x * x + y * y).clamp_min(_TINY))
        theta = torch.atan2(r, z)
        scale = self._d(theta) / r  # -> 1 / z on the optical axis
        return scale * x, scale * y, torch.ones_like(x, dtype=torch.bool)

    def _unit_ray(self, mx: Tensor, my: Tensor) -> tuple[Tensor, Tensor]:
        rd = torch.sqrt((mx * mx + my * my).clamp_min(_TINY))
        limit = getattr(self, "theta_max", math.pi)
        theta = rd.clamp(max=limit)
        for _ in range(12):  # Newton on d(theta) = rd, from theta = rd (d(theta) ~ theta near the axis)
            theta = (theta - (self._d(theta) - rd) / self._dd(theta).clamp_min(1e-12)).clamp(0.0, limit)
        ok = (self._d(theta) - rd).abs() <= 1e-9 * (1.0 + rd)
        sin_over_r = torch.sin(theta) / rd
        return torch.stack([sin_over_r * mx, sin_over_r * my, torch.cos(theta)], dim=-1), ok


class UnifiedCamera(CentralCamera):
    """The unified camera model of Mei & Rives (2007) with xi and radial-tangential distortion (k1, k2, p1, p2).

    fx, fy are Mei's gamma1, gamma2 and cx, cy his u0, v0 (KITTI-360's projection_parameters).
    """

    MODEL = "unified"
    PARAMS = ("xi", "k1", "k2", "p1", "p2")
    DEFAULTS = {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}

    def _check_params(self) -> None:
        if self.params["xi"] < 0:
            raise CalibrationError(f"{self.source}: field 'intrinsic.xi' must be >= 0, got {self.params['xi']!r}")

    @property
    def _distorted(self) -> bool:
        return any(self.params[k] != 0.0 for k in ("k1", "k2", "p1", "p2"))

    def _distort(self, mx: Tensor, my: Tensor) -> tuple[Tensor, Tensor]:
        k1, k2, p1, p2 = (self.params[k] for k in ("k1", "k2", "p1", "p2"))
        r2 = mx * mx + my * my
        radial = 1.0 + r2 * (k1 + r2 * k2)
        return (mx * radial + 2 * p1 * mx * my + p2 * (r2 + 2 * mx * mx),
                my * radial + p1 * (r2 + 2 * my * my) + 2 * p2 * mx * my)  # fmt: skip

    def _normalised(self, x: Tensor, y: Tensor, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        xi = self.params["xi"]
        d = torch.sqrt(x * x + y * y + z * z)
        den = z + xi * d
        ok = (den > 0) & (z > -_visible_w(xi / (1.0 + xi)) * d)
        den = torch.where(ok, den, torch.ones_like(den))
        mx, my = x / den, y / den
        if self._distorted:
            mx, my = self._distort(mx, my)
        return mx, my, ok

    def _unit_ray(self, mx: Tensor, my: Tensor) -> tuple[Tensor, Tensor]:
        xi = self.params["xi"]
        if self._distorted:  # invert the distortion by fixed-point iteration (OpenCV's undistortPoints)
            ux, uy = mx, my
            for _ in range(30):
                dx, dy = self._distort(ux, uy)
                ux, uy = ux - (dx - mx), uy - (dy - my)
            dx, dy = self._distort(ux, uy)
            ok_d = ((dx - mx).abs() + (dy - my).abs()) <= 1e-9
            mx, my = ux, uy
        else:
            ok_d = torch.ones_like(mx, dtype=torch.bool)
        r2 = mx * mx + my * my
        disc = 1.0 + (1.0 - xi * xi) * r2
        ok = ok_d & (disc >= 0)
        factor = (xi + torch.sqrt(disc.clamp_min(0.0))) / (1.0 + r2)
        ray = torch.stack([factor * mx, factor * my, factor - xi], dim=-1)
        return ray / ray.norm(dim=-1, keepdim=True).clamp_min(_TINY), ok


class ExtendedUnifiedCamera(CentralCamera):
    """The extended unified camera model (Khomutenko et al. 2016): alpha in [0, 1], beta > 0."""

    MODEL = "eucm"
    PARAMS = ("alpha", "beta")

    def _check_params(self) -> None:
        a, b = self.params["alpha"], self.params["beta"]
        if not 0.0 <= a <= 1.0:
            raise CalibrationError(f"{self.source}: field 'intrinsic.alpha' must lie in [0, 1], got {a!r}")
        if not b > 0:
            raise CalibrationError(f"{self.source}: field 'intrinsic.beta' must be positive, got {b!r}")

    def _normalised(self, x: Tensor, y: Tensor, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        a, b = self.params["alpha"], self.params["beta"]
        rho = torch.sqrt(b * (x * x + y * y) + z * z)
        den = a * rho + (1.0 - a) * z
        ok = (den > 0) & (z > -_visible_w(a) * rho) if a < 1.0 else den > 0
        den = torch.where(ok, den, torch.ones_like(den))
        return x / den, y / den, ok

    def _unit_ray(self, mx: Tensor, my: Tensor) -> tuple[Tensor, Tensor]:
        a, b = self.params["alpha"], self.params["beta"]
        r2 = mx * mx + my * my
        disc = 1.0 - (2 * a - 1.0) * b * r2
        ok = disc >= 0
        mz = (1.0 - b * a * a * r2) / (a * torch.sqrt(disc.clamp_min(0.0)) + (1.0 - a))
        ray = torch.stack([mx, my, mz], dim=-1)
        return ray / ray.norm(dim=-1, keepdim=True).clamp_min(_TINY), ok


class DoubleSphereCamera(CentralCamera):
    """The double sphere model (Usenko et al. 2018): xi, alpha in [0, 1]."""

    MODEL = "double_sphere"
    PARAMS = ("xi", "alpha")

    def _check_params(self) -> None:
        a = self.params["alpha"]
        if not 0.0 <= a <= 1.0:
            raise CalibrationError(f"{self.source}: field 'intrinsic.alpha' must lie in [0, 1], got {a!r}")

    def _normalised(self, x: Tensor, y: Tensor, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        xi, a = self.params["xi"], self.params["alpha"]
        d1 = torch.sqrt(x * x + y * y + z * z)
        zs = xi * d1 + z
        d2 = torch.sqrt(x * x + y * y + zs * zs)
        den = a * d2 + (1.0 - a) * zs
        w1 = _visible_w(a) if a < 1.0 else 0.0
        w2 = (w1 + xi) / math.sqrt(2 * w1 * xi + xi * xi + 1.0)
        ok = (den > 0) & (z > -w2 * d1)
        den = torch.where(ok, den, torch.ones_like(den))
        return x / den, y / den, ok

    def _unit_ray(self, mx: Tensor, my: Tensor) -> tuple[Tensor, Tensor]:
        xi, a = self.params["xi"], self.params["alpha"]
        r2 = mx * mx + my * my
        disc = 1.0 - (2 * a - 1.0) * r2
        mz = (1.0 - a * a * r2) / (a * torch.sqrt(disc.clamp_min(0.0)) + 1.0 - a)
        disc2 = mz * mz + (1.0 - xi * xi) * r2
        ok = (disc >= 0) & (disc2 >= 0)
        factor = (mz * xi + torch.sqrt(disc2.clamp_min(0.0))) / (mz * mz + r2)
        ray = torch.stack([factor * mx, factor * my, factor * mz - xi], dim=-1)
        return ray / ray.norm(dim=-1, keepdim=True).clamp_min(_TINY), ok


#: intrinsic.model -> class.
CENTRAL_MODELS: dict[str, type[CentralCamera]] = {
    c.MODEL: c for c in (KannalaBrandtCamera, UnifiedCamera, ExtendedUnifiedCamera, DoubleSphereCamera)
}


def fit_kannala_brandt(camera: Any, samples: int = 4096) -> tuple[KannalaBrandtCamera, dict[str, float]]:
    """The Kannala-Brandt camera closest to a WoodScape polynomial camera, and how close it is.

    WoodScape's rho(theta) (pixels) is fitted by fx d(theta) = fx theta + a1 theta^3 + ... +
    a4 theta^9, linear least squares over theta in [0, theta_image] (the angles the image
    shows), k_i = a_i / fx; fy = fx aspect_ratio, the same principal point and extrinsic.
    Returns (camera, residuals): the largest radius error over those angles (pixels),
    and, over every valid pixel of both models, the largest and the median angle between
    the two cameras' rays (degrees) and the largest reprojection error (pixels).
    """
    theta = np.linspace(0.0, camera.theta_image, samples)
    rho = camera.rho_numpy(theta)
    A = np.stack([theta, theta**3, theta**5, theta**7, theta**9], axis=1)
    coeffs, *_ = np.linalg.lstsq(A, rho, rcond=None)
    fx = float(coeffs[0])
    kb = KannalaBrandtCamera(camera.width, camera.height, fx, fx * camera.aspect_ratio, camera.cx, camera.cy,
                             tuple(float(a / fx) for a in coeffs[1:]), quaternion=camera._quaternion,
                             translation=camera._translation, name=f"{camera.name} (Kannala-Brandt fit)".strip(),
                             source=camera.source)  # fmt: skip
    radius_error = float(np.abs(A @ coeffs - rho).max())
    rays_w, valid_w = camera.pixel_rays(dtype=torch.float64)
    rays_k, valid_k = kb.pixel_rays(dtype=torch.float64)
    both = (valid_w & valid_k).numpy()
    cos = np.clip((rays_w.numpy() * rays_k.numpy()).sum(-1), -1.0, 1.0)[both]
    angle = np.degrees(np.arccos(cos))
    uv, ok = kb.project(rays_w[valid_w])
    grid = torch.from_numpy(camera.pixel_grid())[valid_w]
    reprojection = (uv - grid).norm(dim=-1)[ok].numpy()
    return kb, {"radius_error_px": radius_error, "ray_angle_max_deg": float(angle.max()),
                "ray_angle_median_deg": float(np.median(angle)), "reprojection_max_px": float(reprojection.max()),
                "pixels_compared": int(both.sum()), "pixels_valid_in_fit": int(ok.sum())}  # fmt: skip


def on_image_of(kind: type[CentralCamera], params: Mapping[str, float] | Sequence[float], camera: Any,
                corner_theta_deg: float = 100.0, name: str = "") -> CentralCamera:  # fmt: skip
    """A ``kind`` camera on ``camera``'s image (size, principal point) and extrinsic, its focal length
    (fx = fy) set so that the image's farthest corner sees ``corner_theta_deg``: the same rig with
    another lens model (what the tests and benchmarks render through)."""
    cx, cy = camera.cx, camera.cy
    unit = kind(camera.width, camera.height, 1.0, 1.0, cx, cy, params)
    corner = math.hypot(max(cx + 0.5, camera.width - 0.5 - cx), max(cy + 0.5, camera.height - 0.5 - cy))
    f = corner / float(unit.radius_of_theta(math.radians(corner_theta_deg)))
    extrinsic = {"quaternion": camera.quaternion, "translation": camera.translation} if camera.has_extrinsic else {}
    return kind(camera.width, camera.height, f, f, cx, cy, params, name=name or kind.MODEL, **extrinsic)
