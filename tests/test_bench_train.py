"""benchmarks.bench_train and its helpers: the step is timed, its work counted against closed
forms, and the --against comparison runs an exported older tree beside today's."""

from __future__ import annotations

import math
import subprocess

import pytest
import torch
import torch.nn.functional as F

from benchmarks import bench_train, common, step_timer


def test_count_flops_matches_closed_forms():
    g = torch.Generator().manual_seed(0)
    x, w = torch.randn(2, 8, 12, 20, generator=g), torch.randn(16, 8, 3, 3, generator=g)
    conv = common.count_flops(lambda: F.conv2d(x, w, stride=2, padding=1))
    # 2 flops (multiply, add) per weight tap per output element: 2 * B * Ho * Wo * C_out * C_in * 9
    assert conv["gflop"] * 1e9 == pytest.approx(2 * 2 * 6 * 10 * 16 * 8 * 9)
    a, b = torch.randn(30, 40, generator=g), torch.randn(40, 50, generator=g)
    mm = common.count_flops(lambda: a @ b)
    assert mm["gflop"] * 1e9 == pytest.approx(2 * 30 * 40 * 50) and set(mm["by_op"]) == {"mm"}


def test_gemm_peak_is_the_faster_product_and_restores_threads():
    before = torch.get_num_threads()
    peak = common.gemm_peak(threads=1, size=256, repeats=2)
    assert peak["threads"] == 1 and peak["dtype"] == "float32" and math.isfinite(peak["gflop_per_s"])
    assert peak["mm_gflop_per_s"] > 0 and peak["conv_gflop_per_s"] > 0
    assert peak["gflop_per_s"] == max(peak["mm_gflop_per_s"], peak["conv_gflop_per_s"])
    # the median time is the faster product's: its counted work over it is the speed
    mm_work, conv_work = 2 * 256**3, 2 * 2 * 256 * 256 * 9 * 8 * 8  # 3x3, 256 -> 256 channels, 2 x 8 x 8 pixels
    work = mm_work if peak["mm_gflop_per_s"] >= peak["conv_gflop_per_s"] else conv_work
    assert peak["gflop_per_s"] == pytest.approx(work / peak["median_s"] / 1e9)
    assert torch.get_num_threads() == before
    assert common.gemm_peak(threads=1, size=128, repeats=1, dtype="bfloat16")["dtype"] == "bfloat16"
    with pytest.raises(ValueError, match="dtype must be float32, bfloat16 or float16, got 'int8'"):
        common.gemm_peak(size=128, dtype="int8")


def test_apply_peak_recomputes_every_roofline_for_the_fastest_gemm():
    """The roofline figures of training, inference and --against cases, recomputed for a new
    matrix-product speed: each is the counted work over that speed (a case timed with a slow sample's
    roofline would otherwise read closer to it than it is), in the dtype the case ran in."""
    results = {"train_256x128_plain_fast": {"median_s": 2.0, "gflop": 120.0, "precision": "bfloat16"},
               "train_256x128_plain_baseline": {"median_s": 3.0, "gflop": 120.0, "precision": "float32"},
               "inference_512x256_plain_fast": {"median_s": 0.5, "gflop": 20.0},
               "objective_share_128x64": {"share": 0.1}, "train_256x128_plain_speedup": 1.2}
    against = {"commit": "abc", "train_256x128_plain": {"before": {"median_s": 3.0}, "gflop_now": 120.0,
                                                        "roofline_s": 9.0, "ceiling_speedup": 9.0,
                                                        "precision": "bfloat16"}}
    bench_train.apply_peak(results, against, {"float32": 80.0, "bfloat16": 240.0}, batch=2)
    train, infer = results["train_256x128_plain_fast"], results["inference_512x256_plain_fast"]
    assert train["roofline_s"] == pytest.approx(0.5) and train["fraction_of_roofline"] == pytest.approx(0.25)
    assert train["ceiling_samples_per_s"] == pytest.approx(2 / 0.5)  # batch 2
    base = results["train_256x128_plain_baseline"]
    assert base["roofline_s"] == pytest.approx(1.5) and base["fraction_of_roofline"] == pytest.approx(0.5)
    # a case that names no precision ran in float32 (records from before the field)
    assert infer["roofline_s"] == pytest.approx(0.25) and infer["ceiling_frames_per_s"] == pytest.approx(4.0)
    assert results["objective_share_128x64"] == {"share": 0.1}
    assert against["train_256x128_plain"]["roofline_s"] == pytest.approx(0.5)
    assert against["train_256x128_plain"]["ceiling_speedup"] == pytest.approx(6.0)


@pytest.mark.slow
def test_train_step_bench_runs_both_paths_with_the_same_work():
    """The trainer builds from the stand-in dataset (a regression: it once needed ``cameras``),
    the step is finite and timed, and the pure-torch and C++ deformable paths do the same
    matrix work: the kernel's GEMM has the reference's shape."""
    base = bench_train.bench_train_step(64, 32, 1, True, 1, fast=False, peak=50.0)
    fast = bench_train.bench_train_step(64, 32, 1, True, 1, fast=True, peak=50.0)
    for r in (base, fast):
        assert r["median_s"] > 0 and r["samples_per_s"] == pytest.approx(1 / r["median_s"])
        assert r["roofline_s"] == pytest.approx(r["gflop"] / 50.0)
        assert r["ceiling_samples_per_s"] == pytest.approx(1 / r["roofline_s"])  # batch 1
        assert 0 < r["fraction_of_roofline"] < 1  # no implementation beats the matrix products' time
    # the same network work; the baseline's torch photometric chain adds its 3x3 box filters
    # (depthwise convolutions the counter counts, 0.2% here), the fused kernel's are not counted
    assert fast["gflop"] < base["gflop"] < fast["gflop"] * 1.005
    # the convolutions' work grows with the pixels: 4x the pixels, close to 4x the work
    bigger = bench_train.bench_train_step(128, 64, 1, True, 1, fast=True, peak=50.0)
    assert bigger["gflop"] / fast["gflop"] == pytest.approx(4.0, rel=0.05)


def test_step_timer_batch_has_the_snippet_layout():
    from fdn.config import load_config

    cfg = load_config("paper", ["data.width=64", "data.height=32"])
    batch = step_timer.synthetic_batch(cfg, 2)
    assert batch["images"].shape == (2, 3, 3, 32, 64)
    assert torch.equal(batch["dx"][0], torch.tensor([[0.0, 0.5, 1.0], [0.5, 0.0, 0.5], [1.0, 0.5, 0.0]]))
    assert batch["camera"].width == 64 and batch["camera"].height == 32


def test_the_fdn_api_step_timer_relies_on_is_at_its_first_home_and_takes_the_calls_made():
    """benchmarks/step_timer.py times older commits' trees too (bench_train --against) with the fdn
    names of step_timer.FDN_API: each is frozen for that. A move adds the new home in front there;
    a changed call breaks the timing of every older commit."""
    import importlib
    import inspect

    for name, homes in step_timer.FDN_API.items():
        assert hasattr(importlib.import_module(homes[0]), name), (
            f"fdn's {name} is no longer in {homes[0]}: add its new home in front in step_timer.FDN_API")
    api = {name: step_timer._moved(name) for name in step_timer.FDN_API}
    calls = {  # name -> (positional, keyword) arguments of the call step_timer makes
        "load_config": (("paper", ["data.width=64", "data.height=32"]), {}),
        "default_calibration": ((), {}),
        "load_calibration": (("front.json",), {}),
        "scaled_crop": (("data config", 1280, 966), {}),
        "network_camera": (("camera", "crop", 64, 32), {}),
        "Trainer": (("config",), {"out_dir": None, "dataset": "dataset"}),
        "DistanceNet": ((18,), {"deformable": True}),
    }
    assert set(calls) | {"DeformConv2d"} == set(step_timer.FDN_API)  # every name's call is checked
    for name, (args, kwargs) in calls.items():
        inspect.signature(api[name]).bind(*args, **kwargs)  # TypeError when the call no longer fits
    inspect.signature(api["Trainer"].train_step).bind("trainer", {"images": None})
    # DeformConv2d.offset_conv: what perturb_offsets moves off its zero initialisation
    net = api["DistanceNet"](18, deformable=True)
    offsets = [m.offset_conv for m in net.modules() if isinstance(m, api["DeformConv2d"])]
    assert offsets and all(not conv.weight.any() for conv in offsets)
    step_timer.perturb_offsets(net)
    assert all(conv.weight.any() and conv.bias.any() for conv in offsets)


@pytest.mark.slow
def test_against_times_an_exported_tree_beside_todays(tmp_path):
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=common.ROOT, capture_output=True, text=True)
    if head.returncode != 0:
        pytest.skip("not a git checkout")
    cases = [{"key": "t", "what": "train", "width": 64, "height": 32, "batch": 1, "deformable": False},
             {"key": "i", "what": "inference", "width": 64, "height": 32, "batch": 1, "deformable": True}]
    out = bench_train.bench_against("HEAD", cases, rounds=1, steps=1, threads=1, peak=50.0,
                                    gflop={"t": 2.0, "i": 0.5})  # fmt: skip
    assert out["commit"] == head.stdout.strip()
    for key in ("t", "i"):
        rec = out[key]
        assert rec["before"]["repeats"] == rec["now"]["repeats"] == 1
        assert rec["speedup"] == pytest.approx(rec["before"]["median_s"] / rec["now"]["median_s"])
        assert rec["ceiling_speedup"] == pytest.approx(rec["before"]["median_s"] / (rec["gflop_now"] / 50.0))


def test_against_rejects_an_unknown_revision():
    with pytest.raises(SystemExit, match="not a commit"):
        with bench_train.exported_tree("no-such-revision-xyz"):
            pass


def test_importing_fdn_turns_on_torchs_huge_pages_and_keeps_a_users_choice():
    import os
    import sys

    code = "import fdn, os, sys; print(os.environ['THP_MEM_ALLOC_ENABLE'], fdn.HUGE_PAGES_DEFAULTED, 'torch' in sys.modules)"
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "True", "False"]  # set, by fdn, before torch is loaded
    out = subprocess.run([sys.executable, "-c", code], env={**env, "THP_MEM_ALLOC_ENABLE": "0"},
                         capture_output=True, text=True, check=True)  # fmt: skip
    assert out.stdout.split() == ["0", "False", "False"]


def test_old_trees_run_without_what_todays_fdn_defaulted(tmp_path, monkeypatch):
    import fdn

    monkeypatch.setenv("THP_MEM_ALLOC_ENABLE", "1")
    monkeypatch.setattr(fdn, "HUGE_PAGES_DEFAULTED", True)
    assert "THP_MEM_ALLOC_ENABLE" not in bench_train._env(tmp_path)
    assert bench_train._env(common.ROOT)["THP_MEM_ALLOC_ENABLE"] == "1"
    monkeypatch.setattr(fdn, "HUGE_PAGES_DEFAULTED", False)  # the user's own setting travels to both
    assert bench_train._env(tmp_path)["THP_MEM_ALLOC_ENABLE"] == "1"


def test_synced_is_the_call_itself_on_cpu_and_cuda_is_refused_without_a_gpu():
    def fn():
        return None

    assert step_timer.synced(fn, "cpu") is fn
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit) as exit_info:
            bench_train.main(["--device", "cuda"])
        assert exit_info.value.code == 2  # argparse's usage error, before any work


@pytest.mark.slow
def test_precision_pair_times_both_precisions_alternated():
    """float32 and bfloat16 of the same step and network, each timed once per round (the ratio a user of
    an AVX512-BF16 or AMX CPU gets from train.precision=auto), the speed-up their medians' ratio."""
    pair = bench_train.bench_precision_pair(64, 32, 1, False, 2, "bfloat16")
    assert set(pair) == {"train_64x32", "inference_128x64"}
    for r in pair.values():
        for p in ("float32", "bfloat16"):
            assert r[p]["repeats"] == 2 and len(r[p]["times"]) == 2 and r[p]["median_s"] > 0
        assert r["speedup"] == pytest.approx(r["float32"]["median_s"] / r["bfloat16"]["median_s"])
