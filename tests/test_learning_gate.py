"""The learning gate: short fixed-seed self-supervised runs on a small rendered set, at two
network sizes, must beat their image-blind prior on a held-out scene, and the larger size
must learn no worse than the smaller one at equal steps (benchmarks/gate.py holds the
weights gate).

The prior (fdn.evaluation.baselines: for every pixel, the median ground-truth distance of the
training frames) never looks at the image; on a fixed rig in similar streets it is
strong. A network that does not beat it after training has not learnt to read distance
from the image: a broken loss, warp, pose, scale or data path shows up here as a failure,
not as a silently worse number. The loss never reads the ground truth.

The two sizes catch what breaks with resolution: until the objective computed each
scale at its own resolution (fdn.objective.objective, loss.scale_resolution), 256x128 left the
nearest road far while 128x64 learnt it (README, "The resolution failure"). Measured on
the 2-core AMD EPYC, 120 steps each, Abs Rel at 40 m on the held-out scene against the
prior: 128x64 0.511 / 0.605, 256x128 0.566 / 0.618; with every scale upsampled to the
input first (loss.scale_resolution = "input", the code before) 256x128 scored 0.803.

The set is the benchmark's (benchmarks/absrel.py) in small: path traced at 320x240, the
benchmark's crop (256x128 of it is the native resolution). Cheaper settings do not learn
enough in a test's budget (measured, all worse than their prior): albedo shading at
160x120 with the network at 64x32 (240 steps: 0.495 vs 0.401) or at 128x64 (150 steps:
0.635 vs 0.569). The two sizes are separate tests that share the rendered set and each
other's results through files under a lock, so that pytest-xdist runs them side by side.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from filelock import FileLock

from benchmarks.gate import LEARNING_GATE_SET, LEARNING_GATE_STEPS
from fdn.checkpoint import load_distance_net
from fdn.config import load_config
from fdn.evaluation.baselines import fit_baselines
from fdn.evaluation.validation import HeldOutFrames
from fdn.training.train import Trainer

SMALL_SET, STEPS = LEARNING_GATE_SET, LEARNING_GATE_STEPS  # benchmarks/gate.py: one definition (also camera_models)
LOW, HIGH = (128, 64), (256, 128)  # network sizes
#: 256x128 may score this much above 128x64 at equal steps (measured 0.055 above; the scale
#: failure put it 0.29 above)
MARGIN = 0.08


@pytest.fixture(scope="session")
def shared_dir(tmp_path_factory) -> Path:
    """A folder this test session's xdist workers share (its own temp folder without xdist)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def gate_data(shared_dir: Path) -> Path:
    from synth.dataset import render_dataset

    data = shared_dir / "learning_gate_data"
    with FileLock(str(data) + ".lock"):
        if not (data / "manifest.json").is_file():
            config = shared_dir / "learning_gate.toml"
            config.write_text(SMALL_SET)
            render_dataset(config, data, progress=False)
    return data


def _trained(data: Path, shared_dir: Path, width: int, height: int) -> dict[str, float]:
    """Train ``STEPS`` steps at width x height (once per session) and score it and the baselines."""
    result = shared_dir / f"learning_gate_{width}x{height}.json"
    with FileLock(str(result) + ".lock"):
        if result.is_file():
            return json.loads(result.read_text())
        cfg = load_config("cpu", [f"data.dataset={data}", f"data.width={width}", f"data.height={height}",
                                  f"train.max_steps={STEPS}", "train.time_budget_s=0", "train.epochs=100000",
                                  "train.val_every=0", "train.progress=false", "train.device=cpu", "train.seed=0",
                                  "train.checkpoint_every_s=100000", "train.threads=0"])  # fmt: skip (threads: the worker's)
        summary = Trainer(cfg, shared_dir / f"learning_gate_run_{width}x{height}").train()
        assert summary["step"] == STEPS
        net, _, _ = load_distance_net(summary["checkpoint"])
        frames = HeldOutFrames(cfg, data, split="test")
        fitted = fit_baselines(cfg, data)
        ours = frames.evaluate(net)
        scores = {"abs_rel": ours["metrics"]["40"]["abs_rel"], "scale": ours["scale"]["40"],
                  "prior": frames.evaluate(fitted.net("prior"))["metrics"]["40"]["abs_rel"],
                  "constant": frames.evaluate(fitted.net("constant"))["metrics"]["40"]["abs_rel"]}  # fmt: skip
        result.write_text(json.dumps(scores))
        return scores


def _beats_the_prior(got: dict[str, float]) -> bool:
    """Ours below the per-pixel prior below the constant, and metric scale from the vehicle speed
    (no median scaling)."""
    print(got)
    return got["abs_rel"] < got["prior"] < got["constant"] and 0.8 < got["scale"] < 1.25


@pytest.mark.slow
def test_short_training_beats_the_image_blind_prior_on_a_held_out_scene(gate_data, shared_dir):
    low = _trained(gate_data, shared_dir, *LOW)
    assert _beats_the_prior(low), f"{LOW[0]}x{LOW[1]}, Abs Rel at 40 m: {low}"


@pytest.mark.slow
def test_at_the_larger_size_it_beats_its_prior_and_learns_no_worse_at_equal_steps(gate_data, shared_dir):
    high = _trained(gate_data, shared_dir, *HIGH)
    assert _beats_the_prior(high), f"{HIGH[0]}x{HIGH[1]}, Abs Rel at 40 m: {high}"
    low = _trained(gate_data, shared_dir, *LOW)  # the other test's run (trained here if it has not run)
    assert high["abs_rel"] <= low["abs_rel"] + MARGIN, (
        f"Abs Rel at 40 m after {STEPS} steps: {HIGH[0]}x{HIGH[1]} {high['abs_rel']:.3f}, "
        f"{LOW[0]}x{LOW[1]} {low['abs_rel']:.3f} (+{MARGIN} allowed)")  # fmt: skip
