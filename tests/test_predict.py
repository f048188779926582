"""fdn.inference on the real WoodScape image + calibration (1280x966), folders and videos,
with a randomly initialised tiny network; the maps are checked against an independent
crop -> resize -> network -> upsample computed here with OpenCV and torch."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fdn.checkpoint import build_networks, save_model_checkpoint
from fdn.config import load_config
from fdn.errors import UserError
from fdn.geometry.camera import FisheyeCamera
from fdn_cli.predict import main


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    cfg = load_config("smoke", ["model.deformable=false"])  # 96x64 network input
    torch.manual_seed(0)
    distance_net, _ = build_networks(cfg)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_model_checkpoint(path, cfg, distance_net)
    return path, distance_net.eval()


def test_predict_real_woodscape_image(tiny_checkpoint, front_json_path, front_jpg_path, tmp_path):
    ckpt, net = tiny_checkpoint
    out = tmp_path / "out"
    assert main(["--checkpoint", str(ckpt), "--calib", str(front_json_path), "--input", str(front_jpg_path),
                 "--out", str(out), "--device", "cpu", "--panel"]) == 0  # fmt: skip
    distance = np.load(out / "front.npy")
    assert distance.shape == (966, 1280) and distance.dtype == np.float32
    png = cv2.imread(str(out / "front.png"))
    assert png.shape == (966, 1280, 3)
    panel = cv2.imread(str(out / "front_panel.png"))
    assert panel.shape[1] == 2 * 1280 + 2 + 2 + 70  # input | distance | the colour bar in metres (70 px)
    # crop [128, 64, 1024, 512] of the 1280x966 frame (the preset's reference size): 0 outside
    inside = np.zeros_like(distance, bool)
    inside[64:576, 128:1152] = True
    assert np.all(distance[~inside] == 0)
    valid = FisheyeCamera.from_woodscape(front_json_path).pixel_rays("cpu")[1].numpy()
    assert np.all(distance[~valid] == 0)
    region = distance[64:576, 128:1152]
    ok = valid[64:576, 128:1152]
    assert ok.mean() > 0.9 and np.all((region[ok] >= 0.1) & (region[ok] <= 100.0))
    # independent pipeline: OpenCV crop + area resize, the network, bilinear upsampling back to the crop
    rgb = cv2.imread(str(front_jpg_path))[:, :, ::-1]
    small = cv2.resize(rgb[64:576, 128:1152].astype(np.float32) / 255.0, (96, 64), interpolation=cv2.INTER_AREA)
    with torch.no_grad():
        pred = net(torch.from_numpy(small).permute(2, 0, 1)[None])[0]
    up = F.interpolate(pred, size=(512, 1024), mode="bilinear", align_corners=False)[0, 0].numpy()
    np.testing.assert_allclose(region[ok], up[ok], rtol=1e-5, atol=1e-4)


def test_predict_folder_and_video(tiny_checkpoint, front_json_path, front_jpg_path, tmp_path):
    ckpt, _ = tiny_checkpoint
    cam = FisheyeCamera.from_woodscape(front_json_path).resized(320, 242)
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps(cam.to_woodscape()))
    frame = cv2.resize(cv2.imread(str(front_jpg_path)), (320, 242), interpolation=cv2.INTER_AREA)
    folder = tmp_path / "images"
    folder.mkdir()
    for k in range(2):
        cv2.imwrite(str(folder / f"img{k}.png"), np.roll(frame, 3 * k, axis=1))
    assert main(["--checkpoint", str(ckpt), "--calib", str(calib), "--input", str(folder),
                 "--out", str(tmp_path / "f"), "--device", "cpu"]) == 0  # fmt: skip
    for k in range(2):
        assert np.load(tmp_path / "f" / f"img{k}.npy").shape == (242, 320)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 242))
    assert writer.isOpened()
    for k in range(3):
        writer.write(np.roll(frame, 5 * k, axis=1))
    writer.release()
    assert main(["--checkpoint", str(ckpt), "--calib", str(calib), "--input", str(video),
                 "--out", str(tmp_path / "v"), "--device", "cpu", "--every", "2", "--no-png"]) == 0  # fmt: skip
    names = sorted(p.name for p in (tmp_path / "v").glob("*.npy"))
    assert names == ["clip_000000.npy", "clip_000002.npy"]
    d = np.load(tmp_path / "v" / "clip_000002.npy")
    assert d.shape == (242, 320) and d.dtype == np.float32 and d.max() > 0
    assert not list((tmp_path / "v").glob("*.png"))


def test_predict_rejects_a_calibration_of_another_size(tiny_checkpoint, front_json_path, tmp_path):
    ckpt, _ = tiny_checkpoint
    img = tmp_path / "small.png"
    cv2.imwrite(str(img), np.zeros((100, 120, 3), np.uint8))
    with pytest.raises(UserError, match=r"120x100.*1280x966"):
        main(["--checkpoint", str(ckpt), "--calib", str(front_json_path), "--input", str(img),
              "--out", str(tmp_path / "o"), "--device", "cpu"])  # fmt: skip
    with pytest.raises(UserError, match="no such file"):
        main(["--checkpoint", str(ckpt), "--calib", str(front_json_path), "--input", str(tmp_path / "nope.png"),
              "--out", str(tmp_path / "o"), "--device", "cpu"])  # fmt: skip


def test_predict_honours_precision(tiny_checkpoint, front_json_path, front_jpg_path, tmp_path):
    """--precision reaches the network (the one inference path): bfloat16 differs from float32 by its rounding only."""
    ckpt, _ = tiny_checkpoint
    maps = {}
    for precision in ("float32", "bfloat16"):
        out = tmp_path / precision
        assert main(["--checkpoint", str(ckpt), "--calib", str(front_json_path), "--input", str(front_jpg_path),
                     "--out", str(out), "--device", "cpu", "--no-png", "--precision", precision]) == 0  # fmt: skip
        maps[precision] = np.load(out / "front.npy")
    full, half = maps["float32"], maps["bfloat16"]
    assert half.dtype == np.float32 and np.array_equal(half == 0, full == 0)
    assert not np.array_equal(half, full)
    inside = full > 0
    np.testing.assert_allclose(half[inside], full[inside], rtol=5e-2)
    with pytest.raises(UserError, match="--precision"):
        main(["--checkpoint", str(ckpt), "--calib", str(front_json_path), "--input", str(front_jpg_path),
              "--out", str(tmp_path / "f16"), "--device", "cpu", "--precision", "float16"])


def test_inputs_sharing_a_stem_are_refused_before_anything_is_written(tiny_checkpoint, front_json_path, tmp_path,
                                                                      capsys):  # fmt: skip
    """frame.png and frame.jpg would both be written as frame.npy / frame.png: one line naming both."""
    import fdn_cli

    ckpt, _ = tiny_checkpoint
    folder = tmp_path / "images"
    folder.mkdir()
    image = np.zeros((966, 1280, 3), np.uint8)
    for name in ("frame.png", "frame.jpg", "other.png"):
        cv2.imwrite(str(folder / name), image)
    out = tmp_path / "out"
    argv = ["predict", "--checkpoint", str(ckpt), "--calib", str(front_json_path), "--input", str(folder),
            "--out", str(out), "--device", "cpu"]  # fmt: skip
    assert fdn_cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert str(folder / "frame.jpg") in err and str(folder / "frame.png") in err and "frame.npy" in err, err
    assert [p.name for p in out.iterdir()] == [".fdn-predict.lock"]  # refused before the first map
    # --every 2 keeps frame.jpg and other.png only: no clash, both written
    assert fdn_cli.main([*argv, "--every", "2", "--no-png"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [".fdn-predict.lock", "frame.npy", "other.npy"]
    assert fdn_cli.main([*argv, "--max-frames=-1"]) == 2
    assert "--max-frames must be >= 0" in capsys.readouterr().err
