"""Field-of-view figures of a fisheye camera (any model): what ``fdn camera``, ``fdn doctor`` and the demo print."""

from __future__ import annotations

import math

from typing import Any

__all__ = ["describe"]


def describe(camera: Any) -> dict[str, Any]:
    """Field-of-view figures of a fisheye camera (degrees and pixels): WoodScape's polynomial
    (fdn.geometry.camera.FisheyeCamera) or a central model (fdn.geometry.central); radii are
    pixels along the image's x axis."""
    fov = camera.fov_degrees()
    theta = camera.pixel_theta()
    rho_90 = float(camera.rho_numpy(math.pi / 2))
    return {
        "model": getattr(camera, "MODEL", "radial_poly"),
        "width": camera.width,
        "height": camera.height,
        "fov_horizontal_deg": fov["horizontal"],
        "fov_vertical_deg": fov["vertical"],
        "fov_diagonal_deg": fov["diagonal"],
        "theta_image_deg": math.degrees(camera.theta_image),
        "theta_max_deg": math.degrees(camera.theta_max),
        "image_circle_90deg_radius_px": rho_90,
        "model_circle_radius_px": camera.rho_limit,
        "image_corner_radius_px": camera.image_radius,
        "fraction_pixels_beyond_90deg": float((theta > math.pi / 2).mean()),
    }
