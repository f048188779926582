"""Publishing the shipped weights: fdn.checkpoint.publish_distance_net and the ``fdn publish`` command.

A published model is a run's DistanceNet, weights only, in float16, with the provenance of
the benchmark record it comes from; ``--checkpoint published`` reads it.
"""

from __future__ import annotations

import copy
import json

import torch

import fdn_cli
from fdn.checkpoint import (PUBLISHED, build_networks, load_checkpoint, load_distance_net, publish_distance_net,
                            resolve_checkpoint, save_model_checkpoint)  # fmt: skip
from fdn.config import load_config
from fdn_cli import publish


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



def _record(path, steps: int = 7) -> dict:
    record = {"commit": "c0ffee", "dataset": 'name = "absrel"\n', "preset": "cpu",
              "runs": {"self": {"steps": steps, "train_seconds": 12.5}, "gt_pose": {"steps": 99, "train_seconds": 1.0}}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record))
    return record


def test_fdn_publish_writes_the_shipped_model_from_a_run_with_the_records_provenance(tmp_path, monkeypatch, capsys):
    """From the root of a checkout, no options: the default record, the default target (the shipped file)."""
    _, net = _tiny_checkpoint(tmp_path / "run.pt")
    _record(tmp_path / "benchmarks" / "results" / "absrel.json")
    target = tmp_path / "shipped.pt"
    monkeypatch.setattr(publish, "PUBLISHED", target)  # the shipped file stays as committed
    monkeypatch.chdir(tmp_path)
    assert fdn_cli.main(["publish", "run.pt"]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {target} (")
    state = load_checkpoint(target)
    assert state["published"] == {"benchmark": "benchmarks/results/absrel.json", "commit": "c0ffee", "steps": 7,
                                  "train_seconds": 12.5, "dataset": 'name = "absrel"\n'}  # the "self" run's
    expected = net.state_dict()
    assert state["distance_net"].keys() == expected.keys()
    for key, value in expected.items():
        assert torch.equal(state["distance_net"][key], value.half() if value.is_floating_point() else value)
    # the provenance the shipped weights carry has the same fields, the record named the same way
    shipped = load_checkpoint(PUBLISHED)["published"]
    assert shipped.keys() == state["published"].keys() and shipped["benchmark"] == state["published"]["benchmark"]


def test_fdn_publish_with_record_and_out(tmp_path):
    _tiny_checkpoint(tmp_path / "run.pt")
    _record(tmp_path / "elsewhere" / "rec.json", steps=11)
    out = tmp_path / "pub.pt"
    assert fdn_cli.main(["publish", str(tmp_path / "run.pt"), "--record", str(tmp_path / "elsewhere" / "rec.json"),
                         "--out", str(out)]) == 0  # fmt: skip
    provenance = load_checkpoint(out)["published"]
    assert provenance["steps"] == 11 and provenance["benchmark"] == (tmp_path / "elsewhere" / "rec.json").as_posix()


def test_fdn_publish_refuses_a_missing_or_foreign_record_before_writing(tmp_path, capsys):
    _tiny_checkpoint(tmp_path / "run.pt")
    out = tmp_path / "pub.pt"
    (tmp_path / "other.json").write_text(json.dumps({"commit": "x", "results": {}}))
    (tmp_path / "broken.json").write_text("{")
    for record, says in (("nosuch.json", "no such file"), ("other.json", "not an Abs Rel benchmark record"),
                         ("broken.json", "cannot be read as JSON")):  # fmt: skip
        argv = ["publish", str(tmp_path / "run.pt"), "--record", str(tmp_path / record), "--out", str(out)]
        assert fdn_cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"fdn publish: error: --record {tmp_path / record}: ") and says in err
        assert err.count("\n") == 1 and not out.exists()
    _record(tmp_path / "rec.json")
    assert fdn_cli.main(["publish", str(tmp_path / "nosuch.pt"), "--record", str(tmp_path / "rec.json"),
                         "--out", str(out)]) == 2  # fmt: skip
    assert "nosuch.pt does not exist" in capsys.readouterr().err and not out.exists()
