"""The learning gate: a short fixed-seed self-supervised run on a small rendered set must
beat its image-blind prior on a held-out scene (benchmarks/gate.py holds the weights gate).

The prior (fdn.baselines: for every pixel, the median ground-truth distance of the
training frames) never looks at the image; on a fixed rig in similar streets it is
strong. A network that does not beat it after training has not learnt to read distance
from the image: a broken loss, warp, pose, scale or data path shows up here as a failure,
not as a silently worse number. The loss never reads the ground truth.

The set is the benchmark's (benchmarks/absrel.py) in small: path traced at 320x240, the
network at 128x64 (the cpu preset). Measured on the 2-core Xeon with this configuration:
Abs Rel at 40 m 0.557 against the prior's 0.605 after 120 steps (about 4 minutes). Cheaper
settings do not learn enough in a test's budget (measured, all worse than their prior):
albedo shading at 160x120 with the network at 64x32 (240 steps: 0.495 vs 0.401) or at
128x64 (150 steps: 0.635 vs 0.569).
"""

from __future__ import annotations

import pytest

from fdn.baselines import fit_baselines
from fdn.checkpoint import load_distance_net
from fdn.config import load_config
from fdn.train import Trainer
from fdn.validation import HeldOutFrames

#: Three training scenes and a held-out one (another seed), at the benchmark's rendering settings.
SMALL_SET = """name = "learning_gate"
frames = 16
size = "320x240"
fps = 15
shading = "path"
spp = 8

[splits.train]
city = [1]
residential = [2]
suburban = [3]

[splits.test]
city = [101]
"""
STEPS = 120


@pytest.mark.slow
def test_short_training_beats_the_image_blind_prior_on_a_held_out_scene(tmp_path):
    from synth.dataset import render_dataset

    config = tmp_path / "small.toml"
    config.write_text(SMALL_SET)
    data = tmp_path / "data"
    render_dataset(config, data, progress=False)
    cfg = load_config("cpu", [f"data.dataset={data}", "data.width=128", "data.height=64", f"train.max_steps={STEPS}",
                              "train.time_budget_s=0", "train.epochs=100000", "train.val_every=0",
                              "train.progress=false", "train.device=cpu", "train.seed=0",
                              "train.checkpoint_every_s=100000", "train.threads=0"])  # fmt: skip (threads: the worker's)
    summary = Trainer(cfg, tmp_path / "run").train()
    assert summary["step"] == STEPS
    net, _, _ = load_distance_net(summary["checkpoint"])
    frames = HeldOutFrames(cfg, data, split="test")
    fitted = fit_baselines(cfg, data)
    ours = frames.evaluate(net)
    prior = frames.evaluate(fitted.net("prior"))["metrics"]["40"]["abs_rel"]
    constant = frames.evaluate(fitted.net("constant"))["metrics"]["40"]["abs_rel"]
    got = ours["metrics"]["40"]["abs_rel"]
    assert got < prior < constant, f"Abs Rel at 40 m: trained {got:.3f}, prior {prior:.3f}, constant {constant:.3f}"
    assert 0.8 < ours["scale"]["40"] < 1.25  # metric scale from the vehicle speed, no median scaling
