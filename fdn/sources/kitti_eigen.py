"""KITTI's test splits as released: monodepth2's split files, Velodyne scans, depth-benchmark maps.

The readers of the two standard test splits of the pinhole variant (the protocol
that scores them is fdn.evaluation.kitti_eigen, which documents both):

``eigen``
    The Eigen et al. test files (monodepth2's splits/eigen/test_files.txt: 697 lines
    ``2011_09_26/2011_09_26_drive_0002_sync 0000000069 l``); ground truth is the raw
    Velodyne scan projected into image_02 as monodepth2's export_gt_depth.py does
    (:func:`velodyne_depth_map`).
``eigen_benchmark``
    The 652 test files of monodepth2's splits/eigen_benchmark with the depth
    benchmark's annotated maps (``proj_depth/groundtruth/image_02/*.png``, uint16 /
    256 m), in the benchmark's own tree or merged into the raw drives.

:class:`KittiEigenSplit` checks every file when it opens; a missing one fails
naming the file and the split-file line.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fdn.errors import UserError
from fdn.sources.base import FormatError, MissingDataError, read_rgb
from fdn.sources.kitti import read_calib_cam_to_cam, read_calib_fields, read_depth_png

__all__ = [
    "KITTI_SPLITS",
    "KittiTestItem",
    "KittiEigenSplit",
    "read_test_files",
    "read_velodyne",
    "velodyne_depth_map",
]

#: Standard sizes of the two test splits (monodepth2's splits/<name>/test_files.txt).
KITTI_SPLITS: dict[str, dict[str, Any]] = {
    "eigen": {"images": 697, "ground_truth": "Velodyne scans projected (export_gt_depth)"},
    "eigen_benchmark": {"images": 652, "ground_truth": "depth benchmark proj_depth/groundtruth"},
}


@dataclass(frozen=True)
class KittiTestItem:
    folder: str  # "2011_09_26/2011_09_26_drive_0002_sync"
    frame: int
    line: int  # line number in the split file

    @property
    def date(self) -> str:
        return self.folder.split("/")[0]

    @property
    def drive(self) -> str:
        return self.folder.split("/")[-1]

    @property
    def name(self) -> str:
        return f"{self.frame:010d}"


def read_test_files(path: str | os.PathLike) -> list[KittiTestItem]:
    """monodepth2 split file (``<date>/<drive> <frame> l`` per line) -> items; FormatError names the line."""
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"{path}: split file not found")
    items = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) not in (2, 3) or "/" not in parts[0] or not parts[1].isdigit():
            raise FormatError(f"{path}: line {n}: expected '<date>/<drive> <frame> l', got {line.strip()!r}")
        if len(parts) == 3 and parts[2] != "l":
            raise FormatError(f"{path}: line {n}: side {parts[2]!r}: only the left colour camera (l, image_02) is evaluated")
        items.append(KittiTestItem(parts[0].strip("/"), int(parts[1]), n))
    if not items:
        raise FormatError(f"{path}: no test files listed")
    return items


def read_velodyne(path: str | os.PathLike) -> np.ndarray:
    """velodyne_points/data/*.bin -> float32 [N, 4] (x forward, y left, z up, reflectance)."""
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"{path}: file not found")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise FormatError(f"{path}: {raw.size} float32 values, not a multiple of 4 (x, y, z, reflectance)")
    return raw.reshape(-1, 4)


def velodyne_depth_map(
    points: np.ndarray, T_cam0_velo: np.ndarray, R_rect_00: np.ndarray, P_rect_02: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Project Velodyne points into image_02 as the standard export does -> float32 [H, W], 0 = none.

    points [N, >=3] (velodyne frame); T_cam0_velo [4, 4] (calib_velo_to_cam R, T);
    R_rect_00 [3, 3]; P_rect_02 [3, 4]. Points with x < 0 are dropped; the pixel is
    (round(u) - 1, round(v) - 1) with (u, v) = dehomogenised P_rect_02 R_rect_00 T X;
    the depth stored is the point's velodyne x; each pixel keeps its smallest depth.
    """
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[pts[:, 0] >= 0]
    R = np.eye(4)
    R[:3, :3] = R_rect_00
    P = np.asarray(P_rect_02, dtype=np.float64) @ R @ np.asarray(T_cam0_velo, dtype=np.float64)
    hom = np.concatenate([pts[:, :3], np.ones((len(pts), 1))], axis=1)
    uvw = hom @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(uvw[:, 0] / uvw[:, 2]) - 1
        v = np.round(uvw[:, 1] / uvw[:, 2]) - 1
    ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u < width) & (v < height)
    depth = np.full((height, width), np.inf)
    np.minimum.at(depth, (v[ok].astype(np.int64), u[ok].astype(np.int64)), pts[ok, 0])
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth.astype(np.float32)


class KittiEigenSplit:
    """The test images and ground truth of ``split`` ("eigen" or "eigen_benchmark").

    ``raw``: the KITTI raw root (``<date>/<date>_drive_<id>_sync/image_02/data``);
    ``benchmark``: the depth benchmark's data_depth_annotated root (eigen_benchmark;
    None: looked for inside the raw drives). Every file is checked when the split
    opens: a missing one fails naming the file (and the split-file line).
    """

    def __init__(
        self,
        raw: str | os.PathLike,
        split: str,
        split_file: str | os.PathLike,
        benchmark: str | os.PathLike | None = None,
    ) -> None:
        if split not in KITTI_SPLITS:
            raise UserError(f"--split: unknown KITTI split {split!r} (splits: {', '.join(KITTI_SPLITS)})")
        self.raw, self.split, self.split_file = Path(raw), split, Path(split_file)
        self.benchmark = Path(benchmark) if benchmark is not None else None
        if not self.raw.is_dir():
            raise MissingDataError(f"{self.raw}: KITTI raw folder not found")
        if self.benchmark is not None and not self.benchmark.is_dir():
            raise MissingDataError(f"{self.benchmark}: depth benchmark folder not found")
        self.items = read_test_files(self.split_file)
        self._calib: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]] = {}
        for it in self.items:
            where = f"{self.split_file}: line {it.line}"
            if not self.image_path(it).is_file():
                raise MissingDataError(f"{self.image_path(it)}: image not found ({where})")
            self.ground_truth_path(it)  # raises naming what it looked for

    @property
    def standard_size(self) -> int:
        return int(KITTI_SPLITS[self.split]["images"])

    def image_path(self, it: KittiTestItem) -> Path:
        base = self.raw / it.folder / "image_02" / "data"
        png = base / f"{it.name}.png"
        jpg = base / f"{it.name}.jpg"  # monodepth2 users often convert to jpg
        return png if png.is_file() or not jpg.is_file() else jpg

    def ground_truth_path(self, it: KittiTestItem) -> Path:
        where = f"{self.split_file}: line {it.line}"
        if self.split == "eigen":
            p = self.raw / it.folder / "velodyne_points" / "data" / f"{it.name}.bin"
            if not p.is_file():
                raise MissingDataError(f"{p}: Velodyne scan not found ({where}; the eigen split needs velodyne_points)")
            return p
        rel = Path("proj_depth") / "groundtruth" / "image_02" / f"{it.name}.png"
        candidates = []
        if self.benchmark is not None:
            candidates += [self.benchmark / s / it.drive / rel for s in ("train", "val")]
            candidates += [self.benchmark / it.drive / rel]
        candidates.append(self.raw / it.folder / rel)
        for c in candidates:
            if c.is_file():
                return c
        raise MissingDataError(
            f"{where}: no depth-benchmark ground truth for {it.folder} {it.name} (looked for "
            f"{', '.join(str(c) for c in candidates)}); give the data_depth_annotated root with --benchmark"
        )

    def _calibration(self, it: KittiTestItem) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
        if it.date not in self._calib:
            cam = read_calib_fields(self.raw / it.date / "calib_cam_to_cam.txt",
                                    {"R_rect_00": 9, "P_rect_02": 12, "S_rect_02": 2})  # fmt: skip
            velo = read_calib_fields(self.raw / it.date / "calib_velo_to_cam.txt", {"R": 9, "T": 3})
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = velo["R"].reshape(3, 3), velo["T"]
            size = (int(cam["S_rect_02"][0]), int(cam["S_rect_02"][1]))
            self._calib[it.date] = (T, cam["R_rect_00"].reshape(3, 3), cam["P_rect_02"].reshape(3, 4), size)
        return self._calib[it.date]

    def camera(self, it: KittiTestItem) -> Any:
        """The rectified image_02 PinholeCamera of the item's date (K = P_rect_02[:, :3], S_rect_02)."""
        return read_calib_cam_to_cam(self.raw / it.date / "calib_cam_to_cam.txt", "02")

    def ground_truth(self, it: KittiTestItem) -> np.ndarray:
        """float32 [H, W] depth in metres, 0 = none (Velodyne projection or benchmark map)."""
        path = self.ground_truth_path(it)
        if self.split == "eigen":
            T, R, P, (w, h) = self._calibration(it)
            return velodyne_depth_map(read_velodyne(path), T, R, P, w, h)
        return read_depth_png(path)

    def rgb(self, it: KittiTestItem) -> np.ndarray:
        """uint8 [H, W, 3] RGB of the test image (fdn.sources.base.read_rgb: the readers' one rule for frames)."""
        return read_rgb(self.image_path(it))

    def __len__(self) -> int:
        return len(self.items)
