"""The one table of on-disk layouts: what a folder is (:func:`detect_layout`) and its reader (:func:`open_source`).

Every layout is registered once, here, as a :class:`Layout`: its name (what ``fdn doctor``
reports), a description (what an unrecognised folder's error lists), a ``detect`` test, the
reader that opens it, its ``kind`` and, when the configuration can name it, its
``data.format`` value (fdn.config reads :data:`DATA_FORMATS` from here). Detection tries
the layouts in registration order, so a more specific layout is registered before a more
general one (a release before a sequence folder, a KITTI drive before a KITTI raw root).
Adding a format is one reader module and one :func:`register` call below.

Kinds: ``"sequence"`` (frames of one camera: :class:`SequenceSource`), ``"pairs"`` (the
WoodScape release), ``"collection"`` (folders of sequences: a dataset's manifest, a KITTI
raw root). The users: fdn.sources.doctor (the layout of its report),
fdn.data.snippets (open_sequence, sequences_for_split), ``fdn eval`` (release or sequences).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Protocol, Sequence, runtime_checkable

import numpy as np

from fdn.errors import UserError
from fdn.sources.base import is_woodscape_release
from fdn.sources.dataset import DatasetFolder, is_dataset_folder
from fdn.sources.kitti import KittiDrive, KittiRaw, is_kitti_drive, is_kitti_raw
from fdn.sources.woodscape import SequenceFolder, is_sequence_folder
from fdn.sources.woodscape_release import RELEASE_LAYOUT, WoodScapeRelease

__all__ = [
    "DATA_FORMATS",
    "LAYOUTS",
    "Layout",
    "Source",
    "SequenceSource",
    "detect_layout",
    "layout_for_format",
    "open_source",
    "register",
]

Kind = Literal["sequence", "pairs", "collection"]


@runtime_checkable
class Source(Protocol):
    """What every reader has: its folder ``path`` and ``validate()`` (the whole folder checked before
    work starts; a UserError naming the file and the field)."""

    path: Path

    def validate(self) -> None: ...


@runtime_checkable
class SequenceSource(Source, Protocol):
    """Frames of one camera (SequenceFolder, KittiDrive): ``frames`` (sorted ids), ``camera`` (at the
    stored size), ``rgb(i) -> uint8 [H, W, 3]``, ``vehicle(i) -> {"timestamp": us, "ego_speed": km/h, ...}``,
    ``distance(i) -> float32 [H, W]`` (0 = none), ``T_world_camera(i) -> float64 [4, 4]``; optional
    ground truth raises FileNotFoundError (MissingDataError) when absent."""

    frames: list[int]

    @property
    def camera(self) -> Any: ...

    def rgb(self, i: int) -> np.ndarray: ...

    def vehicle(self, i: int) -> dict: ...

    def distance(self, i: int) -> np.ndarray: ...

    def T_world_camera(self, i: int) -> np.ndarray: ...


@dataclass(frozen=True)
class Layout:
    """One registered layout (see the module docstring)."""

    name: str
    description: str
    kind: Kind
    detect: Callable[[Path], bool]
    open: Callable[[Path], Source]
    data_format: str | None = None  # the data.format value that names it (None: the configuration cannot)


#: name -> Layout, in detection order.
LAYOUTS: dict[str, Layout] = {}


def register(layout: Layout) -> Layout:
    """Add ``layout`` to the table (after the others: it is detected when none before it is)."""
    if layout.name in LAYOUTS or layout.name == "auto":
        raise ValueError(f"fdn.sources.registry: layout {layout.name!r} registered twice (or named 'auto')")
    if layout.data_format is not None and layout.data_format in {l.data_format for l in LAYOUTS.values()}:
        raise ValueError(f"fdn.sources.registry: data.format {layout.data_format!r} names two layouts")
    LAYOUTS[layout.name] = layout
    return layout


# ----------------------------------------------------------------------------- the layouts

register(Layout("woodscape-release", f"a WoodScape release ({RELEASE_LAYOUT})", "pairs",
                is_woodscape_release, WoodScapeRelease, data_format="woodscape-release"))  # fmt: skip
register(Layout("dataset", "a dataset folder with manifest.json {\"splits\": {...}} (fdn synth dataset)", "collection",
                is_dataset_folder, DatasetFolder))  # fmt: skip
register(Layout("kitti-drive", "a raw KITTI drive (image_02/data, oxts/data, ../calib_cam_to_cam.txt)", "sequence",
                is_kitti_drive, KittiDrive, data_format="kitti"))  # fmt: skip
register(Layout("kitti-raw", "a KITTI raw root (<date>/calib_cam_to_cam.txt, <date>/<date>_drive_<id>_sync/)",
                "collection", is_kitti_raw, KittiRaw))  # fmt: skip
register(Layout("sequence", "a sequence folder (calibration.json, rgb/ or rgb_images/, vehicle_data/)", "sequence",
                is_sequence_folder, SequenceFolder, data_format="woodscape"))  # fmt: skip

#: The values of data.format: "auto" (detected per folder) and every registered layout's.
DATA_FORMATS: tuple[str, ...] = ("auto", *(l.data_format for l in LAYOUTS.values() if l.data_format))


# ----------------------------------------------------------------------------- detection and opening


def layout_for_format(fmt: str) -> Layout:
    """The layout a data.format value (or a layout name) names; UserError listing the values."""
    for layout in LAYOUTS.values():
        if fmt in (layout.data_format, layout.name):
            return layout
    raise UserError(f"data.format: must be one of {', '.join(DATA_FORMATS)}, got {fmt!r}")


def detect_layout(path: str | os.PathLike, kinds: Sequence[Kind] | None = None, default: str | None = None) -> str:
    """The name of the first registered layout (of ``kinds``, default all) that ``path`` has.

    None found (or no folder): ``default`` when given (its reader names what is missing),
    else a UserError naming every layout that was tried.
    """
    p = Path(path)
    if not p.is_dir():
        if default is not None:
            return default
        if p.exists():  # "not found" would send the user looking for a path that is there
            raise UserError(f"{p}: is a file, not a folder (expected a data folder)")
        raise UserError(f"{p}: folder not found")
    tried = [l for l in LAYOUTS.values() if kinds is None or l.kind in kinds]
    for layout in tried:
        if layout.detect(p):
            return layout.name
    if default is not None:
        return default
    raise UserError(f"{p}: layout not recognised; expected " + "; or ".join(l.description for l in tried))


def open_source(path: str | os.PathLike, layout: str = "auto", kinds: Sequence[Kind] | None = None,
                default: str | None = None) -> Source:  # fmt: skip
    """The reader of ``path``: ``layout`` a layout name, a data.format value, or "auto"
    (:func:`detect_layout` with ``kinds`` and ``default``)."""
    name = detect_layout(path, kinds, default) if layout == "auto" else layout_for_format(layout).name
    return LAYOUTS[name].open(Path(path))
