"""Calibration files of every camera model: WoodScape JSON (any ``intrinsic.model``), OpenCV fisheye, KITTI-360.

:func:`load_camera` reads

* a WoodScape-layout JSON: ``intrinsic.model`` ``radial_poly`` (WoodScape's polynomial,
  fdn.geometry.camera.FisheyeCamera) or ``kannala_brandt``, ``unified``, ``eucm``,
  ``double_sphere`` (fdn.geometry.central);
* an OpenCV fisheye calibration (``cv2.fisheye``: Kannala-Brandt), YAML as
  ``cv::FileStorage`` writes it or JSON: ``camera_matrix`` (or ``K``), 3x3;
  ``distortion_coefficients`` (or ``D``), 4 numbers; ``image_width``, ``image_height``
  (or ``width``, ``height``);
* KITTI-360's fisheye YAML (``image_02.yaml``, ``image_03.yaml``: ``model_type: MEI``,
  ``mirror_parameters.xi``, ``distortion_parameters.k1 k2 p1 p2``,
  ``projection_parameters.gamma1 gamma2 u0 v0``): the unified model with distortion.

Every bad or missing field is a CalibrationError naming the file and the field.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from fdn.geometry.camera import CalibrationError, CameraModel
from fdn.geometry.central import KannalaBrandtCamera, UnifiedCamera
from fdn.sources.base import load_calibration, read_json

__all__ = ["CALIBRATION_FORMATS", "load_camera", "read_kitti360_fisheye", "read_opencv_fisheye"]

CALIBRATION_FORMATS = ("WoodScape JSON (intrinsic.model radial_poly, kannala_brandt, unified, eucm, double_sphere)",
                       "OpenCV fisheye YAML / JSON (camera_matrix, distortion_coefficients)",
                       "KITTI-360 fisheye YAML (model_type: MEI)")  # fmt: skip


def _yaml(path: Path) -> Any:
    """A cv::FileStorage YAML file (what OpenCV and KITTI-360 write); CalibrationError naming the file."""
    import cv2

    text = path.read_text(encoding="utf-8", errors="replace")
    if not text.lstrip().startswith("%YAML"):
        text = "%YAML:1.0\n" + text  # FileStorage wants its header
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as e:  # OpenCV's parser raises either on malformed YAML
        reason = (str(e).strip().splitlines() or ["parse error"])[-1]
        raise CalibrationError(f"{path}: not a readable YAML calibration ({reason})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable YAML calibration")
    return fs


def _real(node: Any, path: Path, field: str) -> float:
    if node is None or node.empty():
        raise CalibrationError(f"{path}: missing field '{field}'")
    value = node.real()
    if not math.isfinite(value):
        raise CalibrationError(f"{path}: field '{field}' must be a finite number")
    return float(value)


def _matrix(value: Any, path: Path, field: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: field '{field}' must be numbers") from None
    if a.size != int(np.prod(shape)) or not np.isfinite(a).all():
        raise CalibrationError(f"{path}: field '{field}' must be {'x'.join(map(str, shape))} finite numbers, got {a.size}")
    return a.reshape(shape)


def read_kitti360_fisheye(path: str | os.PathLike, fs: Any = None) -> UnifiedCamera:
    """KITTI-360's image_02.yaml / image_03.yaml (Mei's model) -> UnifiedCamera (``fs``: the file, already parsed)."""
    path = Path(path)
    fs = fs if fs is not None else _yaml(path)
    model = fs.getNode("model_type").string()
    if model.upper() != "MEI":
        raise CalibrationError(f"{path}: field 'model_type' is {model!r}; a KITTI-360 fisheye file has MEI")
    size = [int(_real(fs.getNode(k), path, k)) for k in ("image_width", "image_height")]
    xi = _real(fs.getNode("mirror_parameters").getNode("xi"), path, "mirror_parameters.xi")
    dist = {k: _real(fs.getNode("distortion_parameters").getNode(k), path, f"distortion_parameters.{k}")
            for k in ("k1", "k2", "p1", "p2")}  # fmt: skip
    proj = {k: _real(fs.getNode("projection_parameters").getNode(k), path, f"projection_parameters.{k}")
            for k in ("gamma1", "gamma2", "u0", "v0")}  # fmt: skip
    name = fs.getNode("camera_name").string() or path.stem
    return UnifiedCamera(*size, proj["gamma1"], proj["gamma2"], proj["u0"], proj["v0"], {"xi": xi, **dist},
                         name=name, source=path)  # fmt: skip


def read_opencv_fisheye(path: str | os.PathLike, fs: Any = None) -> KannalaBrandtCamera:
    """An OpenCV fisheye calibration (YAML or JSON: K, D, image size) -> KannalaBrandtCamera (``fs``: the YAML, parsed)."""
    path = Path(path)
    if fs is None and path.suffix.lower() == ".json":
        data = read_json(path)

        def get(*keys: str) -> Any:
            for k in keys:
                if isinstance(data, dict) and k in data:
                    return data[k]
            raise CalibrationError(f"{path}: missing field '{keys[0]}'")
    else:
        fs = fs if fs is not None else _yaml(path)

        def get(*keys: str) -> Any:
            for k in keys:
                node = fs.getNode(k)
                if node.empty():
                    continue
                if node.isMap():  # an !!opencv-matrix
                    m = node.mat()
                    if m is None:
                        raise CalibrationError(f"{path}: field '{k}' is not an OpenCV matrix (rows, cols, dt, data)")
                    return m
                if node.isSeq():
                    return [node.at(i).real() for i in range(node.size())]
                return node.real()
            raise CalibrationError(f"{path}: missing field '{keys[0]}'")
    K = _matrix(get("camera_matrix", "K"), path, "camera_matrix", (3, 3))
    D = _matrix(get("distortion_coefficients", "D"), path, "distortion_coefficients", (4,))
    width, height = (int(_matrix(get(*keys), path, keys[0], (1,))[0]) for keys in (("image_width", "width"),
                                                                                   ("image_height", "height")))  # fmt: skip
    if abs(K[0, 1]) > 1e-12 or np.any(K[2] != (0.0, 0.0, 1.0)) or K[1, 0] != 0:
        raise CalibrationError(f"{path}: field 'camera_matrix' must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    return KannalaBrandtCamera(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], tuple(D), name=path.stem, source=path)


def load_camera(path: str | os.PathLike) -> CameraModel:
    """Any calibration file of :data:`CALIBRATION_FORMATS` -> its camera model (module docstring)."""
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml"):
        fs = _yaml(path)  # parsed once, read by the reader of its kind
        if not fs.getNode("model_type").empty():
            return read_kitti360_fisheye(path, fs)
        return read_opencv_fisheye(path, fs)
    if path.suffix.lower() == ".json" and path.is_file():
        data = read_json(path)
        if isinstance(data, dict) and "intrinsic" not in data and ("K" in data or "camera_matrix" in data):
            return read_opencv_fisheye(path)
    return load_calibration(path)  # the WoodScape layout, any intrinsic.model
