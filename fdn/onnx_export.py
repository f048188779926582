"""ONNX export of DistanceNet with its distance head, and a JSON sidecar.

``fdn export --checkpoint CKPT --out model.onnx [--size WxH]``

The graph is the whole inference path of the distance network (paper,
"Network Details" and "Implementation Details"): the encoder's input
normalisation, the ResNet encoder (plain or deformable, DCNv2), the
super-resolution decoder and the sigmoid-to-distance head D = a*sigma + b,
a = max - min, b = min, at scale 0 only (full network resolution)::

    image    float32 [B, 3, H, W]  RGB in [0, 1] (8-bit / 255), NCHW, B dynamic
    distance float32 [B, 1, H, W]  metres, Euclidean distance along the pixel's ray

(a pinhole depth checkpoint, ``model.output = "depth"``, exports ``depth``: z in
metres through D = 1 / (a*sigma + b)). H and W are the checkpoint's network
size unless ``--size`` asks for another one (multiples of 32; the network is
fully convolutional, but it learned at its training size, which the sidecar
records).

Deformable convolutions export through the public model: fdn.nn.deform_conv2d
takes a traceable pure-torch path under ``torch.onnx.is_in_onnx_export()``
(grid_sample -> ONNX GridSample, opset >= 16). The exporter is torch's
``torch.export``-based one (``dynamo=True``, the default since torch 2.9): it
fails loudly on data-dependent Python control flow instead of baking one branch
into the graph as the TorchScript tracer would.

The sidecar ``<out>.json`` holds what a consumer needs and that does not depend
on a calibration: input name, size, layout, channel order and value range, the
preprocessing (crop, resize), the output's name, meaning, units and range, and
the network, checkpoint and software it came from. After writing, the model is
run once in onnxruntime (when installed) against torch on a fixed input, and the
maximum relative error is printed and recorded.

Bad input (a missing or foreign checkpoint, a bad size, an unwritable output)
raises :class:`fdn.errors.UserError` naming the file or option.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch import Tensor, nn

from fdn.atomic import atomic_write_bytes, file_sha256, write_json
from fdn.checkpoint import check_output_dir, load_distance_net, resolve_checkpoint
from fdn.config import Config
from fdn.errors import UserError
from fdn.inference import DistancePredictor
from fdn.nn import DistanceNet
from fdn.output_lock import OutputLock

__all__ = [
    "SIDECAR_FORMAT",
    "SIDECAR_VERSION",
    "MIN_OPSET",
    "TOLERANCE",
    "ExportError",
    "DistanceHead",
    "parse_size",
    "sidecar_path",
    "check_export_target",
    "export_lock",
    "export_distance_net",
    "export_checkpoint",
    "verify_onnx",
    ]

SIDECAR_FORMAT = "fdn-distance-onnx"
SIDECAR_VERSION = 1
MIN_OPSET = 16  # ONNX GridSample (the deformable convolutions) needs opset 16
INPUT_NAME = "image"
TOLERANCE = 1e-4  # max relative error onnxruntime vs torch accepted by export_checkpoint


class ExportError(UserError):
    """The exported model disagrees with torch (the message names the checkpoint and the error)."""


class DistanceHead(nn.Module):
    """The exported graph: DistanceNet at scale 0 with its output mapping.

    forward(image [B, 3, H, W] float32 RGB in [0, 1]) -> [B, 1, H, W] distance or depth through the
    net's mapping (linear D = a*sigma + b, inverse D = 1 / (a*sigma + b)) in metres, in
    [net.min_value, net.max_value]. The decoder's coarser heads (scales 1-3) are
    not outputs and are pruned from the ONNX graph.
    """

    def __init__(self, net: DistanceNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: Tensor) -> Tensor:
        sigma = self.net.forward_sigmoid(image)[0]
        return self.net.to_output(sigma)


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """'512x256' -> (512, 256); both positive multiples of 32 (the encoder's stride)."""
    parts = str(text).lower().split("x")
    try:
        if len(parts) != 2:
            raise ValueError
        width, height = int(parts[0]), int(parts[1])
    except ValueError:
        raise UserError(f"{option} {text!r}: expected WIDTHxHEIGHT, e.g. 512x256") from None
    if width < 32 or height < 32 or width % 32 or height % 32:
        raise UserError(f"{option} {text!r}: width and height must be positive multiples of 32 "
                        "(the encoder's stride), e.g. 512x256")
    return width, height


def sidecar_path(out: str | os.PathLike[str]) -> Path:
    """The sidecar next to the model: ``model.onnx`` -> ``model.onnx.json``."""
    out = Path(out)
    return out.with_name(out.name + ".json")


def _check_writable(out: Path) -> None:
    """Fail before the (slow) export when ``out`` cannot be written (its folder is created)."""
    if out.is_dir():
        raise UserError(f"--out {out}: is a folder; give the model's file name, e.g. {out / 'model.onnx'}")
    # the files are replaced atomically (temp file + rename): their folder must be writable
    check_output_dir(out.parent, "--out")


def export_lock(out: str | os.PathLike[str]) -> OutputLock:
    """``fdn export``'s exclusive lock on ``out``: ``.<name>.fdn-export.lock`` beside it (its folder must exist)."""
    out = Path(out)
    return OutputLock(out.parent, f".{out.name}.fdn-export.lock", "fdn export", target=out,
                      hint="wait for it or choose another --out")  # fmt: skip


def _is_fdn_sidecar(path: Path) -> bool:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("format") == SIDECAR_FORMAT


def check_export_target(out: str | os.PathLike[str], overwrite: bool = False) -> Path:
    """Before the export: ``out`` can be written (its folder is created) and is not someone else's file.

    An existing ``out`` or sidecar is replaced only when it is a previous export (an fdn
    sidecar beside it, or the export's lock file) or with ``overwrite``; otherwise one
    line naming the file. Call it before taking :func:`export_lock`.
    """
    out = Path(out)
    _check_writable(out)
    sidecar = sidecar_path(out)
    existing = [p for p in (out, sidecar) if p.exists()]
    previous = _is_fdn_sidecar(sidecar) or export_lock(out).path.exists()
    if existing and not previous and not overwrite:
        raise UserError(f"--out {out}: {existing[0]} exists and was not written by fdn export (no fdn sidecar "
                        f"{sidecar.name}); choose another file name or give --overwrite to replace it")  # fmt: skip
    return out


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Silence the exporter's per-op chatter (missing torchvision symbolics, version notes)."""
    loggers = [logging.getLogger(name) for name in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def export_distance_net(net: DistanceNet, width: int, height: int, dynamic_batch: bool = True) -> bytes:
    """Serialised ONNX model (bytes) of ``DistanceHead(net)`` for [B, 3, height, width] input.

    The network is exported in float32, eval mode, on the CPU; ``net`` itself is
    left unchanged. The output is named after the quantity: ``distance`` or ``depth``.
    """
    head = DistanceHead(copy.deepcopy(net).float().cpu().eval())
    example = torch.rand(1 if not dynamic_batch else 2, 3, height, width, generator=torch.Generator().manual_seed(0))
    dynamic_shapes = ({0: torch.export.Dim("batch")},) if dynamic_batch else None
    with _quiet_exporter(), torch.no_grad():
        try:
            program = torch.onnx.export(head, (example,), input_names=[INPUT_NAME], output_names=[net.output],
                                        dynamo=True, verbose=False, dynamic_shapes=dynamic_shapes)
        except ImportError as e:  # onnxscript / onnx missing
            raise UserError(f"ONNX export needs the 'export' extra (pip install 'fdn[export]'): {e}") from None
    proto = program.model_proto
    opset = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), 0)
    if opset < MIN_OPSET:  # GridSample of the deformable convolutions
        raise RuntimeError(f"the exporter wrote opset {opset}; fdn needs >= {MIN_OPSET}")
    return proto.SerializeToString()


def verify_onnx(model: bytes | str | os.PathLike[str], net: DistanceNet, width: int, height: int,
                batch: int = 2, threads: int | None = None) -> dict[str, Any]:
    """Run ``model`` in onnxruntime (CPU) and ``net`` through fdn.inference.DistancePredictor on one fixed input.

    The input is a seeded uniform [batch, 3, height, width] image in [0, 1].
    Returns {"onnxruntime": version, "max_relative_error": max |ort - torch| / |torch|
    over every output value, "max_abs_error_m", "input": description}.
    """
    import onnxruntime as ort

    image = torch.rand(batch, 3, height, width, generator=torch.Generator().manual_seed(1234))
    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    source = model if isinstance(model, bytes) else str(model)
    session = ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
    got = session.run(None, {INPUT_NAME: image.numpy()})[0]
    # the torch side is the one inference path of fdn (what fdn eval and fdn predict run)
    want = DistancePredictor(net.float().cpu(), net.output).predict(image, None, net.output).numpy()
    if got.shape != want.shape:
        raise RuntimeError(f"onnxruntime output shape {got.shape} differs from torch's {want.shape}")
    err = np.abs(got.astype(np.float64) - want.astype(np.float64))
    return {"onnxruntime": ort.__version__, "max_relative_error": float(np.max(err / np.abs(want))),
            "max_abs_error_m": float(np.max(err)),
            "input": f"torch.rand({batch}, 3, {height}, {width}), generator seed 1234"}


def _software() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"torch": torch.__version__}
    for name in ("onnx", "onnxscript", "fdn"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


def build_sidecar(cfg: Config, net: DistanceNet, width: int, height: int, model: bytes, out: Path,
                  checkpoint: Path, state: dict[str, Any], verification: dict[str, Any] | None) -> dict[str, Any]:
    """The sidecar dict: every calibration-independent fact a consumer of the model needs."""
    import onnx

    proto = onnx.load_from_string(model)
    opset = next(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx"))
    d, m = cfg.data, cfg.model
    mapping = {"linear": "D = a * sigmoid + b with a = max - min, b = min (inside the graph)",
               "inverse": "D = 1 / (a * sigmoid + b) with a = 1/min - 1/max, b = 1/max (inside the graph)"}[net.mapping]
    if net.output == "distance":
        quantity = {
            "name": "distance",
            "meaning": "Euclidean distance from the camera centre to the surface seen by the pixel, along the "
                       "pixel's ray (the norm of the camera-frame point, not its depth z)",
            "mapping": mapping,
        }
    else:
        quantity = {
            "name": "depth",
            "meaning": "depth z along the optical axis of the pinhole camera (distance = depth / cos(angle to "
                       "the axis) needs the calibration)",
            "mapping": mapping,
        }
    return {
        "format": SIDECAR_FORMAT,
        "format_version": SIDECAR_VERSION,
        "model_file": out.name,
        "model_sha256": hashlib.sha256(model).hexdigest(),
        "onnx": {"opset": opset, "ir_version": proto.ir_version, "producer": f"{proto.producer_name} "
                 f"{proto.producer_version}".strip()},
        "input": {
            "name": INPUT_NAME,
            "dtype": "float32",
            "layout": "NCHW",
            "shape": ["batch", 3, height, width],
            "width": width,
            "height": height,
            "channel_order": "RGB",
            "value_range": [0.0, 1.0],
            "normalisation": "8-bit RGB divided by 255 (16-bit by 65535), no mean/std subtraction: the graph "
                             "normalises internally with (x - 0.45) / 0.225",
        },
        "preprocessing": {
            "crop": list(d.crop) or None,
            "crop_reference": list(d.crop_reference) or None,
            "crop_note": "crop = [x0, y0, width, height] in pixels of an image of crop_reference = [W, H] "
                         "(scaled to the recording's size and rounded; no crop_reference: the recording's own "
                         "pixels; null: no crop)",
            "resize": f"crop, then resize to {width}x{height}: area averaging when shrinking, bilinear when "
                      "enlarging, pixel centres on integers (cv2.resize INTER_AREA / INTER_LINEAR)",
            "camera": "the network sees the calibration cropped and resized the same way "
                      "(fdn.data.preprocessing.network_camera); pixels outside its field of view carry no meaning",
        },
        "output": {
            "name": quantity["name"],
            "dtype": "float32",
            "shape": ["batch", 1, height, width],
            "scale": 0,
            "meaning": quantity["meaning"],
            "units": "metres",
            "min": net.min_value,
            "max": net.max_value,
            "mapping": quantity["mapping"],
        },
        "network": {
            "architecture": "DistanceNet",
            "num_layers": m.num_layers,
            "deformable": bool(m.deformable),
            "norm": m.norm,
            "upsample": m.upsample,
            "trained_size": [d.width, d.height],
        },
        "checkpoint": {
            "file": checkpoint.name,
            "sha256": file_sha256(checkpoint),
            "step": state.get("step"),
            "epoch": state.get("epoch"),
        },
        "verification": verification,
        "software": _software(),
    }


def export_checkpoint(checkpoint: str | os.PathLike[str], out: str | os.PathLike[str],
                      size: tuple[int, int] | None = None, verify: bool = True,
                      dynamic_batch: bool = True, tolerance: float = TOLERANCE) -> dict[str, Any]:
    """Export a checkpoint's DistanceNet to ``out`` (ONNX) and ``sidecar_path(out)`` (JSON).

    size: (width, height) of the exported input, multiples of 32; None = the
    checkpoint's network size. verify: compare onnxruntime with torch once
    (skipped, with a note in the sidecar, when onnxruntime is not installed);
    a maximum relative error above ``tolerance`` raises :class:`ExportError` and
    writes nothing. Returns the sidecar dict. Both files are written atomically.
    """
    out, checkpoint = Path(out), resolve_checkpoint(checkpoint)  # 'published': the shipped model
    _check_writable(out)
    net, cfg, state = load_distance_net(checkpoint, "cpu")
    width, height = size if size is not None else (cfg.data.width, cfg.data.height)
    if width % 32 or height % 32:
        raise UserError(f"checkpoint {checkpoint}: network size {width}x{height} is not a multiple of 32; "
                        "pass --size WxH")
    model = export_distance_net(net, width, height, dynamic_batch=dynamic_batch)
    verification: dict[str, Any] | None
    if verify:
        try:
            verification = verify_onnx(model, net, width, height, batch=2 if dynamic_batch else 1)
        except ImportError:
            verification = {"skipped": "onnxruntime is not installed"}
        else:
            if not verification["max_relative_error"] <= tolerance:
                raise ExportError(f"checkpoint {checkpoint}: onnxruntime and torch disagree (max relative error "
                                  f"{verification['max_relative_error']:.2e} > {tolerance:g}); nothing written")
    else:
        verification = None
    sidecar = build_sidecar(cfg, net, width, height, model, out, checkpoint, state, verification)
    try:
        atomic_write_bytes(out, model)
        write_json(sidecar_path(out), sidecar)
    except OSError as e:
        raise UserError(f"--out {out}: cannot write ({e.strerror or e})") from None
    return sidecar
