"""A dataset rendered through another camera model trains and evaluates end to end through the CLI.

Kannala-Brandt (the fit of the WoodScape front camera) and the double sphere (on the
front camera's image and extrinsic): ``fdn synth dataset`` renders through the model and
writes its calibration (WoodScape layout, ``intrinsic.model``), ``fdn doctor`` reads it,
``fdn train`` warps through it, ``fdn eval`` scores against the exact distance with the
incidence-angle bands. The learning itself is the learning gate's business; here every
stage must run through the model and produce finite, complete outputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fdn.geometry.camera import FisheyeCamera
from fdn.geometry.central import DoubleSphereCamera, fit_kannala_brandt, on_image_of
from fdn.sources.base import load_calibration
from fdn_cli import main as fdn


def _calibration(model: str, front: FisheyeCamera):
    if model == "kannala_brandt":
        return fit_kannala_brandt(front)[0]
    return on_image_of(DoubleSphereCamera, (-0.1, 0.55), front, 100.0, name="FV double sphere")


@pytest.mark.slow
@pytest.mark.parametrize("model", ["kannala_brandt", "double_sphere"])
def test_render_train_and_evaluate_through_the_model(model, front_json_path, tmp_path):
    camera = _calibration(model, FisheyeCamera.from_woodscape(front_json_path))
    (tmp_path / "calib.json").write_text(json.dumps(camera.to_woodscape()))
    (tmp_path / "data.toml").write_text(f'name = "{model}"\nframes = 4\nsize = "128x96"\nfps = 15\nshading = "albedo"\n'
                                        'calib = "calib.json"\n[splits.train]\ncity = [5]\n[splits.test]\nsuburban = [6]\n')  # fmt: skip
    data = tmp_path / "data"
    assert fdn(["synth", "dataset", "--config", str(tmp_path / "data.toml"), "--out", str(data), "--no-progress"]) == 0
    rendered = load_calibration(data / "test" / "suburban_0006" / "calibration.json")
    assert type(rendered) is type(camera) and rendered == camera.resized(128, 96)
    assert fdn(["doctor", str(data)]) == 0
    run = tmp_path / "run"
    assert fdn(["train", "--config", "smoke", f"data.dataset={data}", "model.deformable=false", "train.max_steps=2",
                "data.static_speed_kmh=0.5", "--out", str(run)]) == 0  # fmt: skip
    assert fdn(["eval", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--data", str(data), "--out",
                str(tmp_path / "eval"), "--pictures", "1"]) == 0  # fmt: skip
    result = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert result["frames"] == 4 and all(np.isfinite(v) for v in result["metrics"]["40"].values() if v is not None)
    theta_pixels = [b["pixels"] for b in result["bands"]["by_theta"]]
    assert sum(theta_pixels) == sum(b["pixels"] for b in result["bands"]["by_distance"]) and theta_pixels[2] > 0
    assert len(list((tmp_path / "eval" / "pictures").glob("*.png"))) == 1
