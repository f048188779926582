"""benchmarks/resolution.py on a tiny rendered sequence: the measurements it records hold
the properties they are read for (benchmarks/results/resolution.json is made from the
benchmark's full set; here a small albedo render stands in)."""

from __future__ import annotations

import math

import pytest

TINY_SET = """name = "resolution_test"
frames = 4
size = "160x120"
fps = 15
shading = "albedo"

[splits.train]
city = [1]
"""


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    from synth.dataset import render_dataset

    root = tmp_path_factory.mktemp("resolution")
    (root / "set.toml").write_text(TINY_SET)
    render_dataset(root / "set.toml", root / "data", progress=False)
    return str(root / "data")


@pytest.mark.slow
def test_flow_doubles_with_the_resolution_and_the_records_are_complete(tiny_set):
    from benchmarks import resolution

    flows = {}
    for width, height in ((64, 32), (128, 64)):
        cfg, batch = resolution._snippets(tiny_set, width, height, 2)
        flows[width] = resolution.flow_bands(batch, cfg.model.init_distance)
        scan = resolution.landscape(batch, cfg)
        for band, values in scan["row_bands"].items():
            for name in ("input", "coarse_own", "coarse_upsampled"):
                assert len(values[name]) == len(resolution.SCALES_K)
                assert all(math.isfinite(v) and v >= 0 for v in values[name]), (band, name)
    # the same motion in pixels of twice the resolution: twice the flow (the crop is the same)
    for band in flows[64]["row_bands"]:
        low, high = flows[64]["row_bands"][band], flows[128]["row_bands"][band]
        if low and high and low["flow_px_median"] > 1.0:
            assert high["flow_px_median"] == pytest.approx(2 * low["flow_px_median"], rel=0.15), band
    bottom = flows[128]["row_bands"]["0.875-1"]
    assert bottom["flow_px_median"] > flows[128]["row_bands"]["0-0.5"]["flow_px_median"]  # the near road moves most


@pytest.mark.slow
def test_gradient_shares_add_up_and_say_where_they_point(tiny_set):
    from benchmarks import resolution

    cfg, batch = resolution._snippets(tiny_set, 64, 32, 2)
    for mode in ("input", "own"):
        rows = resolution.gradient_shares(batch, cfg, mode)
        assert {key.split("/")[0] for key in rows} == {f"scale{s}" for s in range(cfg.loss.num_scales)}
        assert sum(r["grad_share"] for r in rows.values()) == pytest.approx(1.0)
        for key, r in rows.items():
            assert r["grad_norm"] >= 0 and math.isfinite(r["value"]), key
            for band, fraction in r["toward_truth"].items():
                assert fraction is None or 0.0 <= fraction <= 1.0, (key, band)


@pytest.mark.slow
def test_the_truth_scores_better_than_a_wrong_prediction(tiny_set):
    """truth_or_prediction on a 'network' that predicts the truth x 0.5: in every band the
    photometric term is lower with the truth put in than at that prediction."""
    import torch

    from benchmarks import resolution

    cfg, batch = resolution._snippets(tiny_set, 128, 64, 2)
    c = batch["images"].shape[1] // 2
    half = torch.where(batch["distance"][:, c] > 0, 0.5 * batch["distance"][:, c], torch.full_like(batch["distance"][:, c], 50.0))

    class Half(torch.nn.Module):
        def forward(self, image):
            assert image.shape[0] == half.shape[0]
            return {0: half}

    got = resolution.truth_or_prediction(Half(), batch, cfg)
    assert got
    for band, r in got.items():
        assert r["pred_over_gt_median"] == pytest.approx(0.5, abs=1e-3)
        assert r["at_truth"] < r["at_prediction"], band
        assert 0.0 <= r["counted_at_truth"] <= 1.0


@pytest.mark.slow
def test_the_automask_measurement_is_ordered_as_its_definition_says(tiny_set):
    """omega with a limit keeps every pixel Eq. (10) keeps and more, the fewer the higher the limit;
    the sky (unchanged between frames) has the smallest identity error."""
    from benchmarks import resolution

    cfg, batch = resolution._snippets(tiny_set, 64, 32, 2, load_moving=True)
    result = resolution.automask_keep(batch, cfg)
    limits = [f"{v:g}" for v in resolution.AUTOMASK_LIMITS]
    assert limits[0] == "0" and result["k"][0] == 1.0
    for band in result["keep"]["0"]:
        rows = [result["keep"][limit][band] for limit in limits]
        for row in rows:
            assert len(row) == len(resolution.AUTOMASK_K)
            assert all(v is None or 0.0 <= v <= 1.0 for v in row), band
        for i in range(len(resolution.AUTOMASK_K)):
            values = [row[i] for row in rows]
            if None not in values:
                assert values[0] <= min(values[1:]) and all(a >= b for a, b in zip(values[1:], values[2:])), (band, values)
    assert result["start_distance"] == cfg.model.init_distance == 6.0
    for band, eq10 in result["keep_at_start"]["0"].items():  # every pixel at the start
        if eq10 is not None:
            assert all(eq10 <= result["keep_at_start"][limit][band] <= 1.0 for limit in limits[1:]), band
    near = result["keep"]["0"]["0-2"]
    assert near == [near[0]] * len(near)  # only the far band's distance changes
    errors = result["identity_error"]
    assert errors["sky"]["values"][2] < errors["static 2-5 m"]["values"][2]
