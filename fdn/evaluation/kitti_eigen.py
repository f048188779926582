"""KITTI as released: the Eigen test split with Velodyne ground truth, and eigen_benchmark.

Two standard test protocols for the paper's pinhole variant, on the folders as
KITTI distributes them:

``eigen``
    The Eigen et al. test files (monodepth2's splits/eigen/test_files.txt: 697
    lines ``2011_09_26/2011_09_26_drive_0002_sync 0000000069 l``). Ground truth is
    the raw Velodyne scan of the frame projected into image_02 as monodepth2's
    export_gt_depth.py does it: the velodyne -> camera 0 pose of
    ``<date>/calib_velo_to_cam.txt`` (R, T), the rectification R_rect_00 and
    P_rect_02 of ``<date>/calib_cam_to_cam.txt``; points with velodyne x >= 0 (in
    front of the sensor); pixel (round(u) - 1, round(v) - 1) (numpy rounding, the
    "-1" of KITTI's MATLAB devkit); the stored depth is the point's velodyne x
    (the export's ``vel_depth``); several points in a pixel keep the nearest. The
    export finds duplicates through a linear index row * (W - 1) + col - 1 that
    also merges pixel (r, W - 1) with (r + 1, 0); here every pixel keeps its own
    nearest point. The two differ only in columns 0 and W - 1, outside the Eigen
    crop, so the metrics are the same. Evaluated inside the Garg/Eigen crop on
    ground truth in (1e-3, 80) m.
``eigen_benchmark``
    The 652 test files of monodepth2's splits/eigen_benchmark with the depth
    benchmark's annotated maps (``proj_depth/groundtruth/image_02/*.png``, uint16 /
    256 m). The benchmark ships them in its own tree
    ``data_depth_annotated/{train,val}/<drive>/proj_depth/groundtruth/image_02/``;
    give that root separately, or merge it into the raw drives. Evaluated on every
    pixel with ground truth (> 0), no crop.

For both (monodepth2's protocol): the prediction is resized to the ground truth's
size (bilinear, on the inverse depth), scaled per image by median(gt) /
median(pred) over the evaluated pixels, clamped to [1e-3, 80] m; the metrics are
means over images. The paper's KITTI figures (Abs Rel 0.117, RMSE 4.739) were
measured on ``eigen`` (697 images, Velodyne): reports put them beside that split
only, and name the split and its size.

    fdn eval --checkpoint CKPT --kitti-split eigen --data KITTI_RAW \
        --split-file monodepth2/splits/eigen/test_files.txt [--out DIR]
    fdn eval ... --kitti-split eigen_benchmark --split-file .../eigen_benchmark/test_files.txt \
        --benchmark data_depth_annotated
"""

from __future__ import annotations

import os
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from fdn.data.preprocessing import scaled_crop
from fdn.errors import UserError
from fdn.evaluation.engine import EvalFrame, Protocol, run
from fdn.evaluation.metrics import METRIC_NAMES, distance_metrics, eigen_crop_mask
from fdn.inference import DistancePredictor, prepare
from fdn.sources.kitti_eigen import KITTI_SPLITS, KittiEigenSplit, KittiTestItem

__all__ = ["MIN_DEPTH", "MAX_DEPTH", "KittiAccumulator", "evaluate_split", "evaluate_checkpoint"]

MIN_DEPTH, MAX_DEPTH = 1e-3, 80.0


def _image_metrics(pred: np.ndarray, gt: np.ndarray, split: str) -> dict[str, float] | None:
    """monodepth2's per-image protocol; None when the image has no evaluated pixel."""
    if split == "eigen":
        mask = (gt > MIN_DEPTH) & (gt < MAX_DEPTH) & eigen_crop_mask(*gt.shape)
    else:
        mask = gt > 0
    if not mask.any():
        return None
    p, g = pred[mask].astype(np.float64), gt[mask].astype(np.float64)
    ratio = float(np.median(g) / np.median(p))
    p = np.clip(p * ratio, MIN_DEPTH, MAX_DEPTH)
    # the clamp is done; a cap above every gt value keeps fdn.evaluation.metrics from masking or clamping again
    m = distance_metrics(p, g, cap=max(MAX_DEPTH, float(g.max())), min_distance=min(MIN_DEPTH, float(g.min())) / 2)
    m["scale"] = ratio
    return m


class KittiAccumulator:
    """monodepth2's per-image scorer of a KITTI split, behind fdn.evaluation.engine's accumulator interface.

    ``add(pred, gt)`` (depth at the ground truth's size) -> {MAX_DEPTH: metrics, or None
    when the image has no evaluated pixel: skipped}. The split decides the pixels
    (eigen: ground truth in (1e-3, 80) m inside the Eigen crop; eigen_benchmark:
    every pixel with ground truth), so ``valid`` is not used.
    """

    def __init__(self, split: str) -> None:
        self.split = split
        self.per_image: list[dict[str, Any]] = []
        self.skipped = 0

    def add(self, pred: Any, gt: Any, valid: Any = None, name: str | None = None) -> dict[float, dict[str, float] | None]:
        m = _image_metrics(np.asarray(pred), np.asarray(gt), self.split)
        if m is None:
            self.skipped += 1
        else:
            self.per_image.append({"image": name, **m})
        return {MAX_DEPTH: m}


def _split_frames(split: KittiEigenSplit, items: Sequence[KittiTestItem]) -> Iterator[EvalFrame]:
    for it in items:
        yield EvalFrame(f"{it.folder} {it.name}", None, None, split.ground_truth(it), meta=it)


def evaluate_split(
    split: KittiEigenSplit, predict: Callable[[np.ndarray, KittiTestItem], np.ndarray], max_images: int = 0
) -> dict[str, Any]:
    """Evaluate ``predict(rgb uint8 [H, W, 3], item) -> depth [h, w]`` metres (any h, w) on the split.

    The depth is resized to the ground truth's size bilinearly on its inverse (as
    monodepth2 resizes disparities). Returns {"split", "images", "standard_images",
    "skipped", "metrics" (means over images), "scale_median", "scale_std", "per_image"}.
    """
    items = split.items if not max_images else split.items[:max_images]

    def predict_frames(frames: Sequence[EvalFrame]) -> list[np.ndarray]:
        out = []
        for f in frames:
            depth = np.asarray(predict(split.rgb(f.meta), f.meta), dtype=np.float32)
            if not (np.isfinite(depth).all() and (depth > 0).all()):
                raise ValueError(f"{split.image_path(f.meta)}: the prediction has non-positive or non-finite depths")
            out.append(depth)
        return out

    protocol = Protocol(f"KITTI {split.split}", "depth", "inverse", (MAX_DEPTH,), median_scaling=True)
    tally = run(predict_frames, _split_frames(split, items), protocol, accumulator=lambda: KittiAccumulator(split.split))
    per_image = tally.accumulator.per_image
    if not per_image:
        raise UserError(f"{split.split_file}: no image with ground truth to evaluate")
    scales = np.array([m["scale"] for m in per_image])
    return {
        "split": split.split,
        "ground_truth": KITTI_SPLITS[split.split]["ground_truth"],
        "images": len(per_image),
        "standard_images": split.standard_size,
        "listed": len(split.items),
        "skipped": tally.accumulator.skipped,
        "metrics": {k: float(np.mean([m[k] for m in per_image])) for k in METRIC_NAMES},
        "scale_median": float(np.median(scales)),
        "scale_std": float(np.std(scales / np.median(scales))),
        "per_image": per_image,
    }


def evaluate_checkpoint(
    checkpoint: str | os.PathLike,
    raw: str | os.PathLike,
    split: str,
    split_file: str | os.PathLike,
    benchmark: str | os.PathLike | None = None,
    device: str = "auto",
    max_images: int = 0,
) -> dict[str, Any]:
    """A depth (or distance) checkpoint on a KITTI test split (image cropped / resized as in training)."""
    data = KittiEigenSplit(raw, split, split_file, benchmark)
    predictor = DistancePredictor.from_checkpoint(checkpoint, device)
    cfg = predictor.cfg

    def predict(rgb: np.ndarray, it: KittiTestItem) -> np.ndarray:
        cam = data.camera(it)
        image, net_camera = prepare(rgb, cam, scaled_crop(cfg.data, cam.width, cam.height), cfg.data.width,
                                    cfg.data.height)  # fmt: skip
        return predictor.predict_frame(image, net_camera, "depth").numpy()

    results = evaluate_split(data, predict, max_images)
    results["checkpoint"] = str(checkpoint)
    return results
