"""Camera models: the WoodScape 4th-order polynomial fisheye and the pinhole.

Conventions (docs/CONVENTIONS.md): camera frame x right, y down, z forward;
pixel centres on integer coordinates, the image spans [-0.5, W-0.5] x [-0.5, H-0.5];
distance is the Euclidean norm of a camera-frame point, depth its z.

Both models share one interface (:class:`CameraModel`): ``project``, ``rays``,
``unproject``, ``pixel_rays``, ``resized``, ``cropped``. Everything that takes or
returns tensors is torch, differentiable, batched over leading dimensions, on any
device, and follows the input dtype (float32 or float64).
"""

from __future__ import annotations

import json
import math
import os
from abc import ABC, abstractmethod
from typing import Any, Mapping

import numpy as np
import torch
from torch import Tensor

from fdn.atomic import write_json
from fdn.errors import UserError
from fdn.nn import _ext

__all__ = [
    "CalibrationError",
    "CameraModel",
    "Extrinsic",
    "FisheyeCamera",
    "PinholeCamera",
    "depth_to_distance",
    "distance_to_depth",
]

# Squared radius below which a point counts as on the optical axis. The clamp
# keeps sqrt and the divisions by the radius finite (and their gradients free
# of NaN) without biasing any representable off-axis point of interest.
_TINY = 1e-30
_LUT_SIZE = 8192


class CalibrationError(UserError, ValueError):
    """A calibration is missing a field, has a bad value or an unusable polynomial.

    The message names the source (file) and the field.
    """


def _source_name(source: str | os.PathLike | None) -> str:
    return str(source) if source is not None else "<calibration dict>"


def _mapping_field(data: Mapping[str, Any], key: str, source: str) -> Mapping[str, Any]:
    """``data[key]``, which must be a JSON object: CalibrationError naming the file and the field otherwise
    (a list there was reported as "intrinsic.model is None", sending the user to a field that is not the fault)."""
    value = _field(data, key, source, "")
    if not isinstance(value, Mapping):
        raise CalibrationError(f"{source}: field '{key}' must be an object (a JSON mapping of named values), "
                               f"got {type(value).__name__}")  # fmt: skip
    return value


def _field(data: Mapping[str, Any], key: str, source: str, prefix: str) -> Any:
    if not isinstance(data, Mapping) or key not in data:
        raise CalibrationError(f"{source}: missing field '{prefix}{key}'")
    return data[key]


def _number(data: Mapping[str, Any], key: str, source: str, prefix: str) -> float:
    value = _field(data, key, source, prefix)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CalibrationError(
            f"{source}: field '{prefix}{key}' must be a finite number, got {value!r}"
        )
    return float(value)


def _pixel_grid(width: int, height: int) -> np.ndarray:
    """Pixel centres [H, W, 2] (u, v) in float64: (0, 0) is the upper-left centre."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([u, v], axis=-1)


class CameraModel(ABC):
    """The interface shared by the fisheye and pinhole models."""

    width: int
    height: int

    def __init__(self) -> None:
        self._ray_cache: dict[tuple[str, torch.dtype], tuple[Tensor, Tensor]] = {}
        self._size_cache: dict[tuple[int, int], "CameraModel"] = {}

    # -- the model ---------------------------------------------------------
    @abstractmethod
    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Camera-frame points [..., 3] -> pixels uv [..., 2] and valid [...] (bool)."""

    @abstractmethod
    def rays(self, uv: Tensor) -> tuple[Tensor, Tensor]:
        """Pixels uv [..., 2] (any real uv) -> unit rays [..., 3] and valid [...] (bool)."""

    @abstractmethod
    def _pixel_rays_numpy(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays [H, W, 3] float64 and valid [H, W] of every pixel centre."""

    @abstractmethod
    def resized(self, width: int, height: int) -> "CameraModel":
        """The same camera for the image resized to (width, height), exact (CONVENTIONS.md)."""

    @abstractmethod
    def cropped(self, x0: int, y0: int, width: int, height: int) -> "CameraModel":
        """The same camera for the crop whose upper-left pixel is (x0, y0)."""

    # -- derived -----------------------------------------------------------
    def at_size(self, width: int, height: int) -> "CameraModel":
        """``resized(width, height)``, cached on this camera (with its pixel rays); self at its own size.

        The training objective asks for every scale's camera at every step (fdn.objective.objective.camera_at).
        """
        if (width, height) == (self.width, self.height):
            return self
        key = (int(width), int(height))
        if key not in self._size_cache:
            self._size_cache[key] = self.resized(width, height)
        return self._size_cache[key]

    def unproject(self, uv: Tensor, distance: Tensor) -> Tensor:
        """Pixels uv [..., 2] and Euclidean distances [...] -> camera points [..., 3].

        Paper Eq. (5): r_c = D sin(theta), z_c = D cos(theta), x_c, y_c along phi.
        """
        directions, _ = self.rays(uv)
        return directions * distance.unsqueeze(-1).to(directions.dtype)

    def pixel_rays(
        self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
    ) -> tuple[Tensor, Tensor]:
        """Unit rays [H, W, 3] and valid [H, W] of every pixel centre.

        Computed once in float64 (the paper's lookup table of the incidence angle)
        and cached per (device, dtype). Treat the returned tensors as read-only.
        """
        device = torch.device(device) if device is not None else torch.device("cpu")
        key = (str(device), dtype)
        if key not in self._ray_cache:
            directions, valid = self._pixel_rays_tensors(dtype)
            self._ray_cache[key] = (directions.to(device=device, dtype=dtype), valid.to(device=device))
        return self._ray_cache[key]

    def _pixel_rays_tensors(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """Unit rays [H, W, 3] and valid [H, W] (bool) on the CPU, computed in float64.

        The rays come in ``dtype`` where the model can produce it directly (the fisheye
        C++ kernel rounds float64 results to float32 as it stores them), float64 otherwise;
        ``pixel_rays`` converts.
        """
        directions, valid = self._pixel_rays_numpy()
        return torch.from_numpy(directions), torch.from_numpy(valid)

    def pixel_grid(self) -> np.ndarray:
        """Pixel centres [H, W, 2] (u, v), float64."""
        return _pixel_grid(self.width, self.height)

    def in_image(self, uv: Tensor) -> Tensor:
        """uv [..., 2] -> bool [...]: inside [-0.5, W-0.5] x [-0.5, H-0.5]."""
        u, v = uv[..., 0], uv[..., 1]
        return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)

    def _check_crop(self, x0: int, y0: int, width: int, height: int) -> None:
        for name, value in (("x0", x0), ("y0", y0), ("width", width), ("height", height)):
            if int(value) != value:
                raise ValueError(f"crop {name} must be an integer, got {value!r}")
        if width <= 0 or height <= 0:
            raise ValueError(f"crop size must be positive, got {width}x{height}")
        if x0 < 0 or y0 < 0 or x0 + width > self.width or y0 + height > self.height:
            raise ValueError(
                f"crop ({x0}, {y0}, {width}x{height}) does not fit in the "
                f"{self.width}x{self.height} image"
            )

    @staticmethod
    def _check_size(width: int, height: int) -> tuple[int, int]:
        if int(width) != width or int(height) != height or width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive integers, got {width}x{height}")
        return int(width), int(height)


#: A loaded calibration must see at least this much: a fraction of its pixels inside
#: the model's image circle, and this field of view across each image axis.
MIN_VALID_FRACTION = 0.05
MIN_FOV_DEG = 1.0


def check_field_of_view(camera: "FisheyeCamera") -> "FisheyeCamera":
    """``camera`` if its calibration has a usable field of view, else CalibrationError naming the field.

    Rejects what the per-field checks let through and would render or train on no
    valid pixel: a principal point outside the image, fewer than MIN_VALID_FRACTION
    of the pixels inside the image circle rho(theta_max) (e.g. k1 = 1e-9 px/rad, or
    aspect_ratio = 1e-6), or under MIN_FOV_DEG across an image axis (aspect_ratio =
    1e6). Evaluated on a 64x64 subgrid of pixel centres (under 1 ms, no ray table).
    """
    src, W, H = camera.source, camera.width, camera.height
    for axis, c, n, fname in (("x", camera.cx, W, "cx_offset"), ("y", camera.cy, H, "cy_offset")):
        if not -0.5 <= c <= n - 0.5:
            raise CalibrationError(
                f"{src}: field 'intrinsic.{fname}': the principal point {axis} = {c:.6g} px lies outside the image "
                f"[-0.5, {n - 0.5}]"
            )
    u = np.linspace(0.0, W - 1.0, min(W, 64)) - camera.cx
    v = np.linspace(0.0, H - 1.0, min(H, 64)) - camera.cy
    inside = np.hypot(u[None, :], v[:, None] / camera.aspect_ratio) <= camera.rho_limit
    inside_square = np.hypot(u[None, :], v[:, None]) <= camera.rho_limit  # the same with square pixels
    fov = camera.fov_degrees()
    narrow = min(fov["horizontal"], fov["vertical"])
    if inside.mean() >= MIN_VALID_FRACTION and narrow >= MIN_FOV_DEG:
        return camera
    # Blame the aspect ratio when square pixels would have been fine, else the polynomial.
    square = camera._copy(aspect_ratio=1.0).fov_degrees()
    if inside_square.mean() >= MIN_VALID_FRACTION and min(square["horizontal"], square["vertical"]) >= MIN_FOV_DEG:
        field = f"'intrinsic.aspect_ratio' = {camera.aspect_ratio:.6g}"
    else:
        field = f"'intrinsic.k1'..'intrinsic.k4' (k1 = {camera.k1:.6g} px/rad)"
    if inside.mean() < MIN_VALID_FRACTION:
        found = (f"{100 * inside.mean():.2g}% of the pixels lie inside the image circle (radius {camera.rho_limit:.4g} px "
                 f"at theta_max = {math.degrees(camera.theta_max):.1f} deg), need >= {100 * MIN_VALID_FRACTION:g}%")  # fmt: skip
    else:
        found = (f"the image spans {fov['horizontal']:.3g} x {fov['vertical']:.3g} deg, need >= {MIN_FOV_DEG:g} deg "
                 "across each axis")  # fmt: skip
    raise CalibrationError(f"{src}: field {field}: no usable field of view: {found}")


class Extrinsic:
    """The camera -> vehicle pose of a calibration (WoodScape's ``extrinsic``): a unit quaternion, scalar-last
    (x, y, z, w), and a translation in metres; optional (a camera without it has no ``T_vehicle_camera``)."""

    source: str
    _quaternion: list[float] | None = None
    _translation: list[float] | None = None

    def _set_extrinsic(self, quaternion: Any, translation: Any, src: str) -> None:
        self._quaternion = None if quaternion is None else [float(q) for q in quaternion]
        self._translation = None if translation is None else [float(t) for t in translation]
        if (self._quaternion is None) != (self._translation is None):
            raise CalibrationError(f"{src}: extrinsic needs both 'quaternion' and 'translation'")
        if self._quaternion is not None:
            if len(self._quaternion) != 4 or not all(map(math.isfinite, self._quaternion)):
                raise CalibrationError(f"{src}: field 'extrinsic.quaternion' must be 4 finite numbers")
            if abs(np.linalg.norm(self._quaternion) - 1.0) > 1e-3:
                raise CalibrationError(
                    f"{src}: field 'extrinsic.quaternion' is not a unit quaternion "
                    f"(norm {np.linalg.norm(self._quaternion):.6f})"
                )
            if len(self._translation) != 3 or not all(map(math.isfinite, self._translation)):
                raise CalibrationError(f"{src}: field 'extrinsic.translation' must be 3 finite numbers")

    @property
    def has_extrinsic(self) -> bool:
        return self._quaternion is not None

    @property
    def quaternion(self) -> tuple[float, float, float, float]:
        """Extrinsic rotation camera -> vehicle, scalar-last (x, y, z, w)."""
        self._require_extrinsic()
        return tuple(self._quaternion)  # type: ignore[return-value]

    @property
    def translation(self) -> tuple[float, float, float]:
        self._require_extrinsic()
        return tuple(self._translation)  # type: ignore[return-value]

    @property
    def T_vehicle_camera(self) -> np.ndarray:
        """4x4 float64 pose mapping camera points into the vehicle frame (ISO 8855)."""
        self._require_extrinsic()
        from scipy.spatial.transform import Rotation

        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(self._quaternion).as_matrix()
        T[:3, 3] = self._translation
        return T

    def _require_extrinsic(self) -> None:
        if self._quaternion is None:
            raise CalibrationError(f"{self.source}: missing field 'extrinsic' (camera -> vehicle pose)")


class FisheyeCamera(Extrinsic, CameraModel):
    """WoodScape "radial_poly" fisheye camera (paper Eqs. 1-5).

    Projection of X = (x, y, z): chi = sqrt(x^2 + y^2), theta = atan2(chi, z)
    (the angle of incidence, may exceed 90 degrees), rho(theta) = k1 theta +
    k2 theta^2 + k3 theta^3 + k4 theta^4, u = rho x / chi + cx,
    v = rho y / chi * aspect_ratio + cy, with cx = W/2 + cx_offset - 0.5 and
    cy = H/2 + cy_offset - 0.5.

    Unprojection inverts rho with a lookup table over [0, theta_limit] refined by
    Newton steps; its gradient is the implicit one, d theta / d rho = 1 / rho'(theta).

    Validity: theta_max (= theta_limit) is where rho stops increasing (the first
    root of rho'), at most pi; a calibration whose rho turns over inside the image
    is rejected. theta_image is the largest incidence angle the image sees (its
    farthest corner).
    """

    def __init__(
        self,
        width: int,
        height: int,
        k: tuple[float, float, float, float] | list[float],
        cx_offset: float = 0.0,
        cy_offset: float = 0.0,
        aspect_ratio: float = 1.0,
        *,
        quaternion: tuple[float, float, float, float] | list[float] | None = None,
        translation: tuple[float, float, float] | list[float] | None = None,
        name: str = "",
        source: str | os.PathLike | None = None,
    ) -> None:
        super().__init__()
        src = _source_name(source)
        self.source = src
        if isinstance(width, bool) or not isinstance(width, (int, float)) or width <= 0 or int(width) != width:
            raise CalibrationError(f"{src}: field 'intrinsic.width' must be a positive integer, got {width!r}")
        if isinstance(height, bool) or not isinstance(height, (int, float)) or height <= 0 or int(height) != height:
            raise CalibrationError(f"{src}: field 'intrinsic.height' must be a positive integer, got {height!r}")
        self.width, self.height = int(width), int(height)
        if len(k) != 4:
            raise CalibrationError(f"{src}: expected 4 polynomial coefficients k1..k4, got {len(k)}")
        for i, ki in enumerate(k):
            if not math.isfinite(float(ki)):
                raise CalibrationError(f"{src}: field 'intrinsic.k{i + 1}' must be finite, got {ki!r}")
        self.k1, self.k2, self.k3, self.k4 = (float(ki) for ki in k)
        for fname, value in (("cx_offset", cx_offset), ("cy_offset", cy_offset), ("aspect_ratio", aspect_ratio)):
            if not math.isfinite(float(value)):
                raise CalibrationError(f"{src}: field 'intrinsic.{fname}' must be finite, got {value!r}")
        if aspect_ratio <= 0:
            raise CalibrationError(f"{src}: field 'intrinsic.aspect_ratio' must be positive, got {aspect_ratio!r}")
        if self.k1 <= 0:
            raise CalibrationError(
                f"{src}: field 'intrinsic.k1' must be positive (rho must increase from the optical axis), got {self.k1!r}"
            )
        self.cx_offset, self.cy_offset, self.aspect_ratio = float(cx_offset), float(cy_offset), float(aspect_ratio)
        self.name = str(name)
        self._set_extrinsic(quaternion, translation, src)

        self.theta_limit = self._monotonic_limit()
        self.rho_limit = self.rho_numpy(self.theta_limit)
        self._lut_theta = np.linspace(0.0, self.theta_limit, _LUT_SIZE)
        self._lut_rho = self.rho_numpy(self._lut_theta)
        # The largest radius the image shows: its farthest corner (pixel edges).
        corners_u = np.array([-0.5, self.width - 0.5])
        corners_v = np.array([-0.5, self.height - 0.5])
        dx = np.abs(corners_u - self.cx).max()
        dy = np.abs(corners_v - self.cy).max() / self.aspect_ratio
        self.image_radius = float(np.hypot(dx, dy))
        if self.theta_limit < math.pi and self.image_radius > self.rho_limit:
            raise CalibrationError(
                f"{src}: the polynomial (fields 'intrinsic.k1'..'intrinsic.k4') is not monotonic over the "
                f"image: rho(theta) peaks at {self.rho_limit:.1f} px (theta = "
                f"{math.degrees(self.theta_limit):.1f} deg) but the image reaches {self.image_radius:.1f} px"
            )
        # Valid incidence angles: the whole monotonic range. The image itself may show
        # less (theta_image); projection checks the image bounds separately.
        self.theta_max = float(self.theta_limit)
        self.theta_image = float(self.theta_from_rho_numpy(min(self.image_radius, self.rho_limit)))
        self._torch_lut: dict[tuple[str, torch.dtype], tuple[Tensor, Tensor]] = {}
        # theta at radii uniform in [0, rho_limit]: a per-pixel lookup is then an index, not a search
        self._lut_theta_uniform_rho = torch.from_numpy(
            self.theta_from_rho_numpy(np.linspace(0.0, self.rho_limit, _LUT_SIZE)))

    # -- loading -------------------------------------------------------------
    @classmethod
    def from_woodscape(cls, path_or_dict: str | os.PathLike | Mapping[str, Any]) -> "FisheyeCamera":
        """Read a WoodScape calibration (JSON file or its parsed dict), intrinsic and extrinsic."""
        if isinstance(path_or_dict, Mapping):
            data, source = path_or_dict, None
        else:
            source = os.fspath(path_or_dict)
            try:
                with open(source, encoding="utf-8") as f:
                    data = json.load(f)
            except FileNotFoundError:
                raise CalibrationError(f"{source}: calibration file not found") from None
            except json.JSONDecodeError as err:
                raise CalibrationError(f"{source}: not valid JSON ({err.msg}, line {err.lineno})") from None
        src = _source_name(source)
        if not isinstance(data, Mapping):
            raise CalibrationError(f"{src}: expected a JSON object at the top level")
        intrinsic = _mapping_field(data, "intrinsic", src)
        model = intrinsic.get("model", "radial_poly")
        if model != "radial_poly":
            raise CalibrationError(f"{src}: field 'intrinsic.model' is {model!r}; only 'radial_poly' is supported")
        order = intrinsic.get("poly_order", 4)
        if order != 4:
            raise CalibrationError(f"{src}: field 'intrinsic.poly_order' is {order!r}; only 4 is supported")
        width = _number(intrinsic, "width", src, "intrinsic.")
        height = _number(intrinsic, "height", src, "intrinsic.")
        k = [_number(intrinsic, f"k{i}", src, "intrinsic.") for i in range(1, 5)]
        cx_offset = _number(intrinsic, "cx_offset", src, "intrinsic.")
        cy_offset = _number(intrinsic, "cy_offset", src, "intrinsic.")
        aspect = _number(intrinsic, "aspect_ratio", src, "intrinsic.")
        quaternion = translation = None
        if "extrinsic" in data:
            extrinsic = _mapping_field(data, "extrinsic", src)
            quaternion = _field(extrinsic, "quaternion", src, "extrinsic.")
            translation = _field(extrinsic, "translation", src, "extrinsic.")
            for fname, value, n in (("quaternion", quaternion, 4), ("translation", translation, 3)):
                if not isinstance(value, (list, tuple)) or len(value) != n:
                    raise CalibrationError(f"{src}: field 'extrinsic.{fname}' must be a list of {n} numbers")
                for item in value:
                    if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
                        raise CalibrationError(f"{src}: field 'extrinsic.{fname}' has a bad value {item!r}")
        camera = cls(
            width, height, k, cx_offset, cy_offset, aspect,
            quaternion=quaternion, translation=translation,
            name=str(data.get("name", "")), source=source,
        )  # fmt: skip
        return check_field_of_view(camera)

    def to_woodscape(self) -> dict:
        """The calibration as a WoodScape JSON dict (round-trips through from_woodscape)."""
        out: dict[str, Any] = {}
        if self._quaternion is not None:
            out["extrinsic"] = {"quaternion": list(self._quaternion), "translation": list(self._translation)}
        out["intrinsic"] = {
            "aspect_ratio": self.aspect_ratio,
            "cx_offset": self.cx_offset,
            "cy_offset": self.cy_offset,
            "height": float(self.height),
            "k1": self.k1,
            "k2": self.k2,
            "k3": self.k3,
            "k4": self.k4,
            "model": "radial_poly",
            "poly_order": 4,
            "width": float(self.width),
        }
        out["name"] = self.name
        return out

    def save(self, path: str | os.PathLike) -> None:
        """Write the WoodScape JSON atomically."""
        write_json(path, self.to_woodscape())

    # -- intrinsic quantities -----------------------------------------------
    @property
    def k(self) -> tuple[float, float, float, float]:
        return (self.k1, self.k2, self.k3, self.k4)

    @property
    def cx(self) -> float:
        """Principal point u coordinate in pixels (integer-centre convention)."""
        return self.width / 2 + self.cx_offset - 0.5

    @property
    def cy(self) -> float:
        return self.height / 2 + self.cy_offset - 0.5

    # -- the polynomial -------------------------------------------------------
    def rho_numpy(self, theta: np.ndarray | float) -> np.ndarray:
        """Eq. (3): rho(theta) = k1 theta + k2 theta^2 + k3 theta^3 + k4 theta^4 (pixels)."""
        t = np.asarray(theta, dtype=np.float64)
        return t * (self.k1 + t * (self.k2 + t * (self.k3 + t * self.k4)))

    def _drho_numpy(self, theta: np.ndarray | float) -> np.ndarray:
        t = np.asarray(theta, dtype=np.float64)
        return self.k1 + t * (2 * self.k2 + t * (3 * self.k3 + t * 4 * self.k4))

    def rho(self, theta: Tensor) -> Tensor:
        """Eq. (3) on a tensor of incidence angles (radians) -> image radius (pixels)."""
        return theta * (self.k1 + theta * (self.k2 + theta * (self.k3 + theta * self.k4)))

    def _drho(self, theta: Tensor) -> Tensor:
        return self.k1 + theta * (2 * self.k2 + theta * (3 * self.k3 + theta * 4 * self.k4))

    def _monotonic_limit(self) -> float:
        """Smallest theta in (0, pi] where rho'(theta) = 0, or pi if rho increases throughout.

        A dense scan of rho' then bisection: robust where np.roots is not (vanishing or
        denormal leading coefficients).
        """
        grid = np.linspace(0.0, math.pi, 65537)
        slope = self._drho_numpy(grid)
        bad = np.nonzero(slope <= 0)[0]
        if bad.size == 0:
            return math.pi
        lo, hi = grid[bad[0] - 1], grid[bad[0]]  # slope(lo) > 0 >= slope(hi); k1 > 0 so bad[0] >= 1
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if self._drho_numpy(mid) > 0:
                lo = mid
            else:
                hi = mid
        return float(lo)

    def theta_from_rho_numpy(self, rho: np.ndarray | float) -> np.ndarray:
        """Inverse of Eq. (3) on the monotonic range, float64: lookup table + Newton.

        Radii beyond rho_limit clamp to theta_limit (such pixels are invalid).
        """
        r = np.clip(np.asarray(rho, dtype=np.float64), 0.0, self.rho_limit)
        theta = np.interp(r, self._lut_rho, self._lut_theta)
        for _ in range(3):
            slope = self._drho_numpy(theta)
            step = (self.rho_numpy(theta) - r) / np.where(slope > 0, slope, np.inf)
            theta = np.clip(theta - step, 0.0, self.theta_limit)
        return theta

    def _lut_torch(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        key = (str(device), dtype)
        if key not in self._torch_lut:
            self._torch_lut[key] = (
                torch.as_tensor(self._lut_rho, device=device, dtype=dtype),
                torch.as_tensor(self._lut_theta, device=device, dtype=dtype),
            )
        return self._torch_lut[key]

    def theta_from_rho(self, rho: Tensor) -> Tensor:
        """Differentiable inverse of Eq. (3): image radius (pixels) -> incidence angle.

        Lookup-table interpolation and Newton refinement without gradient, then one
        differentiable Newton step, whose gradient is exactly 1 / rho'(theta).
        """
        lut_rho, lut_theta = self._lut_torch(rho.device, rho.dtype)
        r = rho.clamp(0.0, self.rho_limit)
        with torch.no_grad():
            flat = r.detach().reshape(-1).contiguous()
            idx = torch.searchsorted(lut_rho, flat).clamp(1, lut_rho.numel() - 1)
            r0, r1 = lut_rho[idx - 1], lut_rho[idx]
            t0, t1 = lut_theta[idx - 1], lut_theta[idx]
            theta0 = t0 + (flat - r0) / (r1 - r0).clamp_min(torch.finfo(rho.dtype).tiny) * (t1 - t0)
            for _ in range(2):
                theta0 = theta0 - (self.rho(theta0) - flat) / self._drho(theta0).clamp_min(1e-12)
            theta0 = theta0.clamp(0.0, self.theta_limit).reshape(r.shape)
        slope = self._drho(theta0).clamp_min(1e-12)
        return theta0 - (self.rho(theta0) - r) / slope

    # -- projection -----------------------------------------------------------
    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Eqs. (1)-(4): camera-frame points [..., 3] -> uv [..., 2], valid [...].

        Valid: nonzero point, incidence angle <= theta_max, uv inside the image.
        Points beyond the field of view (behind the camera too) are marked invalid,
        never wrapped.
        """
        x, y, z = points.unbind(-1)
        chi2 = x * x + y * y
        chi = torch.sqrt(chi2.clamp_min(_TINY))
        theta = torch.atan2(chi, z)
        scale = self.rho(theta) / chi  # -> k1 / z on the optical axis
        uv = torch.stack([scale * x + self.cx, scale * y * self.aspect_ratio + self.cy], dim=-1)
        # On the axis behind the camera the azimuth is undefined and the clamped chi
        # would place the point near the principal point: such points are invalid.
        valid = (
            ((chi2 > _TINY) | (z > 0))
            & (theta <= self.theta_max)
            & self.in_image(uv)
            & torch.isfinite(uv).all(dim=-1)
        )
        return uv, valid

    def rays(self, uv: Tensor) -> tuple[Tensor, Tensor]:
        """Unit rays [..., 3] of any pixel coordinates uv [..., 2]; valid where theta <= theta_max."""
        xi = uv[..., 0] - self.cx
        yi = (uv[..., 1] - self.cy) / self.aspect_ratio
        rho2 = xi * xi + yi * yi
        rho = torch.sqrt(rho2.clamp_min(_TINY))
        theta = self.theta_from_rho(rho)
        # sin(theta) / rho -> 1 / k1 on the optical axis
        sin_over_rho = torch.sin(theta) / rho
        directions = torch.stack([sin_over_rho * xi, sin_over_rho * yi, torch.cos(theta)], dim=-1)
        valid = (rho <= self._valid_radius) & torch.isfinite(directions).all(dim=-1)
        return directions, valid

    @property
    def _valid_radius(self) -> float:
        """Largest image radius (pixels) of a valid ray: rho(theta_max), plus round-off slack."""
        return float(self.rho_numpy(self.theta_max)) + 1e-9 * max(1.0, self.rho_limit)

    def _pixel_rays_numpy(self) -> tuple[np.ndarray, np.ndarray]:
        directions, valid = self._pixel_rays_tensors(torch.float64)
        return directions.numpy(), valid.numpy()

    def _pixel_rays_tensors(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        if _ext.available() and dtype in (torch.float32, torch.float64):
            # the reference algorithm (_pixel_rays_torch) in one vectorised C++ pass over the
            # rows, validity included, stored directly in dtype (fdn/nn/csrc/fisheye_rays.cpp)
            k = torch.tensor(self.k, dtype=torch.float64)
            return torch.ops.fdn.fisheye_pixel_rays(k, self._lut_theta_uniform_rho, self.width, self.height,
                                                    self.cx, self.cy, self.aspect_ratio, self.rho_limit,
                                                    self.theta_limit, self._valid_radius, dtype)
        return self._pixel_rays_torch()

    def _pixel_rays_torch(self) -> tuple[Tensor, Tensor]:
        """Unit rays [H, W, 3] (float64) and valid [H, W] (bool) of every pixel centre, pure torch.

        The reference of the C++ kernel and the fallback without it. Theta from the
        radius-uniform lookup table by index, then two Newton steps (quadratic
        convergence: the table's interpolation error, ~1e-9 rad, ends at float64
        round-off); valid where the radius is within rho(theta_max).
        """
        f64 = torch.float64
        xi = torch.arange(self.width, dtype=f64) - self.cx  # [W]
        yi = (torch.arange(self.height, dtype=f64) - self.cy) / self.aspect_ratio  # [H]
        rho = torch.hypot(xi[None, :], yi[:, None])  # [H, W]
        r = rho.clamp(max=self.rho_limit)
        lut = self._lut_theta_uniform_rho
        steps = lut.numel() - 1
        position = r * (steps / self.rho_limit)
        index = position.floor().clamp_(0, steps - 1)
        theta = torch.lerp(lut[index.long()], lut[index.long() + 1], position - index)
        for _ in range(2):
            slope = self._drho(theta)
            step = (self.rho(theta) - r) / torch.where(slope > 0, slope, torch.full_like(slope, math.inf))
            theta = (theta - step).clamp_(0.0, self.theta_limit)
        sin_over_rho = torch.where(rho > 0, torch.sin(theta) / rho.clamp_min(torch.finfo(f64).tiny),
                                   torch.full_like(rho, 1.0 / self.k1))
        directions = torch.empty(self.height, self.width, 3, dtype=f64)
        directions[..., 0] = sin_over_rho * xi[None, :]
        directions[..., 1] = sin_over_rho * yi[:, None]
        directions[..., 2] = torch.cos(theta)
        return directions, rho <= self._valid_radius

    def pixel_theta(self) -> np.ndarray:
        """Incidence angle [H, W] (radians, float64) of every pixel centre."""
        directions, _ = self.pixel_rays(dtype=torch.float64)  # cached
        return np.arccos(np.clip(directions[..., 2].numpy(), -1.0, 1.0))

    # -- field of view --------------------------------------------------------
    def fov_degrees(self) -> dict[str, float]:
        """Horizontal, vertical and diagonal field of view (degrees) through the principal point."""

        def angle(radius: float) -> float:
            return math.degrees(float(self.theta_from_rho_numpy(radius)))

        left, right = self.cx + 0.5, self.width - 0.5 - self.cx
        top, bottom = (self.cy + 0.5) / self.aspect_ratio, (self.height - 0.5 - self.cy) / self.aspect_ratio
        return {
            "horizontal": angle(left) + angle(right),
            "vertical": angle(top) + angle(bottom),
            "diagonal": 2 * math.degrees(self.theta_image),
        }

    # -- exact image transforms -----------------------------------------------
    def _copy(self, **changes: Any) -> "FisheyeCamera":
        args: dict[str, Any] = dict(
            width=self.width, height=self.height, k=self.k, cx_offset=self.cx_offset,
            cy_offset=self.cy_offset, aspect_ratio=self.aspect_ratio, quaternion=self._quaternion,
            translation=self._translation, name=self.name, source=self.source,
        )  # fmt: skip
        args.update(changes)
        return FisheyeCamera(**args)

    def resized(self, width: int, height: int) -> "FisheyeCamera":
        """Camera of the image resized to (width, height): u' = sx (u + 0.5) - 0.5.

        Hence k_i' = sx k_i, cx_offset' = sx cx_offset, cy_offset' = sy cy_offset and
        aspect_ratio' = aspect_ratio sy / sx (CONVENTIONS.md).
        """
        width, height = self._check_size(width, height)
        sx, sy = width / self.width, height / self.height
        return self._copy(
            width=width, height=height, k=tuple(sx * ki for ki in self.k),
            cx_offset=sx * self.cx_offset, cy_offset=sy * self.cy_offset,
            aspect_ratio=self.aspect_ratio * sy / sx,
        )  # fmt: skip

    def cropped(self, x0: int, y0: int, width: int, height: int) -> "FisheyeCamera":
        """Camera of the crop [x0, x0 + width) x [y0, y0 + height): cx' = cx - x0, cy' = cy - y0."""
        self._check_crop(x0, y0, width, height)
        return self._copy(
            width=int(width), height=int(height),
            cx_offset=self.cx_offset + (self.width - width) / 2 - x0,
            cy_offset=self.cy_offset + (self.height - height) / 2 - y0,
        )  # fmt: skip

    def __repr__(self) -> str:
        return (
            f"FisheyeCamera({self.name or 'unnamed'} {self.width}x{self.height}, k=({self.k1:.4g}, "
            f"{self.k2:.4g}, {self.k3:.4g}, {self.k4:.4g}), cx={self.cx:.3f}, cy={self.cy:.3f}, "
            f"aspect={self.aspect_ratio:.6g}, theta_image={math.degrees(self.theta_image):.1f} deg)"
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FisheyeCamera):
            return NotImplemented
        return self.to_woodscape() == other.to_woodscape()

    __hash__ = None  # type: ignore[assignment]


class PinholeCamera(CameraModel):
    """Pinhole camera (KITTI): u = fx x / z + cx, v = fy y / z + cy, valid for z > 0."""

    def __init__(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int, name: str = "") -> None:
        super().__init__()
        for fname, value in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
            if not math.isfinite(float(value)):
                raise CalibrationError(f"pinhole field '{fname}' must be finite, got {value!r}")
        if fx <= 0 or fy <= 0:
            raise CalibrationError(f"pinhole focal lengths must be positive, got fx={fx!r}, fy={fy!r}")
        if int(width) != width or int(height) != height or width <= 0 or height <= 0:
            raise CalibrationError(f"pinhole image size must be positive integers, got {width}x{height}")
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.width, self.height = int(width), int(height)
        self.name = name

    @classmethod
    def from_matrix(cls, K: np.ndarray | Tensor, width: int, height: int) -> "PinholeCamera":
        """From a 3x3 intrinsic matrix (pixel centres on integers, as OpenCV)."""
        K = np.asarray(K, dtype=np.float64)
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        x, y, z = points.unbind(-1)
        in_front = z > 0
        z_safe = torch.where(in_front, z, torch.ones_like(z))
        uv = torch.stack([self.fx * x / z_safe + self.cx, self.fy * y / z_safe + self.cy], dim=-1)
        return uv, in_front & self.in_image(uv) & torch.isfinite(uv).all(dim=-1)

    def rays(self, uv: Tensor) -> tuple[Tensor, Tensor]:
        d = torch.stack(
            [(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy, torch.ones_like(uv[..., 0])], dim=-1
        )
        directions = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
        return directions, torch.isfinite(directions).all(dim=-1)

    def _pixel_rays_numpy(self) -> tuple[np.ndarray, np.ndarray]:
        grid = self.pixel_grid()
        d = np.stack(
            [(grid[..., 0] - self.cx) / self.fx, (grid[..., 1] - self.cy) / self.fy, np.ones(grid.shape[:2])], axis=-1
        )
        return d / np.linalg.norm(d, axis=-1, keepdims=True), np.ones(grid.shape[:2], dtype=bool)

    def resized(self, width: int, height: int) -> "PinholeCamera":
        width, height = self._check_size(width, height)
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            sx * self.fx, sy * self.fy, sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5, width, height, self.name
        )

    def cropped(self, x0: int, y0: int, width: int, height: int) -> "PinholeCamera":
        self._check_crop(x0, y0, width, height)
        return PinholeCamera(self.fx, self.fy, self.cx - x0, self.cy - y0, int(width), int(height), self.name)

    def __repr__(self) -> str:
        return f"PinholeCamera({self.width}x{self.height}, fx={self.fx:.4g}, fy={self.fy:.4g}, cx={self.cx:.4g}, cy={self.cy:.4g})"


def _ray_z(camera: CameraModel, like: Tensor) -> Tensor:
    directions, _ = camera.pixel_rays(like.device, like.dtype)
    if like.shape[-2:] != directions.shape[:2]:
        raise ValueError(
            f"map of size {tuple(like.shape[-2:])} does not match the camera's {camera.height}x{camera.width}"
        )
    return directions[..., 2]


def depth_to_distance(depth: Tensor, camera: CameraModel) -> Tensor:
    """Depth z [..., H, W] -> Euclidean distance [..., H, W] along each pixel's ray.

    distance = z / cos(theta). Pixels whose ray is perpendicular to the optical axis
    (or behind it) have no finite conversion: they return 0.
    """
    ray_z = _ray_z(camera, depth)
    ok = ray_z > 1e-9
    return torch.where(ok, depth / torch.where(ok, ray_z, torch.ones_like(ray_z)), torch.zeros_like(depth))


def distance_to_depth(distance: Tensor, camera: CameraModel) -> Tensor:
    """Euclidean distance [..., H, W] -> depth z = distance cos(theta) [..., H, W]."""
    return distance * _ray_z(camera, distance)
