"""fdn.evaluation.evaluate: metrics.json equals fdn.evaluation.metrics on the same arrays (prediction re-read from
disk, ground truth read and cropped here by hand), the prediction equals an independent
crop -> resize -> network -> upsample, and the report files are written."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fdn.checkpoint import build_networks, save_model_checkpoint
from fdn.config import load_config
from fdn.evaluation.metrics import METRIC_NAMES, distance_metrics
from fdn.geometry.camera import FisheyeCamera
from fdn_cli.eval import main
from test_data import write_sequence

W, H = 160, 120


@pytest.fixture(scope="module")
def setup(tmp_path_factory, front_json_path):
    root = tmp_path_factory.mktemp("eval")
    calib = FisheyeCamera.from_woodscape(front_json_path).resized(W, H).to_woodscape()
    rng = np.random.default_rng(0)
    for name in ("seq_a", "seq_b"):
        seq = write_sequence(root / "ds" / name, calib, [20.0, 0.0, 20.0], seed=len(name))  # static frame kept
        for f in range(3):
            d = rng.uniform(1.0, 90.0, (H, W)).astype(np.float32)
            d[rng.random((H, W)) < 0.2] = 0.0  # pixels without ground truth
            np.save(seq / "distance" / f"{f:06d}.npy", d)
            if name == "seq_a":  # a motion mask; seq_b records none (its frames stay out of the motion bands)
                cv2.imwrite(str(seq / "dynamic" / f"{f:06d}.png"), np.where(rng.random((H, W)) < 0.3, 255, 0).astype(np.uint8))
            else:
                (seq / "dynamic" / f"{f:06d}.png").unlink()
    (root / "ds" / "manifest.json").write_text(json.dumps({"splits": {"test": ["seq_a", "seq_b"], "train": []}}))
    cfg = load_config("smoke", ["model.deformable=false"])
    torch.manual_seed(1)
    net, _ = build_networks(cfg)
    ckpt = root / "ckpt.pt"
    save_model_checkpoint(ckpt, cfg, net)
    return root, ckpt, net.eval(), calib


def test_metrics_json_matches_fdn_metrics(setup, tmp_path):
    root, ckpt, net, calib = setup
    out = tmp_path / "eval"
    assert main(["--checkpoint", str(ckpt), "--data", str(root / "ds"), "--out", str(out),
                 "--save-predictions", "--pictures", "2", "--device", "cpu"]) == 0  # fmt: skip
    result = json.loads((out / "metrics.json").read_text())
    assert result["frames"] == 6 and len(result["per_image"]) == 6
    assert set(result["metrics"]) == {"80", "40", "30"}
    # the crop of the preset, by hand, for a 160x120 recording
    x0, y0, cw, ch = round(128 * W / 1280), round(64 * H / 966), round(1024 * W / 1280), round(512 * H / 966)
    valid = FisheyeCamera.from_woodscape(calib).cropped(x0, y0, cw, ch).pixel_rays("cpu")[1].numpy()
    per_cap = {cap: [] for cap in (80.0, 40.0, 30.0)}
    ratios = []
    for record in result["per_image"]:
        seq, frame = record["name"].split("/")
        pred = np.load(out / "predictions" / f"{seq}_{frame}.npy")
        gt = np.load(root / "ds" / seq / "distance" / f"{frame}.npy")[y0 : y0 + ch, x0 : x0 + cw]
        assert pred.shape == gt.shape
        if record is result["per_image"][0]:
            # independent pipeline for the first frame
            rgb = cv2.imread(str(root / "ds" / seq / "rgb" / f"{frame}.png"))[:, :, ::-1]
            small = cv2.resize(rgb[y0 : y0 + ch, x0 : x0 + cw].astype(np.float32) / 255, (96, 64),
                               interpolation=cv2.INTER_AREA)  # fmt: skip
            with torch.no_grad():
                p = net(torch.from_numpy(small).permute(2, 0, 1)[None])[0]
            up = F.interpolate(p, size=gt.shape, mode="bilinear", align_corners=False)[0, 0].numpy()
            np.testing.assert_allclose(pred, up, rtol=1e-5, atol=1e-4)
        for cap in per_cap:
            expected = distance_metrics(pred, gt, cap, valid=valid)
            got = record["metrics"][f"{cap:g}"]
            for key in (*METRIC_NAMES, "count"):
                assert got[key] == pytest.approx(expected[key], rel=1e-5, abs=1e-9), (record["name"], cap, key)
            per_cap[cap].append(expected)
        sel = valid & (gt > 1e-3) & (gt <= 80)
        ratios.append(np.median(gt[sel] / pred[sel]))
    for cap, images in per_cap.items():
        for key in METRIC_NAMES:
            mean = np.mean([m[key] for m in images])
            assert result["metrics"][f"{cap:g}"][key] == pytest.approx(mean, rel=1e-5)
    assert result["scale_ratio"] == pytest.approx(np.median(ratios), rel=1e-5)
    # the motion bands at 40 m, by hand: seq_a's masks cropped, seq_b (no masks) left out
    sums = {False: [0, 0.0], True: [0, 0.0]}
    for record in result["per_image"]:
        seq, frame = record["name"].split("/")
        if seq != "seq_a":
            continue
        pred = np.load(out / "predictions" / f"{seq}_{frame}.npy")
        gt = np.load(root / "ds" / seq / "distance" / f"{frame}.npy")[y0 : y0 + ch, x0 : x0 + cw]
        moving = cv2.imread(str(root / "ds" / seq / "dynamic" / f"{frame}.png"), 0)[y0 : y0 + ch, x0 : x0 + cw] > 127
        sel = valid & (gt > 1e-3) & (gt <= 40)
        rel = np.abs(gt - np.clip(pred, 1e-3, 40)) / np.where(sel, gt, 1)
        for flag in (False, True):
            m = sel & (moving == flag)
            sums[flag][0] += int(m.sum())
            sums[flag][1] += float(rel[m].sum())
    static, moved = result["bands"]["by_motion"]
    assert (static["pixels"], moved["pixels"]) == (sums[False][0], sums[True][0]) and moved["pixels"] > 0
    assert static["abs_rel"] == pytest.approx(sums[False][1] / sums[False][0], rel=1e-6)
    assert moved["abs_rel"] == pytest.approx(sums[True][1] / sums[True][0], rel=1e-6)
    assert sum(b["pixels"] for b in result["bands"]["by_distance"]) > static["pixels"] + moved["pixels"]  # + seq_b
    md = (out / "metrics.md").read_text()
    assert "Paper (WoodScape)" in md and "0.152" in md and "40 m" in md
    assert len(list((out / "pictures").glob("*.png"))) == 2


def test_compare_at_network_resolution_and_median_scaling(setup, tmp_path):
    root, ckpt, _, _ = setup
    out = tmp_path / "eval"
    assert main(["--checkpoint", str(ckpt), "--data", str(root / "ds" / "seq_a"), "--out", str(out),
                 "--compare-at", "network", "--median-scaling", "--save-predictions", "--pictures", "0",
                 "--device", "cpu"]) == 0  # fmt: skip
    result = json.loads((out / "metrics.json").read_text())
    assert result["frames"] == 3 and result["median_scaling"]
    assert np.load(out / "predictions" / "seq_a_000000.npy").shape == (64, 96)
    # recompute the first image by hand: GT resampled nearest at pixel centres, per-image median scaling
    x0, y0, cw, ch = round(128 * W / 1280), round(64 * H / 966), round(1024 * W / 1280), round(512 * H / 966)
    cols = np.floor((np.arange(96) + 0.5) * cw / 96).astype(int) + x0
    rows = np.floor((np.arange(64) + 0.5) * ch / 64).astype(int) + y0
    gt = np.load(root / "ds" / "seq_a" / "distance" / "000000.npy")[rows[:, None], cols[None, :]]
    pred = np.load(out / "predictions" / "seq_a_000000.npy")
    cam = FisheyeCamera.from_woodscape(setup[3]).cropped(x0, y0, cw, ch).resized(96, 64)
    valid = cam.pixel_rays("cpu")[1].numpy()
    sel = valid & (gt > 1e-3) & (gt <= 40.0)
    scaled = pred * np.median(gt[sel] / pred[sel])
    expected = distance_metrics(scaled, gt, 40.0, valid=valid)
    got = result["per_image"][0]["metrics"]["40"]
    assert result["per_image"][0]["name"] == "seq_a/000000"
    for key in METRIC_NAMES:
        assert got[key] == pytest.approx(expected[key], rel=1e-5)


def test_precision_bfloat16_is_close_to_float32_and_recorded(setup, tmp_path):
    """--precision bfloat16 runs the network under autocast (the metrics move, a little) and says so;
    float16 on CPU is refused with one line naming the value."""
    from fdn.errors import UserError

    root, ckpt, _, _ = setup
    results = {}
    for precision in ("float32", "bfloat16"):
        out = tmp_path / precision
        assert main(["--checkpoint", str(ckpt), "--data", str(root / "ds" / "seq_a"), "--out", str(out),
                     "--pictures", "0", "--device", "cpu", "--precision", precision]) == 0  # fmt: skip
        results[precision] = json.loads((out / "metrics.json").read_text())
    assert results["float32"]["precision"] == "float32" and results["bfloat16"]["precision"] == "bfloat16"
    a, b = (results[p]["caps"]["40"]["mean"]["abs_rel"] for p in ("float32", "bfloat16"))
    assert a != b and abs(a - b) <= 0.01 * a
    with pytest.raises(UserError, match="--precision: precision 'float16' is for CUDA"):
        main(["--checkpoint", str(ckpt), "--data", str(root / "ds" / "seq_a"), "--out", str(tmp_path / "h"),
              "--device", "cpu", "--precision", "float16"])  # fmt: skip


@pytest.mark.parametrize("command", ["eval", "score"])
def test_bad_options_are_one_usage_line_before_any_work(command, tmp_path, capsys):
    """NaN, negative or sub-millimetre caps, negative counts: refused before the checkpoint,
    the data or the output folder is touched (nothing here exists)."""
    import fdn_cli

    out = tmp_path / "out"
    base = (["eval", "--checkpoint", str(tmp_path / "none.pt")] if command == "eval"
            else ["score", "--predictions", str(tmp_path / "preds")])  # fmt: skip
    base += ["--data", str(tmp_path / "nodata"), "--out", str(out)]
    cases = [(["--caps", "nan"], "--caps nan"), (["--caps=-5"], "--caps -5"), (["--caps", "40", "0.001"], "--caps 0.001"),
             (["--caps", "inf"], "--caps inf"), (["--caps", "0.0005"], "--caps 0.0005")]  # fmt: skip
    if command == "eval":
        cases += [(["--pictures=-1"], "--pictures must be >= 0, got -1"),
                  (["--max-frames=-1"], "--max-frames must be >= 0, got -1")]  # fmt: skip
    for extra, needle in cases:
        with pytest.raises(SystemExit) as stop:
            fdn_cli.main([*base, *extra])
        assert stop.value.code == 2
        err = capsys.readouterr().err
        last = err.strip().splitlines()[-1]
        assert "Traceback" not in err and f"fdn {command}: error: " in last and needle in last, err
        if "--caps" in needle:
            assert "> 0.001 m" in last, last
    if command == "eval":  # the KITTI split's own parser
        with pytest.raises(SystemExit):
            fdn_cli.main(["eval", "--kitti-split", "eigen", "--checkpoint", "x.pt", "--data", str(tmp_path),
                          "--split-file", "f.txt", "--max-images=-1"])  # fmt: skip
        assert "--max-images must be >= 0 (0 = all), got -1" in capsys.readouterr().err
    assert not out.exists()


def test_nan_inf_or_negative_ground_truth_is_one_line_naming_the_file(setup, tmp_path, capsys):
    """A corrupt distance map (NaN, inf, negative) stops evaluation and gt_distance training in one line
    naming the file and the pixel counts; 0 (no surface, what the renderer writes for the sky) stays valid."""
    import shutil

    import fdn_cli
    from fdn.data.snippets import SnippetDataset
    from fdn.sources.base import FormatError
    from fdn.sources.woodscape import SequenceFolder

    root, ckpt, _, _ = setup
    seq = tmp_path / "seq"
    shutil.copytree(root / "ds" / "seq_a", seq)
    bad = seq / "distance" / "000001.npy"
    d = np.load(bad)
    assert (d == 0).any()  # the fixture's "no ground truth" pixels
    d[0, :3] = np.nan
    d[1, :2] = np.inf
    d[2, 0] = -np.inf
    d[3, 0] = -2.0
    np.save(bad, d)
    want = f"{bad}: ground-truth distance has 3 NaN, 3 infinite, 2 negative of {H * W} pixels"
    assert SequenceFolder(seq).distance(0).min() == 0.0  # zeros read as they are
    with pytest.raises(FormatError) as info:
        SequenceFolder(seq).distance(1)
    assert str(info.value).startswith(want)
    assert fdn_cli.main(["eval", "--checkpoint", str(ckpt), "--data", str(seq), "--out", str(tmp_path / "e"),
                         "--device", "cpu", "--pictures", "0"]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"fdn eval: error: {want}"), err
    # gt_distance training reads it through the snippets (before: NaN cleaned to 0, silently)
    cfg = load_config("smoke", [f"data.sequences={json.dumps([str(seq)])}", "data.static_speed_kmh=0"]).data
    snippets = SnippetDataset([seq], cfg, load_distance=True)
    with pytest.raises(FormatError, match=r"000001\.npy: ground-truth distance has 3 NaN"):
        snippets[0]
