"""fdn.evaluation.curve: the learning-curve writer (atomic JSON, resume, series)."""

from __future__ import annotations

import json
import math

import pytest

from fdn.errors import UserError
from fdn.evaluation.curve import LearningCurve, load_curve, series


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


def test_curve_picture_puts_values_where_they_belong():
    import numpy as np

    from fdn import viz

    img = viz.draw_curves({"run": ([0.0, 10.0], [1.0, 1.0])}, {"prior": 0.5}, size=(400, 300), ymin=0.0, ymax=1.0)
    assert img.shape == (300, 400, 3) and img.dtype == np.uint8
    left, top, bottom, right = 64, 24, 44, 16  # the plot box of draw_curves (no title)
    ph = 300 - top - bottom
    row = int(round(top + 0.5 * ph))  # y = 0.5 of [0, 1]
    dashed = img[row, left + 1 : left + 7]  # the first dash of the horizontal line
    assert (dashed == np.array(viz._PALETTE[1], np.uint8)).all()
    top_row = img[top, left + 10 : left + 100]  # y = 1.0: the run's line along the top edge
    assert (top_row == np.array(viz._PALETTE[0], np.uint8)).all(axis=-1).any()


def test_colorbar_runs_from_far_at_the_top_to_near_at_the_bottom():
    import numpy as np

    from fdn import viz

    bar = viz.distance_colorbar(100, 0.5, 40.0)
    far = viz.colorize_distance(np.array([[40.0]]), 40.0, 0.5)[0, 0]
    near = viz.colorize_distance(np.array([[0.5]]), 40.0, 0.5)[0, 0]
    np.testing.assert_array_equal(bar[0, 0], far)
    np.testing.assert_array_equal(bar[-1, 0], near)
    panel = viz.with_colorbar(np.zeros((100, 50, 3), np.uint8), 0.5, 40.0)
    assert panel.shape == (100, 50 + 2 + 70, 3)
