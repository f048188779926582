"""The learning gate: a short fixed-seed self-supervised run on a tiny rendered set must beat
its image-blind prior on a held-out scene (benchmarks/gate.py holds the weights gate).

The prior (fdn.baselines: the per-pixel median ground-truth distance of the training
frames) never looks at the image; on a fixed rig in similar streets it is strong. A
network that does not beat it after training has not learnt to read distance from the
image: a broken loss, warp, pose, scale or data path shows up here as a failure, not as
a silently worse number.
"""

from __future__ import annotations

import pytest

from fdn.config import load_config
from fdn.evaluate import evaluate
from fdn.train import Trainer

#: Two training scenes and a held-out one (another seed), at a small rendering cost.
TINY_SET = """name = "learning_gate"
frames = {frames}
size = "160x120"
fps = 10
shading = "albedo"
spp = 4

[splits.train]
city = [1]
residential = [2]

[splits.test]
city = [101]
"""
STEPS = 240


@pytest.mark.slow
def test_short_training_beats_the_image_blind_prior(tmp_path):
    from synth.dataset import render_dataset

    config = tmp_path / "tiny.toml"
    config.write_text(TINY_SET.format(frames=12))
    data = tmp_path / "data"
    render_dataset(config, data, progress=False)
    cfg = load_config("cpu", [f"data.dataset={data}", "data.width=64", "data.height=32", f"train.max_steps={STEPS}",
                              "train.time_budget_s=0", "train.epochs=100000", "train.val_every=0",
                              "train.progress=false", "train.device=cpu", "train.seed=0",
                              "train.checkpoint_every_s=100000"])  # fmt: skip
    summary = Trainer(cfg, tmp_path / "run").train()
    assert summary["step"] == STEPS
    result = evaluate(summary["checkpoint"], data, "test", out_dir=None, pictures=0, device="cpu")
    ours = result["metrics"]["40"]["abs_rel"]
    prior = result["baselines"]["prior"]["metrics"]["40"]["abs_rel"]
    constant = result["baselines"]["constant"]["metrics"]["40"]["abs_rel"]
    assert ours < prior < constant, f"Abs Rel at 40 m: trained {ours:.3f}, prior {prior:.3f}, constant {constant:.3f}"
    assert 0.8 < result["scale_ratio"] < 1.25  # metric scale from the vehicle speed, no median scaling
