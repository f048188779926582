"""Where the reference data lives.

The real WoodScape front-view calibration and image ship inside the package
(fdn/resources, with their source and licence in its README), so a clone or an
installed ``fdn`` needs nothing outside it.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE_DATA = Path(__file__).resolve().parent / "resources"


def default_calibration() -> Path:
    """The real WoodScape front-view calibration (1280x966)."""
    return PACKAGE_DATA / "front.json"


def default_image() -> Path:
    """The real WoodScape front-view image matching default_calibration()."""
    return PACKAGE_DATA / "front.jpg"
