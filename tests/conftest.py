"""Shared pytest fixtures: the real WoodScape reference data shipped in
fdn/resources and an independent float64 numpy implementation of the WoodScape
radial_poly model.

The reference model here is written from docs/CONVENTIONS.md alone (it never
calls fdn.geometry.camera), so geometry tests can assert against it instead of against the
code's own output.

The reference files are read from the repository itself (fdn/resources, see its
README for their source and licence): nothing outside the clone is needed.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest


def pytest_configure(config: pytest.Config) -> None:
    # Under pytest-xdist every worker would otherwise start one torch thread per
    # core, and the workers would fight over the same cores (2-3x slower here).
    if os.environ.get("PYTEST_XDIST_WORKER") is not None:
        import torch

        torch.set_num_threads(1)


RESOURCES = Path(__file__).resolve().parents[1] / "fdn" / "resources"


@pytest.fixture(scope="session")
def front_json_path() -> Path:
    """Real WoodScape front-camera calibration (1280x966)."""
    return RESOURCES / "front.json"


@pytest.fixture(scope="session")
def front_jpg_path() -> Path:
    """Real WoodScape front-camera image (1280x966)."""
    return RESOURCES / "front.jpg"


@pytest.fixture(scope="session")
def front_calibration(front_json_path: Path) -> dict[str, Any]:
    """front.json parsed as a plain dict (never mutate it: copy first)."""
    with open(front_json_path, encoding="utf-8") as f:
        return json.load(f)


@pytest.fixture(scope="session")
def front_camera(front_json_path: Path):
    """fdn.geometry.camera.FisheyeCamera loaded from front.json."""
    from fdn.geometry.camera import FisheyeCamera

    return FisheyeCamera.from_woodscape(front_json_path)


@pytest.fixture(scope="session")
def front_reference(front_calibration: dict[str, Any]) -> "RadialPolyReference":
    """Independent numpy model of front.json."""
    return RadialPolyReference(front_calibration["intrinsic"])


# ----------------------------------------------------------------------------
# Independent reference model (float64 numpy), from CONVENTIONS.md only.
# ----------------------------------------------------------------------------


def woodscape_calibration(
    k1: float,
    k2: float = 0.0,
    k3: float = 0.0,
    k4: float = 0.0,
    width: int = 1280,
    height: int = 966,
    aspect_ratio: float = 1.0,
    cx_offset: float = 0.0,
    cy_offset: float = 0.0,
    name: str = "test",
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> dict[str, Any]:
    """A calibration dict in the WoodScape JSON schema (as front.json)."""
    return {
        "extrinsic": {"quaternion": list(quaternion), "translation": list(translation)},
        "intrinsic": {
            "aspect_ratio": float(aspect_ratio),
            "cx_offset": float(cx_offset),
            "cy_offset": float(cy_offset),
            "height": float(height),
            "k1": float(k1),
            "k2": float(k2),
            "k3": float(k3),
            "k4": float(k4),
            "model": "radial_poly",
            "poly_order": 4,
            "width": float(width),
        },
        "name": name,
    }


class RadialPolyReference:
    """WoodScape radial_poly model, float64 numpy, written from CONVENTIONS.md.

    rho(theta) = k1 t + k2 t^2 + k3 t^3 + k4 t^4;
    u = rho x / chi + cx, v = rho y / chi * aspect + cy,
    cx = W/2 + cx_offset - 0.5, cy = H/2 + cy_offset - 0.5.
    """

    def __init__(self, intrinsic: dict[str, Any]):
        self.k = np.array([float(intrinsic[f"k{i}"]) for i in range(1, 5)], dtype=np.float64)
        self.width = int(round(float(intrinsic["width"])))
        self.height = int(round(float(intrinsic["height"])))
        self.aspect = float(intrinsic["aspect_ratio"])
        self.cx = self.width / 2.0 + float(intrinsic["cx_offset"]) - 0.5
        self.cy = self.height / 2.0 + float(intrinsic["cy_offset"]) - 0.5
        self.theta_limit = self._monotonic_limit()

    # polynomial -------------------------------------------------------------
    def rho(self, theta: np.ndarray) -> np.ndarray:
        k1, k2, k3, k4 = self.k
        t = np.asarray(theta, dtype=np.float64)
        return t * (k1 + t * (k2 + t * (k3 + t * k4)))

    def drho(self, theta: np.ndarray) -> np.ndarray:
        k1, k2, k3, k4 = self.k
        t = np.asarray(theta, dtype=np.float64)
        return k1 + t * (2 * k2 + t * (3 * k3 + t * 4 * k4))

    def _monotonic_limit(self) -> float:
        """Smallest positive root of rho'(theta), capped at pi."""
        k1, k2, k3, k4 = self.k
        coeffs = [4 * k4, 3 * k3, 2 * k2, k1]
        # drop negligible leading terms: np.roots divides by the leading coefficient
        while len(coeffs) > 1 and abs(coeffs[0]) < 1e-12 * abs(k1):
            coeffs = coeffs[1:]
        roots = np.roots(coeffs)
        real = roots[np.abs(roots.imag) < 1e-12].real
        real = real[real > 0]
        return float(min(real.min(), math.pi)) if real.size else math.pi

    # geometry -------------------------------------------------------------
    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points [..., 3] -> (uv [..., 2], theta [...], inside_image [...])."""
        p = np.asarray(points, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        chi = np.hypot(x, y)
        theta = np.arctan2(chi, z)
        rho = self.rho(theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            # on the axis rho/chi -> k1 / z (theta ~ chi / z)
            scale = np.where(chi > 0, rho / np.where(chi > 0, chi, 1.0), self.k[0] / np.where(z != 0, z, 1.0))
        u = scale * x + self.cx
        v = scale * y * self.aspect + self.cy
        inside = (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)
        return np.stack([u, v], axis=-1), theta, inside

    def radius(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64)
        return np.hypot(uv[..., 0] - self.cx, (uv[..., 1] - self.cy) / self.aspect)

    def theta_from_radius(self, radius: np.ndarray) -> np.ndarray:
        """Vectorised bisection of rho(theta) = radius on [0, theta_limit]; NaN beyond."""
        r = np.asarray(radius, dtype=np.float64)
        lo = np.zeros_like(r)
        hi = np.full_like(r, self.theta_limit)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            below = self.rho(mid) < r
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        theta = 0.5 * (lo + hi)
        # two Newton polish steps (rho' > 0 inside the monotonic range)
        for _ in range(2):
            theta = theta - (self.rho(theta) - r) / self.drho(theta)
        return np.where(r <= self.rho(self.theta_limit), theta, np.nan)

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """uv [..., 2] -> unit rays [..., 3] (NaN where no theta exists)."""
        uv = np.asarray(uv, dtype=np.float64)
        xi = uv[..., 0] - self.cx
        yi = (uv[..., 1] - self.cy) / self.aspect
        theta = self.theta_from_radius(np.hypot(xi, yi))
        phi = np.arctan2(yi, xi)
        s = np.sin(theta)
        return np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], axis=-1)

    def pixel_grid(self) -> np.ndarray:
        """Pixel centres [H, W, 2] (u, v), integer-centre convention."""
        v, u = np.meshgrid(np.arange(self.height, dtype=np.float64), np.arange(self.width, dtype=np.float64), indexing="ij")
        return np.stack([u, v], axis=-1)

    def max_image_radius(self) -> float:
        corners = np.array(
            [[-0.5, -0.5], [self.width - 0.5, -0.5], [-0.5, self.height - 0.5], [self.width - 0.5, self.height - 0.5]]
        )
        return float(self.radius(corners).max())


@pytest.fixture(scope="session")
def reference_model() -> type[RadialPolyReference]:
    """The independent reference class (construct with an intrinsic dict)."""
    return RadialPolyReference


@pytest.fixture(scope="session")
def make_calibration():
    """Factory for WoodScape-schema calibration dicts (see woodscape_calibration)."""
    return woodscape_calibration


def random_directions(rng: np.random.Generator, n: int, theta_min: float = 0.0, theta_max: float = math.pi) -> np.ndarray:
    """Unit vectors with incidence angle uniform in [theta_min, theta_max] and uniform azimuth."""
    theta = rng.uniform(theta_min, theta_max, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)


@pytest.fixture(scope="session")
def directions():
    """Factory: random_directions(rng, n, theta_min=0, theta_max=pi)."""
    return random_directions


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, front_json_path):
    """A 160x120 dataset in the WoodScape schema: train_a and test_a, test_b (4 frames each, random distance
    with 20% holes) with a manifest: what fdn eval, validation and fdn score are checked on."""
    from fdn.geometry.camera import FisheyeCamera
    from test_data import write_sequence

    W, H = 160, 120
    root = tmp_path_factory.mktemp("val")
    calib = FisheyeCamera.from_woodscape(front_json_path).resized(W, H).to_woodscape()
    rng = np.random.default_rng(0)
    for name in ("train_a", "test_a", "test_b"):
        seq = write_sequence(root / "ds" / name, calib, [20.0, 25.0, 20.0, 30.0], seed=len(name) + ord(name[-1]))
        for f in range(4):
            d = rng.uniform(1.0, 90.0, (H, W)).astype(np.float32)
            d[rng.random((H, W)) < 0.2] = 0.0
            np.save(seq / "distance" / f"{f:06d}.npy", d)
    (root / "ds" / "manifest.json").write_text(json.dumps({"splits": {"train": ["train_a"],
                                                                       "test": ["test_a", "test_b"]}}))  # fmt: skip
    return root / "ds"


@pytest.fixture(scope="session")
def gate_work(tmp_path_factory) -> Path:
    """One folder per test session (shared by the xdist workers, under a lock) where the published
    model's gate set (benchmarks/gate.py) is rendered once: the gate and the scorer's check use it."""
    from filelock import FileLock

    from benchmarks import gate

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    work = shared / "gate_set"
    with FileLock(str(work) + ".lock"):
        gate.render_gate(work)  # resumable: the second caller finds it complete
    return work
