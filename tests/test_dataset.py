"""Sharded dataset rendering and ``fdn synth verify``.

The reference for a sharded render is an unsharded render of the same config in
another process: every file must have the same bytes (meta.json up to its
creation time, which differs between any two renders).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fdn.errors import UserError
from synth.dataset import dataset_sequences, load_config, parse_shard, render_dataset_shard, resolve_shard, verify_dataset

ROOT = Path(__file__).resolve().parents[1]

TINY = """frames = 2
size = "48x36"
shading = "albedo"
[splits.train]
city = [1]
residential = [2]
[splits.test]
suburban = [3]
"""


@pytest.mark.parametrize("text, want", [("0/1", (0, 1)), ("2/4", (2, 4)), (" 3/4 ", (3, 4))])
def test_parse_shard(text, want):
    assert parse_shard(text) == want


@pytest.mark.parametrize("text", ["4/4", "-1/4", "0/0", "1", "a/2", "1/2/3", ""])
def test_parse_shard_errors(text):
    with pytest.raises(UserError, match=r"--shard"):
        parse_shard(text)


def test_resolve_shard_sources():
    assert resolve_shard(None, {}) is None
    assert resolve_shard("1/3", {"FDN_SHARD": "0/2"}) == ((1, 3), "--shard")  # the option wins
    assert resolve_shard("0/1", {"FDN_SHARD": "1/2"}) == ((0, 1), "--shard")  # 0/1: everything
    assert resolve_shard(None, {"FDN_SHARD": "1/2", "SLURM_ARRAY_TASK_ID": "0"}) == ((1, 2), "FDN_SHARD")
    # sbatch --array=1-4: ids 1..4, index = id - min
    slurm = {"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_MIN": "1", "SLURM_ARRAY_TASK_COUNT": "4"}
    assert resolve_shard(None, slurm) == ((2, 4), "SLURM_ARRAY_TASK_ID")
    # --array=0-6:2 -> ids 0, 2, 4, 6
    slurm = {"SLURM_ARRAY_TASK_ID": "4", "SLURM_ARRAY_TASK_MIN": "0", "SLURM_ARRAY_TASK_STEP": "2",
             "SLURM_ARRAY_TASK_COUNT": "4"}  # fmt: skip
    assert resolve_shard(None, slurm) == ((2, 4), "SLURM_ARRAY_TASK_ID")
    with pytest.raises(UserError, match="FDN_SHARD"):
        resolve_shard(None, {"FDN_SHARD": "2/2"})
    with pytest.raises(UserError, match="Slurm"):
        resolve_shard(None, {"SLURM_ARRAY_TASK_ID": "5", "SLURM_ARRAY_TASK_COUNT": "4"})


def test_shards_partition_the_config(tmp_path):
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text('frames = 1\n[splits.train]\ncity = [1, 2, 3]\nresidential = [4]\n'
                        '[splits.val]\nsuburban = [5, 6]\n[splits.test]\ncity = [7]\n')  # fmt: skip
    cfg = load_config(cfg_path)
    # independent reference: the (split, preset, seed) triples written in the file
    want = {("train", "city", 1), ("train", "city", 2), ("train", "city", 3), ("train", "residential", 4),
            ("val", "suburban", 5), ("val", "suburban", 6), ("test", "city", 7)}  # fmt: skip
    seqs = dataset_sequences(cfg)
    assert {(s["split"], s["preset"], s["seed"]) for s in seqs} == want and len(seqs) == len(want)
    assert dataset_sequences(load_config(cfg_path)) == seqs  # deterministic
    for count in range(1, 9):
        parts = [[s["dir"] for k, s in enumerate(seqs) if k % count == i] for i in range(count)]
        flat = [d for part in parts for d in part]
        assert sorted(flat) == sorted(s["dir"] for s in seqs) and len(set(flat)) == len(flat)
        assert max(map(len, parts)) - min(map(len, parts)) <= 1  # balanced


def _files(root: Path) -> dict[str, bytes]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p.name == "meta.json":  # the creation time differs between any two renders
                meta = json.loads(data)
                meta.pop("created_unix")
                data = json.dumps(meta, sort_keys=True).encode()
            out[str(p.relative_to(root))] = data
    return out


@pytest.mark.slow
def test_sharded_render_is_byte_identical(tmp_path, monkeypatch, capsys):
    from fdn_cli.synth import main as synth_main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    whole, sharded = tmp_path / "whole", tmp_path / "sharded"
    # reference: one unsharded render in another process
    env = {k: v for k, v in os.environ.items() if k != "FDN_SHARD" and not k.startswith("SLURM_ARRAY")}
    subprocess.run([sys.executable, "-m", "fdn_cli", "synth", "dataset", "--config", str(cfg), "--out", str(whole),
                    "--no-progress"], check=True, cwd=ROOT, env=env, capture_output=True)  # fmt: skip

    # the last shard first, from the environment: no manifest yet, verify names shard 0's sequences
    monkeypatch.setenv("FDN_SHARD", "1/2")
    assert synth_main(["dataset", "--config", str(cfg), "--out", str(sharded), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "shard 1/2 (from FDN_SHARD): 1 sequences: train/residential_0002" in out
    assert not (sharded / "manifest.json").exists()
    assert sorted(p.name for p in (sharded / "train").iterdir()) == ["residential_0002"]
    assert synth_main(["verify", str(sharded), "--config", str(cfg)]) == 1
    out = capsys.readouterr().out
    assert "train/city_0001: missing" in out and "test/suburban_0003: missing" in out
    assert "manifest.json: missing" in out and "residential" not in out
    monkeypatch.delenv("FDN_SHARD")
    # shard 0 completes the dataset and writes the manifest
    result = render_dataset_shard(cfg, sharded, progress=False, shard=parse_shard("0/2"))
    assert result.rendered == ["train/city_0001", "test/suburban_0003"] and result.manifest_written

    a, b = _files(whole), _files(sharded)
    assert sorted(a) == sorted(b)
    assert len([k for k in a if k.endswith(".png") and "/rgb/" in k]) == 3 * 2
    differ = [k for k in a if a[k] != b[k]]
    assert not differ, f"files differ between the sharded and the unsharded render: {differ}"
    manifest = json.loads((sharded / "manifest.json").read_text())
    assert [s["dir"] for s in manifest["sequences"]] == ["train/city_0001", "train/residential_0002",
                                                          "test/suburban_0003"]  # fmt: skip
    assert synth_main(["verify", str(sharded)]) == 0
    assert "3 sequences, 6 frames: complete" in capsys.readouterr().out

    # damage: a missing file and a truncated one are both found, by frame
    (sharded / "train/city_0001/distance/000001.npy").unlink()
    rgb = sharded / "test/suburban_0003/rgb/000000.png"
    rgb.write_bytes(rgb.read_bytes()[:-10])
    report = verify_dataset(sharded)
    assert report.missing_frames == 2 and len(report.problems) == 2
    assert any("train/city_0001: 1 of 2 frames" in p and p.endswith(": 1") for p in report.problems)
    assert any("test/suburban_0003: 1 of 2 frames" in p and p.endswith(": 0") for p in report.problems)
    assert synth_main(["verify", str(sharded)]) == 1
    capsys.readouterr()
    # re-running the shards repairs exactly those frames; the result is again identical
    for i in (0, 1):
        render_dataset_shard(cfg, sharded, progress=False, shard=(i, 2))
    assert verify_dataset(sharded).complete
    assert _files(sharded) == a


def test_verify_errors(tmp_path, capsys):
    from fdn_cli.synth import main as synth_main

    assert synth_main(["verify", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert synth_main(["verify", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "manifest.json" in err and "--config" in err and err.count("\n") == 1
    assert synth_main(["dataset", "--config", "x.toml", "--out", str(tmp_path / "o"), "--shard", "3/2"]) == 2
    assert "--shard" in capsys.readouterr().err
    # the WoodScape release layout is not sharded: refused rather than rendered N times
    assert synth_main(["dataset", "--config", "x.toml", "--out", str(tmp_path / "o"), "--layout",
                       "woodscape-release", "--shard", "0/2"]) == 2  # fmt: skip
    assert "sharding renders --layout sequences only" in capsys.readouterr().err
