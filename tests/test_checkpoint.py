"""fdn.checkpoint: safe loading (weights_only), RNG states as plain data, one-line errors
for foreign checkpoints, architecture overrides on resume and unusable --out folders,
through the `fdn` command line (fdn_cli) as a user meets them."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch

import fdn_cli
from fdn.checkpoint import check_output_dir, load_checkpoint, rng_state, set_rng_state
from fdn.config import load_config
from fdn.errors import UserError
from fdn.geometry.camera import FisheyeCamera
from fdn.training.train import Trainer
from test_data import write_sequence


class _SideEffect:
    """Unpickling this runs a shell command (the attack weights_only=True prevents)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def assert_one_line_error(capsys, argv: list[str], *expected: str) -> str:
    assert fdn_cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for text in expected:
        assert text in err, err
    return err


@pytest.fixture()
def training_run(tmp_path, front_json_path):
    """A training output folder whose last.pt is a real (untrained) training checkpoint."""
    calib = FisheyeCamera.from_woodscape(front_json_path).resized(160, 120).to_woodscape()
    seq = write_sequence(tmp_path / "seq", calib, [20.0] * 3)
    cfg = load_config("smoke", [f'data.sequences=["{seq}"]', "model.deformable=false", "train.progress=false"])
    out = tmp_path / "run"
    trainer = Trainer(cfg, out)
    trainer.save()
    return out, seq


def test_a_pickle_with_a_side_effect_is_refused_everywhere(tmp_path, capsys, front_json_path, front_jpg_path,
                                                          training_run):  # fmt: skip
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"config": {}, "distance_net": _SideEffect(marker), "version": 2}, evil)
    out_dir, seq = training_run
    assert_one_line_error(capsys, ["eval", "--checkpoint", str(evil), "--data", str(seq), "--out", str(tmp_path / "e")],
                    str(evil), "refused")  # fmt: skip
    assert_one_line_error(capsys, ["predict", "--checkpoint", str(evil), "--calib", str(front_json_path),
                             "--input", str(front_jpg_path), "--out", str(tmp_path / "p")], str(evil), "refused")  # fmt: skip
    last = out_dir / "checkpoints" / "last.pt"
    evil.replace(last)
    assert_one_line_error(capsys, ["train", "--resume", "--out", str(out_dir)], str(last), "refused")
    assert not marker.exists(), "unpickling ran the payload"


def test_foreign_checkpoints_give_one_line_errors(tmp_path, capsys, training_run):
    _, seq = training_run
    bad = tmp_path / "bad.pt"
    torch.save({"config": [1, 2, 3], "distance_net": {}}, bad)
    assert_one_line_error(capsys, ["eval", "--checkpoint", str(bad), "--data", str(seq), "--out", str(tmp_path / "e")],
                    str(bad), "'config' is not a table")  # fmt: skip
    torch.save([1, 2], bad)
    assert_one_line_error(capsys, ["eval", "--checkpoint", str(bad), "--data", str(seq), "--out", str(tmp_path / "e")],
                    str(bad), "not an fdn checkpoint")  # fmt: skip
    bad.write_bytes(b"not a zip file at all")
    assert_one_line_error(capsys, ["eval", "--checkpoint", str(bad), "--data", str(seq), "--out", str(tmp_path / "e")],
                    str(bad), "cannot be read")  # fmt: skip


@pytest.mark.parametrize("override", ["model.num_layers=50", "model.deformable=true", "model.norm=batch"])
def test_resume_refuses_an_architecture_override(capsys, training_run, override):
    out_dir, _ = training_run
    key = override.split("=")[0]
    assert_one_line_error(capsys, ["train", "--resume", "--out", str(out_dir), override], key, "architecture")


def test_a_training_checkpoint_is_tensors_and_plain_types(training_run):
    out_dir, _ = training_run
    state = load_checkpoint(out_dir / "checkpoints" / "last.pt")  # weights_only=True
    assert state["version"] == 2 and isinstance(state["config"], dict)
    assert isinstance(state["rng"]["numpy"]["keys"], torch.Tensor) and isinstance(state["rng"]["python"], list)


def test_rng_states_round_trip_through_a_safe_checkpoint(tmp_path):
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.standard_normal()  # numpy caches a Gaussian: has_gauss = 1
    path = tmp_path / "rng.pt"
    torch.save(rng_state(), path)
    expected = (torch.rand(3), np.random.standard_normal(3), np.random.random(), random.random())
    torch.manual_seed(9)
    np.random.seed(9)
    random.seed(9)
    set_rng_state(torch.load(path, weights_only=True))
    again = (torch.rand(3), np.random.standard_normal(3), np.random.random(), random.random())
    assert torch.equal(expected[0], again[0])
    np.testing.assert_array_equal(expected[1], again[1])
    assert expected[2:] == again[2:]


def test_out_that_cannot_be_a_folder_fails_before_any_work(tmp_path, capsys, front_json_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    missing = tmp_path / "missing.pt"  # would fail later: --out is checked first
    for out in (afile, afile / "sub"):
        assert_one_line_error(capsys, ["eval", "--checkpoint", str(missing), "--data", str(tmp_path), "--out", str(out)],
                        "--out", "not a folder")  # fmt: skip
        assert_one_line_error(capsys, ["predict", "--checkpoint", str(missing), "--calib", str(tmp_path / "no.json"),
                                 "--input", str(tmp_path), "--out", str(out)], "--out", "not a folder")  # fmt: skip
        assert_one_line_error(capsys, ["train", "--config", "smoke", "--out", str(out)], "--out", "not a folder")
    with pytest.raises(UserError, match="not a folder"):
        check_output_dir(afile / "a" / "b")
