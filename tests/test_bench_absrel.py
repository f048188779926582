"""benchmarks.absrel's bookkeeping: sweep variants, the ablation's mean and spread over seeds."""

from __future__ import annotations

import argparse
import statistics

import pytest

from benchmarks import absrel


def test_parse_variants_labels_and_overrides():
    parser = argparse.ArgumentParser()
    got = absrel.parse_variants(["base:", "hi:data.width=256,data.height=128"], parser)
    assert got == {"base": [], "hi": ["data.width=256", "data.height=128"]}
    for bad in (["nolabel"], ["a:", "a:x=1"], ["a:x"]):
        with pytest.raises(SystemExit):
            absrel.parse_variants(bad, parser)


def _run(abs_rel: float, a1: float, steps: int) -> dict:
    return {"metrics": {"40": {"abs_rel": abs_rel, "a1": a1, "rmse": 5.0}}, "scale_ratio": 1.01, "steps": steps}


def test_summarise_seeds_groups_configurations_across_records():
    seed0 = {"runs": {"full_seed0": _run(0.20, 0.70, 100), "no_csdcl_seed0": _run(0.25, 0.60, 120)}}
    seed1 = {"runs": {"full_seed1": _run(0.24, 0.74, 110), "no_csdcl_seed1": _run(0.27, 0.62, 118)}}
    summary = absrel.summarise_seeds([seed0, seed1])
    assert set(summary) == {"full", "no_csdcl"}
    full = summary["full"]
    assert full["seeds"] == [0, 1]
    assert full["abs_rel_mean"] == pytest.approx(0.22)
    assert full["abs_rel_std"] == pytest.approx(statistics.stdev([0.20, 0.24]))
    assert full["steps_mean"] == pytest.approx(105)
    assert absrel.summarise_seeds([seed0])["full"]["abs_rel_std"] == 0.0
    base = {"prior": {"metrics": {"40": {"abs_rel": 0.31, "a1": 0.79, "rmse": 5.6}}, "scale": {"40": 1.0}}}
    table = absrel.summary_markdown(summary, base)
    assert "| full | 2 | 0.220 ± 0.028 |" in table and "| per-pixel prior (image-blind) | | 0.310 |" in table
