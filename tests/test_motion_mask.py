"""loss.motion_mask: the recorded moving objects (dynamic/ masks) leave the photometric and consistency terms.

The masks are read per frame, cropped and brought to the network size so that a network pixel
is moving wherever any recorded pixel under it is (checked against 2x2 blocks by hand), and
the trainer hands the objective ``keep`` = not moving for every frame of the snippet, which
the objective's own tests cover; without masks the option is refused naming the snippets.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from fdn.data.snippets import SnippetDataset, collate_snippets
from fdn.errors import UserError
from fdn.objective import objective
from fdn.training.train import Trainer
from test_data import H, W, _cfg, small_calibration, write_sequence  # noqa: F401 (a fixture)

# the top-left 128x64 recorded pixels at 64x32: every network pixel has a 2x2 footprint
NET = ["data.crop=[0,0,128,64]", "data.crop_reference=[]", "data.width=64", "data.height=32"]


def _masked_sequence(folder, calibration, n: int = 3):
    seq = write_sequence(folder, calibration, [20.0] * n)
    masks = []
    for f in range(n):
        m = np.zeros((H, W), np.uint8)
        m[21 + 4 * f : 40 + 4 * f, 11:30] = 255  # odd edges: half-covered network pixels count as moving
        cv2.imwrite(str(seq / "dynamic" / f"{f:06d}.png"), m)
        masks.append(m > 0)
    return seq, masks


def test_masks_are_read_at_the_network_size_erring_on_the_side_of_moving(tmp_path, small_calibration):
    seq, masks = _masked_sequence(tmp_path / "s", small_calibration)
    ds = SnippetDataset.from_config(_cfg([seq], *NET), augment=False, load_moving=True)
    sample = ds[0]
    assert sample["has_moving"] and sample["moving"].shape == (3, 1, 32, 64) and sample["moving"].dtype == torch.bool
    for f, m in enumerate(masks):
        blocks = m[:64, :128].reshape(32, 2, 64, 2).any(axis=(1, 3))  # any recorded pixel of the 2x2 footprint
        np.testing.assert_array_equal(sample["moving"][f, 0].numpy(), blocks, err_msg=f"frame {f}")
    assert "moving" not in SnippetDataset.from_config(_cfg([seq], *NET), augment=False)[0]  # default: not read


def test_a_sequence_without_masks_has_none(tmp_path, small_calibration):
    seq = write_sequence(tmp_path / "s", small_calibration, [20.0] * 3)
    (seq / "dynamic" / "000001.png").unlink()
    sample = SnippetDataset.from_config(_cfg([seq], *NET), augment=False, load_moving=True)[0]
    assert not sample["has_moving"] and not sample["moving"].any()


def test_the_trainer_keeps_only_the_static_pixels_of_every_frame(tmp_path, small_calibration, monkeypatch):
    seq, masks = _masked_sequence(tmp_path / "s", small_calibration)
    trainer = Trainer(_cfg([seq], *NET, "model.deformable=false", "loss.motion_mask=true"), tmp_path / "run")
    assert trainer.dataset.load_moving
    seen = {}
    real = objective.objective

    def spy(*args, **kwargs):
        seen["keep"] = kwargs.get("keep")
        return real(*args, **kwargs)

    monkeypatch.setattr(objective, "objective", spy)
    batch = collate_snippets([trainer.dataset[0]])
    total, _ = trainer.compute_losses(batch)
    assert torch.isfinite(total)
    assert sorted(seen["keep"]) == [0, 1, 2]
    for f in range(3):
        torch.testing.assert_close(seen["keep"][f], ~batch["moving"][:, f])
        assert 0 < int((~seen["keep"][f]).sum()) < seen["keep"][f].numel()
    plain = Trainer(_cfg([seq], *NET, "model.deformable=false"), tmp_path / "plain")
    assert not plain.dataset.load_moving
    plain.compute_losses(collate_snippets([plain.dataset[0]]))
    assert seen["keep"] is None  # off by default: the paper's objective


def test_masked_pixels_do_not_move_the_photometric_term(tmp_path, small_calibration):
    """With every centre pixel but a few masked, only the kept pixels' errors count: the term equals
    the objective called on the same maps with that keep mask, and differs from the unmasked one."""
    seq, _ = _masked_sequence(tmp_path / "s", small_calibration)
    trainer = Trainer(_cfg([seq], *NET, "model.deformable=false", "loss.motion_mask=true", "loss.num_scales=1",
                           "train.precision=float32"), tmp_path / "run")  # fmt: skip
    batch = collate_snippets([trainer.dataset[0]])
    torch.manual_seed(0)
    total, logs = trainer.compute_losses(batch)
    with torch.no_grad():
        d = trainer.distance_net(batch["images_aug"].reshape(3, 3, 32, 64))[0].reshape(1, 3, 1, 32, 64)
        poses, _ = trainer.predict_poses(batch["images_aug"], batch["dx"])
    maps = {0: {f: d[:, f] for f in range(3)}}
    keep = {f: ~batch["moving"][:, f] for f in range(3)}
    masked = objective.objective(batch["images"], maps, poses, batch["camera"], trainer.objective_options, keep=keep)
    unmasked = objective.objective(batch["images"], maps, poses, batch["camera"], trainer.objective_options)
    assert float(total.detach()) == pytest.approx(float(masked.total), rel=1e-5)
    assert float(masked.total) != pytest.approx(float(unmasked.total), rel=1e-4)


def test_the_option_without_masks_is_one_line_naming_the_snippets(tmp_path, small_calibration):
    seq = write_sequence(tmp_path / "s", small_calibration, [20.0] * 3)
    (seq / "dynamic" / "000002.png").unlink()
    trainer = Trainer(_cfg([seq], *NET, "model.deformable=false", "loss.motion_mask=true"), tmp_path / "run")
    with pytest.raises(UserError, match=r"loss.motion_mask needs the sequences' dynamic/ masks: .*s frames \[0, 1, 2\]"):
        trainer.compute_losses(collate_snippets([trainer.dataset[0]]))
