"""fdn.curve: the learning-curve writer (atomic JSON, resume, series)."""

from __future__ import annotations

import json
import math

import pytest

from fdn.curve import LearningCurve, load_curve, series
from fdn.errors import UserError


def test_points_are_written_after_every_add(tmp_path):
    path = tmp_path / "run" / "curve.json"
    curve = LearningCurve(path, meta={"supervision": "self"})
    curve.add(0, 0.0, metrics={"40": {"abs_rel": 0.9, "a1": 0.3}}, scale={"40": 1.1})
    assert json.loads(path.read_text())["points"][0]["metrics"]["40"]["abs_rel"] == 0.9
    curve.add(10, 5.5, metrics={"40": {"abs_rel": 0.5, "a1": float("nan")}}, pose={"rotation_deg": 0.2})
    data = load_curve(path)
    assert data["version"] == 1 and data["meta"] == {"supervision": "self"}
    assert [p["step"] for p in data["points"]] == [0, 10]
    assert data["points"][1]["metrics"]["40"]["a1"] is None  # non-finite -> null: valid JSON
    assert series(data, "metrics.40.abs_rel") == ([0.0, 10.0], [0.9, 0.5])
    assert series(data, "metrics.40.abs_rel", x="elapsed_s") == ([0.0, 5.5], [0.9, 0.5])
    assert series(data, "metrics.40.a1") == ([0.0], [0.3])  # the null point is skipped
    assert series(data, "pose.rotation_deg") == ([10.0], [0.2])


def test_same_step_replaces_and_steps_must_grow(tmp_path):
    curve = LearningCurve(tmp_path / "c.json")
    curve.add(5, 1.0, metrics={"40": {"abs_rel": 1.0}})
    curve.add(5, 1.0, metrics={"40": {"abs_rel": 0.7}})
    assert len(curve.points) == 1 and curve.points[0]["metrics"]["40"]["abs_rel"] == 0.7
    with pytest.raises(ValueError, match="step 3 after step 5"):
        curve.add(3, 2.0)


def test_resume_drops_points_beyond_the_resumed_step(tmp_path):
    path = tmp_path / "c.json"
    curve = LearningCurve(path, meta={"a": 1})
    for step in (0, 10, 20, 30):
        curve.add(step, step / 10)
    resumed = LearningCurve(path, meta={"b": 2}, resume_step=20)
    assert [p["step"] for p in resumed.points] == [0, 10, 20]
    assert resumed.meta == {"a": 1, "b": 2}
    fresh = LearningCurve(path)  # not resuming: a new curve
    assert fresh.points == []


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(UserError, match="no learning curve"):
        load_curve(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"x": 1}')
    with pytest.raises(UserError, match="bad.json"):
        load_curve(bad)
    assert math.isnan(float("nan"))
