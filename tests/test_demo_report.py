"""The demo report's comparison: this run, the published model, the baselines, which rows beat the prior."""

from __future__ import annotations

from fdn.evaluation.baselines import BASELINE_NAMES
from fdn.evaluation.metrics import METRIC_NAMES
from fdn_cli import demo


def _metrics(abs_rel: float) -> dict[str, float]:
    return {k: (abs_rel if k == "abs_rel" else 0.5) for k in METRIC_NAMES}


def _results(abs_rel: float, scale: float = 1.01) -> dict:
    return {"metrics": {"40": _metrics(abs_rel)}, "scale_ratio": scale,
            "baselines": {"constant": {"metrics": {"40": _metrics(1.05)}, "scale": {"40": 0.87}},
                          "prior": {"metrics": {"40": _metrics(0.31)}, "scale": {"40": 1.0}}}}  # fmt: skip


def test_comparison_has_the_run_the_published_model_and_the_baselines():
    text = demo._comparison(_results(0.45), {"step": 120}, {"metrics": {"40": _metrics(0.2)}, "scale_ratio": 0.99})
    rows = {line.split("|")[1].strip(): line for line in text.splitlines()[2:]}
    assert "this demo run (120 steps)" in rows and set(BASELINE_NAMES.values()) <= set(rows)
    assert rows[BASELINE_NAMES["prior"]].rstrip(" |").endswith("(reference)")
    run = next(v for k, v in rows.items() if k.startswith("this demo run"))
    published = next(v for k, v in rows.items() if k.startswith("published model"))
    assert "0.450" in run and run.rstrip(" |").endswith("no")  # 0.45 does not beat the prior's 0.31
    assert "0.200" in published and published.rstrip(" |").endswith("yes")
    assert "0.990" in published  # its own scale ratio


def test_prior_sentence_names_exactly_the_rows_that_beat_the_prior():
    text = demo._prior_sentence(_results(0.45), {"metrics": {"40": _metrics(0.2)}})
    assert "Abs Rel 0.310" in text
    beaten = text.split("rows that beat it: ")[1]
    assert "the published model" in beaten and "the paper (WoodScape)" in beaten
    assert "this demo run" not in beaten and "constant" not in beaten
    assert "this demo run" in demo._prior_sentence(_results(0.25), None).split("rows that beat it: ")[1]
