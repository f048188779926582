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
    lists = absrel.parse_variants(["w:data.snippet_length=5,loss.max_offset_by_scale=[1,1,2,2],train.seed=1"], parser)
    assert lists == {"w": ["data.snippet_length=5", "loss.max_offset_by_scale=[1,1,2,2]", "train.seed=1"]}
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


def _banded(abs_rel: float, theta: list[float], seed_offset: float = 0.0) -> dict:
    run = _run(abs_rel, 0.7, 100)
    run["bands"] = {"by_theta": [{"theta_deg": [lo, hi], "abs_rel": v + seed_offset}
                                 for (lo, hi), v in zip([(0, 30), (30, 60), (60, 90), (90, 180)], theta)],
                    "by_distance": [{"range": [0, 5], "abs_rel": abs_rel}]}  # fmt: skip
    return run


def test_t_interval_matches_the_student_quantiles():
    from benchmarks.common import t_interval

    mean, half = t_interval([0.02, 0.04])  # sd = 0.01 * sqrt(2), t(0.975, 1) = 12.706
    assert mean == pytest.approx(0.03) and half == pytest.approx(12.7062 * 0.01, rel=1e-4)
    mean, half = t_interval([-0.05, -0.04, -0.06])  # sd 0.01, t(0.975, 2) = 4.303
    assert mean == pytest.approx(-0.05) and half == pytest.approx(4.3027 * 0.01 / 3**0.5, rel=1e-4)
    assert t_interval([0.3])[0] == 0.3 and t_interval([0.3])[1] != t_interval([0.3])[1]  # NaN with one value


def test_compare_seeds_pairs_by_seed_and_reads_the_interval():
    # seed 1 is worse for every configuration by 0.1: unpaired, the spread would hide the lever
    records = [{"runs": {f"base_seed{s}": _banded(0.20 + 0.1 * s, [0.1, 0.3, 0.4, 0.3], 0.1 * s),
                         f"lever_seed{s}": _banded(0.20 + 0.1 * s + d, [0.1, 0.3 + d, 0.4, 0.3], 0.1 * s),
                         f"noisy_seed{s}": _banded(0.20 + 0.1 * s + n, [0.1, 0.3, 0.4, 0.3], 0.1 * s)}}
               for s, d, n in ((0, -0.05, 0.03), (1, -0.04, -0.03), (2, -0.06, 0.0))]  # fmt: skip
    comparison = absrel.compare_seeds(records, "base")
    lever = comparison["lever"]
    assert lever["seeds"] == [0, 1, 2] and lever["delta_mean"] == pytest.approx(-0.05)
    assert lever["delta_ci95"] == pytest.approx(4.3027 * 0.01 / 3**0.5, rel=1e-4) and lever["verdict"] == "better"
    assert comparison["noisy"]["verdict"] == "within noise"
    theta = lever["bands"]["by_theta"]
    assert [b["verdict"] for b in theta] == ["within noise", "better", "within noise", "within noise"]
    summary = absrel.summarise_seeds(records)
    assert summary["base"]["bands"]["by_theta"]["abs_rel_mean"] == pytest.approx([0.2, 0.4, 0.5, 0.4])
    assert summary["base"]["bands"]["by_theta"]["ranges"][3] == [90, 180]
    base = {"prior": {"metrics": {"40": {"abs_rel": 0.31, "a1": 0.79, "rmse": 5.6}}, "scale": {"40": 1.0},
                      "bands": {"by_theta": [{"theta_deg": [lo, hi], "abs_rel": 0.45}
                                             for lo, hi in [(0, 30), (30, 60), (60, 90), (90, 180)]]}}}  # fmt: skip
    table = absrel.summary_markdown(summary, base, comparison, "base")
    assert "| lever | 3 | 0.250 ± 0.095 |" in table and "| -0.050 ± 0.025 | better | 0/3 |" in table
    assert comparison["noisy"]["seeds_worse"] == 1  # +0.03, -0.03, 0.0
    assert "| base | 0.200* | 0.400* | 0.500 | 0.400* |" in table  # * where the band beats the prior's 0.45
    with pytest.raises(ValueError, match="reference configuration 'full'"):
        absrel.compare_seeds(records, "full")


def test_the_motion_bands_are_summarised_and_tabled_by_name():
    """by_motion's spans are names ("static", "moving"), not ranges: averaged over seeds and labelled as such."""
    def run(static: float, moving: float) -> dict:
        r = _run(static, 0.7, 100)
        r["bands"] = {"by_motion": [{"motion": "static", "abs_rel": static}, {"motion": "moving", "abs_rel": moving}],
                      "static_by_distance": [{"range": [0.0, 5.0], "abs_rel": static - 0.05},
                                             {"range": [5.0, 10.0], "abs_rel": static + 0.05}]}  # fmt: skip
        return r

    records = [{"runs": {f"base_seed{s}": run(0.18 + 0.01 * s, 1.2 + 0.1 * s)}} for s in (0, 1)]
    summary = absrel.summarise_seeds(records)
    assert summary["base"]["bands"]["by_motion"]["ranges"] == ["static", "moving"]
    assert summary["base"]["bands"]["by_motion"]["abs_rel_mean"] == pytest.approx([0.185, 1.25])
    base = {"prior": {"metrics": {"40": {"abs_rel": 0.31, "a1": 0.79, "rmse": 5.6}}, "scale": {"40": 1.0},
                      "bands": {"by_motion": [{"motion": "static", "abs_rel": 0.2}, {"motion": "moving", "abs_rel": 2.8}],
                                "static_by_distance": [{"range": [0.0, 5.0], "abs_rel": 0.15},
                                                       {"range": [5.0, 10.0], "abs_rel": 0.22}]}}}  # fmt: skip
    table = absrel.summary_markdown(summary, base)
    assert "| configuration | static scene | moving objects |" in table
    assert "| base | 0.185* | 1.250* |" in table
    assert summary["base"]["bands"]["static_by_distance"]["abs_rel_mean"] == pytest.approx([0.135, 0.235])
    assert "by ground-truth distance on the static scene" in table
    assert "| configuration | static 0-5 m | static 5-10 m |" in table and "| base | 0.135* | 0.235 |" in table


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


def _dataset_configs(tmp_path, *kinds: str) -> list[dict]:
    """The benchmark's dataset configs of these kinds, loaded as synth.dataset loads a TOML file."""
    from synth.dataset import load_config as load_dataset_config

    configs = []
    for kind in kinds:
        path = tmp_path / f"{kind}.toml"
        path.write_text(absrel.DATASETS[kind])
        configs.append(load_dataset_config(path))
    return configs


def test_the_24_scene_set_is_the_full_set_with_more_training_scenes(tmp_path):
    """--data scenes24 differs from the full set only in its training split (a superset)."""
    full, more = _dataset_configs(tmp_path, "full", "scenes24")
    assert more["splits"]["val"] == full["splits"]["val"] and more["splits"]["test"] == full["splits"]["test"]
    assert {k: v for k, v in more.items() if k not in ("splits", "name")} == \
        {k: v for k, v in full.items() if k not in ("splits", "name")}  # fmt: skip
    seeds = {preset: set(s) for preset, s in more["splits"]["train"].items()}
    assert sum(len(s) for s in seeds.values()) == 24
    assert all(set(full["splits"]["train"][p]) < seeds[p] for p in seeds)
    held_out = {s for split in ("val", "test") for v in full["splits"][split].values() for s in v}
    assert not held_out & set().union(*seeds.values())


def test_the_brighter_set_is_the_full_set_one_stop_up(tmp_path):
    """--data exposure_1ev differs from the full set only in its exposure (and name)."""
    full, bright = _dataset_configs(tmp_path, "full", "exposure_1ev")
    assert full["exposure_ev"] == 0.0 and bright["exposure_ev"] == 1.0
    assert {k: v for k, v in bright.items() if k not in ("exposure_ev", "name")} == \
        {k: v for k, v in full.items() if k not in ("exposure_ev", "name")}  # fmt: skip


def test_a_configuration_of_one_seed_has_no_interval_and_its_record_is_valid_json(tmp_path):
    """A one-seed configuration (e.g. a supervised ceiling beside two-seed levers) reads "one seed",
    its half-widths are None (JSON has no NaN: the writer refuses it) and the table prints no ±."""
    from fdn.atomic import write_json

    records = [{"runs": {"base_seed0": _banded(0.20, [0.1, 0.3, 0.4, 0.3], 0.0),
                         "base_seed1": _banded(0.22, [0.1, 0.3, 0.4, 0.3], 0.0),
                         "ceiling_seed0": _banded(0.15, [0.1, 0.2, 0.3, 0.3], 0.0)}}]  # fmt: skip
    summary = absrel.summarise_seeds(records)
    comparison = absrel.compare_seeds(records, "base")
    assert summary["ceiling"]["abs_rel_ci95"] is None and summary["base"]["abs_rel_ci95"] > 0
    assert comparison["ceiling"]["verdict"] == "one seed" and comparison["ceiling"]["delta_ci95"] is None
    assert comparison["ceiling"]["delta_mean"] == pytest.approx(-0.05)
    write_json(tmp_path / "merged.json", {"summary": summary, "comparison": comparison})
    base = {"prior": {"metrics": {"40": {"abs_rel": 0.31, "a1": 0.79, "rmse": 5.6}}, "scale": {"40": 1.0}}}
    row = next(r for r in absrel.summary_markdown(summary, base, comparison, "base").splitlines()
               if r.startswith("| ceiling"))  # fmt: skip
    assert "| -0.050 | one seed | 0/1 |" in row


def test_rescore_adds_the_new_bands_and_refuses_a_checkpoint_that_scores_otherwise(tmp_path):
    """--rescore: the recorded runs' checkpoints scored again (new band families), their metrics as recorded."""
    ckpt = tmp_path / "last.pt"
    ckpt.write_bytes(b"weights")
    run = {**_run(0.2, 0.7, 250), "checkpoint": str(ckpt), "curve": [{"step": 0}], "bands": {"by_theta": []}}
    gone = {**_run(0.3, 0.6, 250), "checkpoint": str(tmp_path / "elsewhere.pt")}
    record = {"runs": {"base_seed0": run, "lever_seed0": gone}, "reference": "base",
              "summary": {"base": {}}, "baselines_test": {"old": True}}  # fmt: skip
    static = [{"range": [0.0, 5.0], "abs_rel": 0.15}]
    scored = {"metrics": {"40": {"abs_rel": 0.2 + 0.5 * absrel.RESCORE_TOLERANCE, "a1": 0.7, "rmse": 5.0}},
              "bands": {"by_theta": [], "static_by_distance": static}, "scale_ratio": 1.02}  # fmt: skip
    prior = {"prior": {"metrics": {"40": {"abs_rel": 0.31, "a1": 0.79, "rmse": 5.6}}, "scale": {"40": 1.0},
                       "bands": {"static_by_distance": [{"range": [0.0, 5.0], "abs_rel": 0.2}]}}}  # fmt: skip
    calls: list = []
    out, skipped = absrel.rescore_record(record, lambda c: calls.append(c) or scored, lambda: prior)
    assert calls == [ckpt] and skipped == ["lever_seed0"]
    new = out["runs"]["base_seed0"]
    assert new["bands"]["static_by_distance"] == static and new["scale_ratio"] == 1.02
    assert new["curve"] == [{"step": 0}] and new["steps"] == 250  # the training's record kept
    assert out["runs"]["lever_seed0"] is gone and out["baselines_test"] is prior
    assert record["runs"]["base_seed0"]["bands"] == {"by_theta": []}  # the input record is not changed
    assert out["summary"]["base"]["bands"]["static_by_distance"]["abs_rel_mean"] == [0.15]
    assert "| base | 0.150* |" in out["table_40"]  # the summary's tables from the new bands
    off = {**scored, "metrics": {"40": {"abs_rel": 0.2 + 2 * absrel.RESCORE_TOLERANCE}}}
    with pytest.raises(SystemExit, match="run 'base_seed0': .* scores Abs Rel 0.20020 .* the record 0.20000"):
        absrel.rescore_record(record, lambda c: off, lambda: prior)


def test_a_record_that_cannot_be_read_is_one_line_naming_the_option_and_the_file(tmp_path):
    with pytest.raises(SystemExit, match=r"^--rescore .*missing\.json: no such record$"):
        absrel.read_record(tmp_path / "missing.json", "--rescore")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(SystemExit, match=r"^--summarise .*bad\.json: not a readable JSON record"):
        absrel.read_record(tmp_path / "bad.json", "--summarise")
    (tmp_path / "other.json").write_text('{"commit": "abc"}')
    with pytest.raises(SystemExit, match="field 'runs' is missing"):
        absrel.read_record(tmp_path / "other.json", "--fresh")
    (tmp_path / "ok.json").write_text('{"runs": {}}')
    assert absrel.read_record(tmp_path / "ok.json", "--fresh") == {"runs": {}}


def test_summarise_names_each_records_dataset_where_they_differ(tmp_path, monkeypatch, capsys):
    """A lever on the renders (another dataset) merged with runs on the full set keeps both datasets."""
    import json

    monkeypatch.setattr(absrel, "RESULTS", tmp_path)
    monkeypatch.setattr(absrel, "write_json", lambda path, payload: (path.write_text(json.dumps(payload)), path)[1])
    base = {"prior": {"metrics": {"40": {"abs_rel": 0.31, "a1": 0.79, "rmse": 5.6}}, "scale": {"40": 1.0}}}
    files = []
    for name, dataset, runs in (("a.json", "full", {"base_seed0": _run(0.22, 0.7, 250), "base_seed1": _run(0.23, 0.7, 250)}),
                                ("b.json", "bright", {"ev1_seed0": _run(0.20, 0.7, 250), "ev1_seed1": _run(0.21, 0.7, 250)})):
        (tmp_path / name).write_text(json.dumps({"commit": "c", "dataset": dataset, "baselines_test": base, "runs": runs}))
        files.append(str(tmp_path / name))
    assert absrel.summarise_command(files, "sweep_x", "base") == 0
    merged = json.loads((tmp_path / "sweep_x.json").read_text())
    assert merged["datasets"] == {"a.json": "full", "b.json": "bright"}
    assert merged["comparison"]["ev1"]["delta_mean"] == pytest.approx(-0.02)
    assert "trained on different datasets" in capsys.readouterr().out
    # one dataset: no "datasets" key
    assert absrel.summarise_command(files[:1], "sweep_y", "base") == 0
    assert "datasets" not in json.loads((tmp_path / "sweep_y.json").read_text())
