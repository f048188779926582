"""Where the reference data lives.

The project's shared folder (../shared beside the repository, or $FDN_SHARED)
holds the real WoodScape front calibration and image. A copy of the calibration
ships inside the package, so an installed ``fdn`` works without it.
"""

from __future__ import annotations

import os
from pathlib import Path

from fdn.errors import UserError

PACKAGE_DATA = Path(__file__).resolve().parent / "resources"
REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_dir() -> Path | None:
    """The shared folder, or None when it is not there."""
    env = os.environ.get("FDN_SHARED")
    candidate = Path(env) if env else REPO_ROOT.parent / "shared"
    return candidate if candidate.is_dir() else None


def default_calibration() -> Path:
    """The real WoodScape front-view calibration (1280x966)."""
    shared = shared_dir()
    if shared is not None and (shared / "woodscape" / "front.json").is_file():
        return shared / "woodscape" / "front.json"
    return PACKAGE_DATA / "front.json"


def default_image() -> Path | None:
    """The real WoodScape front image matching default_calibration(), if present."""
    shared = shared_dir()
    if shared is not None and (shared / "woodscape" / "front.jpg").is_file():
        return shared / "woodscape" / "front.jpg"
    return None


def require_default_image() -> Path:
    path = default_image()
    if path is None:
        raise UserError("the real WoodScape image (shared/woodscape/front.jpg) is not available; set FDN_SHARED")
    return path
