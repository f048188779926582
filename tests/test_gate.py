"""The published model and the regression gate (benchmarks/gate.py).

The gate test renders the gate set and evaluates the committed half-precision
weights on it: any drift in rendering, geometry, preprocessing, the networks or
the metrics moves the Abs Rel recorded in benchmarks/results/published.json.
"""

from __future__ import annotations

import copy
import json

import pytest
import torch

from benchmarks import gate
from fdn.checkpoint import (PUBLISHED, build_networks, load_checkpoint, load_distance_net, publish_distance_net,
                            resolve_checkpoint, save_model_checkpoint)  # fmt: skip
from fdn.config import load_config


def _tiny_checkpoint(path, seed: int = 0):
    cfg = load_config("smoke", ["model.deformable=false"])
    torch.manual_seed(seed)
    net, pose = build_networks(cfg)
    save_model_checkpoint(path, cfg, net, pose)
    return cfg, net


def test_published_weights_are_half_precision_and_load_as_the_rounded_float32_network(tmp_path):
    cfg, net = _tiny_checkpoint(tmp_path / "run.pt")
    publish_distance_net(tmp_path / "run.pt", tmp_path / "pub.pt", {"benchmark": "x", "steps": 3})
    state = load_checkpoint(tmp_path / "pub.pt")
    assert "pose_net" not in state and "optimizer" not in state and state["published"]["steps"] == 3
    assert all(v.dtype == torch.float16 for v in state["distance_net"].values() if v.is_floating_point())
    assert (tmp_path / "pub.pt").stat().st_size < 0.6 * (tmp_path / "run.pt").stat().st_size  # no pose net, 2 bytes
    loaded, _, _ = load_distance_net(tmp_path / "pub.pt")
    # the independent reference: the float32 network with every weight rounded through float16 by hand
    reference = copy.deepcopy(net)
    reference.load_state_dict({k: v.half().float() for k, v in net.state_dict().items()})
    reference.eval()
    x = torch.rand(1, 3, cfg.data.height, cfg.data.width)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x)[0], reference(x)[0], rtol=0, atol=0)
        rounded = (loaded(x)[0] - net.eval()(x)[0]).abs().max()
    assert rounded > 0  # the half precision is real (the test would not see a float32 copy)


def test_checkpoint_published_names_the_shipped_weights(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_checkpoint("published") == PUBLISHED
    (tmp_path / "published").write_text("a file of that name wins")
    assert resolve_checkpoint("published").resolve() == (tmp_path / "published").resolve()
    assert resolve_checkpoint("runs/x.pt").as_posix() == "runs/x.pt"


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


@pytest.mark.slow
def test_published_weights_reproduce_the_recorded_gate_abs_rel(tmp_path):
    """The regression gate: render the fixed set, evaluate the committed weights, compare with the record."""
    record = json.loads(gate.RECORD.read_text())
    problems = gate.check(tmp_path)
    assert problems == [], "; ".join(problems)
    # and the record means something: the published model beats the image-blind prior on the benchmark's test set
    assert record["benchmark_test"]["metrics"]["40"]["abs_rel"] < record["benchmark_test"]["prior_40_abs_rel"]
    # mixed precision must not change the answer (issue 8): bfloat16 evaluation of the same frames
    # (already rendered: render_gate resumes) within 0.005 Abs Rel of float32 at 40 m
    bf16 = gate.evaluate_weights(PUBLISHED, gate.render_gate(tmp_path), precision="bfloat16")
    f32 = record["gate"]["metrics"]["40"]["abs_rel"]
    assert bf16["frames"] == record["gate"]["frames"]
    assert abs(bf16["metrics"]["40"]["abs_rel"] - f32) <= 0.005
    assert bf16["metrics"]["40"]["abs_rel"] != f32  # the bfloat16 path really ran (rounding moves the metric)
