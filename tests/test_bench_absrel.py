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


@pytest.mark.slow
def test_a_complete_set_is_read_beside_a_render_lock_and_a_changed_config_renders(tmp_path):
    """Two benchmarks started together on one finished set must both start: the second used to
    fail on the folders' render lock. A config that changed is still rendered (or refused)."""
    import fcntl
    import os

    text = absrel.DATASETS["tiny"].replace("frames = 8", "frames = 2")
    config, out = tmp_path / "set.toml", tmp_path / "data"
    assert absrel.render_config_text(text, config, out) == out
    folder = next(p for p in (out / "train").iterdir() if p.is_dir())
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another process rendering into it
        before = {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}
        assert absrel.render_config_text(text, config, out) == out  # complete: read, not rendered
        assert {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()} == before
        from synth.sequence import SequenceError

        with pytest.raises(SequenceError, match="being rendered by another process"):  # changed: it renders
            absrel.render_config_text(text.replace("frames = 2", "frames = 3"), config, out)
    finally:
        os.close(fd)
