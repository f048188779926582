"""The regression gate of the published model (benchmarks/gate.py); writing the published
model is ``fdn publish`` (tests/test_publish.py).

The gate test renders the gate set and evaluates the committed half-precision
weights on it: any drift in rendering, geometry, preprocessing, the networks or
the metrics moves the Abs Rel recorded in benchmarks/results/published.json.
"""

from __future__ import annotations

import json

import pytest

from benchmarks import gate
from fdn.checkpoint import PUBLISHED


def test_drift_reports_each_metric_that_moved_beyond_the_tolerance():
    recorded = {"frames": 12, "metrics": {"40": {k: 0.2 for k in gate.GATE_KEYS}, "80": {k: 0.3 for k in gate.GATE_KEYS}}}
    same = json.loads(json.dumps(recorded))
    same["metrics"]["40"]["abs_rel"] += 0.9 * gate.TOLERANCE
    assert gate.drift(same, recorded) == []
    moved = json.loads(json.dumps(recorded))
    moved["metrics"]["80"]["a1"] -= 2 * gate.TOLERANCE
    moved["frames"] = 11
    problems = gate.drift(moved, recorded)
    assert len(problems) == 2 and problems[0].startswith("80 m a1: recorded 0.3000")
    assert "frames" in problems[1]


def test_gate_publish_points_to_the_fdn_command(tmp_path, capsys):
    """Publishing is no longer a side effect of the gate: one line naming `fdn publish`, nothing written."""
    shipped = PUBLISHED.stat().st_mtime_ns
    assert gate.main(["--publish", str(tmp_path / "run.pt"), "--work", str(tmp_path / "gate")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"`fdn publish {tmp_path / 'run.pt'}`" in err
    assert PUBLISHED.stat().st_mtime_ns == shipped and list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_published_weights_reproduce_the_recorded_gate_abs_rel(gate_work):
    """The regression gate: render the fixed set, evaluate the committed weights, compare with the record."""
    record = json.loads(gate.RECORD.read_text())
    problems = gate.check(gate_work)
    assert problems == [], "; ".join(problems)
    # and the record means something: the published model beats the image-blind prior on the benchmark's test set
    assert record["benchmark_test"]["metrics"]["40"]["abs_rel"] < record["benchmark_test"]["prior_40_abs_rel"]
    # mixed precision must not change the answer (issue 8): bfloat16 evaluation of the same frames
    # (already rendered: render_gate resumes) within 0.005 Abs Rel of float32 at 40 m
    bf16 = gate.evaluate_weights(PUBLISHED, gate.render_gate(gate_work), precision="bfloat16")
    f32 = record["gate"]["metrics"]["40"]["abs_rel"]
    assert bf16["frames"] == record["gate"]["frames"]
    assert abs(bf16["metrics"]["40"]["abs_rel"] - f32) <= 0.005
    assert bf16["metrics"]["40"]["abs_rel"] != f32  # the bfloat16 path really ran (rounding moves the metric)
