"""Every speed benchmark still runs end to end (at small sizes) and writes a record that says
what it measured: a benchmark that breaks silently (bench_train once did, for days) records
nothing the next time someone needs a figure.

Sizes are the smallest each benchmark allows; the records go to tmp_path, never to
benchmarks/results/. The timings themselves are not asserted (shared machines are noisy):
only that they are there, positive and finite, with the commit and the machine.
"""

from __future__ import annotations

import json
import math

import pytest


def _record(path) -> dict:
    record = json.loads(path.read_text())
    assert record["commit"] and record["machine"]["cores"] >= 1
    return record


def _positive(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_bench_geometry_runs(tmp_path):
    from benchmarks import bench_geometry

    out = tmp_path / "geometry.json"
    assert bench_geometry.main(["--repeats", "1", "--out", str(out)]) == 0
    results = _record(out)["results"]
    lut = results["lookup_table"]
    assert lut["image"] == "1280x966" and _positive(lut["lut_and_pixel_rays"]["median_s"])
    assert _positive(lut["speedup_vs_numpy_roots"])
    assert set(results) >= {"lookup_table", "project_unproject", "inverse_warp"}
    flat = json.dumps(results)
    assert "NaN" not in flat and "Infinity" not in flat


@pytest.mark.slow
def test_bench_export_runs(tmp_path):
    pytest.importorskip("onnxruntime")
    from benchmarks import bench_export

    out = tmp_path / "export.json"
    assert bench_export.main(["--repeats", "1", "--threads", "1", "--size", "64x32", "--out", str(out)]) == 0
    results = _record(out)["results"]
    for key in ("plain_threads1", "deformable_threads1"):
        r = results[key]
        assert _positive(r["torch"]["frames_per_s"]) and _positive(r["onnxruntime"]["frames_per_s"])
        assert r["max_relative_error"] < 1e-3  # the exported graph computes the same network


@pytest.mark.slow
def test_bench_nn_runs(tmp_path):
    from benchmarks import bench_nn

    out = tmp_path / "nn.json"
    assert bench_nn.main(["--quick", "--repeats", "1", "--out", str(out)]) == 0
    results = _record(out)["results"]
    net = next(v for k, v in results.items() if k.startswith("distancenet_fwd_bwd"))
    assert _positive(net["plain"]["median_s"]) and _positive(net["deformable"]["median_s"])
    assert _positive(net["overhead_ratio_deformable"])
    layers = [v for k, v in results.items() if k.startswith("layer_")]
    assert layers and all(_positive(v["forward_backward_ratio"]) for v in layers)


@pytest.mark.slow
def test_bench_render_quick_runs(tmp_path):
    from benchmarks import bench_render

    out = tmp_path / "render.json"
    assert bench_render.main(["--quick", "--out", str(out)]) == 0
    results = _record(out)["results"]
    for size in ("160x120", "320x240"):
        assert _positive(results[size]["distance_pass"]["rays_per_s"])
        assert _positive(results[size]["raw_ray_intersect"]["rays_per_s"])
    stock = next(iter(results["stock_path"].values()))
    assert _positive(stock["ours"]["median_s"]) and _positive(stock["stock"]["median_s"])
    assert set(results["datasets"]) == {"demo", "absrel_full"}
