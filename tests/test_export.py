"""fdn export: the ONNX graph run in onnxruntime against the torch model, plain and deformable.

The reference is the eager torch DistanceNet (scale 0, distance head) on fixed
inputs: a seeded random image and the real WoodScape front image, preprocessed as
fdn predict does. The deformable network's offset branches are randomised (offsets
of a few pixels, masks away from 1) so that the exported GridSample path is
exercised; the test checks that those offsets change the output far more than
the tolerance, so an export that ignored them would fail.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

import onnx  # noqa: E402

from fdn.checkpoint import build_networks, save_model_checkpoint  # noqa: E402
from fdn.config import load_config  # noqa: E402
from fdn.data.preprocessing import preprocess_image, scaled_crop  # noqa: E402
from fdn.errors import UserError  # noqa: E402
from fdn.nn import DeformConv2d  # noqa: E402
from fdn.onnx_export import MIN_OPSET, parse_size, sidecar_path  # noqa: E402
from fdn_cli import main as fdn_main  # noqa: E402

WIDTH, HEIGHT = 96, 64  # the smoke preset's network size (multiples of 32)
TOLERANCE = 1e-4  # max relative error, onnxruntime vs torch


def _randomise_offsets(net: torch.nn.Module, seed: int) -> int:
    """Give every DeformConv2d offset branch random weights: fractional offsets of up to ~2 px, masks != 1.

    The bias sets per-tap offsets in (-2, 2) px (bilinear interpolation, samples
    off the image border); a small weight makes them vary over the image. Larger
    data-dependent offsets make the random network chaotic (float32 and float64
    torch then disagree by more than the tolerance), which tests nothing.
    """
    gen = torch.Generator().manual_seed(seed)
    count = 0
    with torch.no_grad():
        for module in net.modules():
            if isinstance(module, DeformConv2d):
                w, b = module.offset_conv.weight, module.offset_conv.bias
                fan_in = w.shape[1] * w.shape[2] * w.shape[3]
                w.copy_(torch.randn(w.shape, generator=gen) * (0.1 / fan_in**0.5))
                b.copy_(torch.rand(b.shape, generator=gen) * 4.0 - 2.0)
                count += 1
    return count


@pytest.fixture(scope="module", params=["plain", "deformable", "inverse"])
def exported(request, tmp_path_factory):
    deformable = request.param == "deformable"
    mapping = "inverse" if request.param == "inverse" else "auto"  # a distance net with the inverse head
    cfg = load_config("smoke", [f"model.deformable={str(deformable).lower()}", "model.min_distance=0.5",
                                "model.max_distance=80.0", f"model.output_mapping={mapping}"])  # fmt: skip
    torch.manual_seed(3)
    net, _ = build_networks(cfg)
    if deformable:
        assert _randomise_offsets(net, seed=5) > 0
    with torch.no_grad():  # heads off their zero-bias start: outputs spread over the range
        for head in net.decoder.heads.values():
            head.bias.fill_(-1.0)
    folder = tmp_path_factory.mktemp(f"export_{request.param}")
    ckpt = folder / "net.pt"
    save_model_checkpoint(ckpt, cfg, net)
    out = folder / "sub" / "model.onnx"  # a missing sub-folder is created
    assert fdn_main(["export", "--checkpoint", str(ckpt), "--out", str(out)]) == 0
    return request.param, cfg, net.eval(), out


def _inputs(front_jpg_path, cfg) -> torch.Tensor:
    """[3, 3, H, W]: a seeded random image, the real WoodScape front image, a flat grey image."""
    import cv2

    rgb = np.ascontiguousarray(cv2.imread(str(front_jpg_path))[:, :, ::-1])
    crop = scaled_crop(cfg.data, rgb.shape[1], rgb.shape[0])
    real = preprocess_image(rgb, crop, WIDTH, HEIGHT)
    noise = torch.rand(3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(11))
    grey = torch.full((3, HEIGHT, WIDTH), 0.5)
    return torch.stack([noise, real, grey])


@pytest.mark.slow
def test_onnxruntime_matches_torch(exported, front_jpg_path):
    variant, cfg, net, out = exported
    images = _inputs(front_jpg_path, cfg)
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    (got,) = session.run(["distance"], {"image": images.numpy()})  # batch 3: the batch axis is dynamic
    with torch.no_grad():
        want = net(images)[0].numpy()  # eager DistanceNet, scale 0, distance in metres
    assert got.shape == want.shape == (3, 1, HEIGHT, WIDTH) and got.dtype == np.float32
    rel = np.abs(got.astype(np.float64) - want) / np.abs(want)
    assert rel.max() <= TOLERANCE, f"{variant}: max relative error {rel.max():.2e}"
    # the linear head D = a sigma + b inside the graph: within [min, max], spread over it
    assert got.min() >= 0.5 - 1e-5 and got.max() <= 80.0 + 1e-3
    assert got.max() - got.min() > 1.0
    if variant == "deformable":
        # the randomised offsets matter far more than the tolerance: an export that dropped them fails
        with torch.no_grad():
            saved = {}
            for name, module in net.named_modules():
                if isinstance(module, DeformConv2d):
                    saved[name] = (module.offset_conv.weight.clone(), module.offset_conv.bias.clone())
                    module.reset_offset_branch()
            zero_offsets = net(images)[0].numpy()
            for name, module in net.named_modules():
                if name in saved:
                    module.offset_conv.weight.copy_(saved[name][0])
                    module.offset_conv.bias.copy_(saved[name][1])
        assert (np.abs(zero_offsets - got) / np.abs(want)).max() > 100 * TOLERANCE


@pytest.mark.slow
def test_graph_and_sidecar(exported):
    variant, cfg, net, out = exported
    model = onnx.load(str(out))
    onnx.checker.check_model(model)
    opset = next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    assert opset >= MIN_OPSET
    ops = {n.op_type for n in model.graph.node}
    assert ("GridSample" in ops) == (variant == "deformable")
    assert [i.name for i in model.graph.input] == ["image"]
    assert [o.name for o in model.graph.output] == ["distance"]
    dims = [d.dim_value or d.dim_param for d in model.graph.input[0].type.tensor_type.shape.dim]
    assert dims[1:] == [3, HEIGHT, WIDTH] and isinstance(dims[0], str)

    side = json.loads(sidecar_path(out).read_text())
    assert side["model_file"] == "model.onnx" and side["onnx"]["opset"] == opset
    assert side["input"]["name"] == "image" and side["input"]["shape"] == ["batch", 3, HEIGHT, WIDTH]
    assert side["input"]["channel_order"] == "RGB" and side["input"]["value_range"] == [0.0, 1.0]
    assert side["output"]["name"] == "distance" and side["output"]["units"] == "metres"
    assert side["output"]["min"] == 0.5 and side["output"]["max"] == 80.0
    assert "Euclidean" in side["output"]["meaning"]
    assert side["output"]["mapping"].startswith("D = 1 / (a * sigmoid + b)" if variant == "inverse" else "D = a * sigmoid + b")
    assert side["network"]["deformable"] == (variant == "deformable")
    assert side["preprocessing"]["crop"] == list(cfg.data.crop)
    assert side["verification"]["max_relative_error"] <= TOLERANCE
    import hashlib

    assert side["model_sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    assert "/" not in side["checkpoint"]["file"]  # no machine paths in the sidecar


@pytest.mark.parametrize("text, ok", [("512x256", (512, 256)), ("96X64", (96, 64)), ("100x64", None),
                                      ("0x64", None), ("512", None), ("ax256", None), ("512x256x3", None)])
def test_parse_size(text, ok):
    if ok is None:
        with pytest.raises(UserError, match="--size"):
            parse_size(text)
    else:
        assert parse_size(text) == ok


def _run_error(capsys, *argv: str) -> str:
    assert fdn_main(["export", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fdn export: error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_bad_input_is_one_line(tmp_path, capsys):
    missing = tmp_path / "missing.pt"
    assert "missing.pt" in _run_error(capsys, "--checkpoint", str(missing), "--out", str(tmp_path / "m.onnx"))
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    assert "not an fdn checkpoint" in _run_error(capsys, "--checkpoint", str(foreign), "--out",
                                                 str(tmp_path / "m.onnx"))
    assert "--size" in _run_error(capsys, "--checkpoint", str(foreign), "--out", str(tmp_path / "m.onnx"),
                                  "--size", "100x64")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert "is not a folder" in _run_error(capsys, "--checkpoint", str(foreign), "--out",
                                           str(blocker / "m.onnx"))
    assert "is a folder" in _run_error(capsys, "--checkpoint", str(foreign), "--out", str(tmp_path))
    if os.geteuid() != 0:  # root writes anywhere: the permission check needs an ordinary user
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert "not writable" in _run_error(capsys, "--checkpoint", str(foreign), "--out", str(locked / "m.onnx"))
    assert not [p for p in tmp_path.glob("*.onnx*") if not p.name.endswith(".fdn-export.lock")]  # lock files aside
