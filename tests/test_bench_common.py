"""benchmarks.common: records are scrubbed of machine paths and never come from a dirty tree;
and the benchmarks' place (benchmarks/__init__.py): packaged, above fdn, synth and fdn_cli."""

from __future__ import annotations

import ast
import json
import tomllib

from benchmarks import common


def test_scrub_paths_makes_repository_paths_relative_and_drops_others():
    inside = str(common.ROOT / "benchmarks" / "work" / "runs" / "absrel" / "eval")
    payload = {"a": inside, "b": ["/somewhere/else/front.json", 3, "relative/x"], "c": {"d": "/tmp"}}
    assert common.scrub_paths(payload) == {
        "a": "benchmarks/work/runs/absrel/eval",
        "b": ["front.json", 3, "relative/x"],
        "c": {"d": "tmp"},
    }


def test_dirty_record_is_diverted_and_clean_one_written(tmp_path, monkeypatch):
    monkeypatch.setattr(common, "RESULTS", tmp_path)
    written = common.write_json(tmp_path / "x.json", {"commit": "0" * 40 + "+dirty", "p": str(common.ROOT)})
    assert written == tmp_path / "x.dirty.json" and not (tmp_path / "x.json").exists()
    assert json.loads(written.read_text())["p"] == "."
    written = common.write_json(tmp_path / "x.json", {"commit": "0" * 40})
    assert written == tmp_path / "x.json" and json.loads(written.read_text())["commit"] == "0" * 40
    # trained at a clean commit, measured again in a dirty tree (--rescore): diverted all the same
    written = common.write_json(tmp_path / "y.json", {"commit": "0" * 40}, made_at="1" * 40 + "+dirty")
    assert written == tmp_path / "y.dirty.json" and not (tmp_path / "y.json").exists()
    assert common.write_json(tmp_path / "y.json", {"commit": "0" * 40}, made_at="1" * 40) == tmp_path / "y.json"


def test_scrub_paths_keeps_a_folder_linked_into_the_tree_relative(tmp_path, monkeypatch):
    root, elsewhere = tmp_path / "root", tmp_path / "elsewhere"
    root.mkdir(), elsewhere.mkdir()
    (root / "work").symlink_to(elsewhere, target_is_directory=True)
    monkeypatch.setattr(common, "ROOT", root.resolve())
    assert common.scrub_paths(str(root.resolve() / "work" / "runs" / "last.pt")) == "work/runs/last.pt"
    assert common.scrub_paths(str(elsewhere / "x.pt")) == "x.pt"  # outside the tree: the name only


def test_time_alternating_calls_in_rounds_after_warmup():
    calls: list[str] = []
    out = common.time_alternating({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, repeats=3, warmup=1)
    assert calls == ["a", "b"] + ["a", "b"] * 3  # warm-ups, then rounds a, b, a, b, ...
    for name in ("a", "b"):
        rec = out[name]
        assert rec["repeats"] == 3 and len(rec["times"]) == 3
        assert rec["min_s"] <= rec["median_s"] and rec["median_cpu_s"] >= 0


def test_benchmarks_are_packaged_without_their_records():
    from setuptools import find_packages

    find = tomllib.loads((common.ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    packages = find_packages(str(common.ROOT), include=find["include"])
    assert "benchmarks" in packages and {"fdn", "fdn_cli", "synth"} <= set(packages)
    assert not [p for p in packages if p.startswith("benchmarks.")]  # results/ and work/ stay in the checkout


def test_nothing_in_fdn_synth_or_the_cli_imports_the_benchmarks():
    offenders = []
    for path in sorted(p for package in ("fdn", "synth", "fdn_cli") for p in (common.ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            offenders += [f"{path.relative_to(common.ROOT)}: {n}" for n in names if n.split(".")[0] == "benchmarks"]
    assert offenders == []


def test_cpu_isa_names_the_instruction_sets_that_decide_speed_and_precision():
    """Two CPUs that both call themselves "AMD EPYC" are told apart by their flags; the model name line
    and a second processor's flags are not read."""
    zen5 = ("model name\t: AMD EPYC\nflags\t\t: fpu sse2 avx fma avx2 avx512f avx512bw avx512_bf16 avx512_vnni\n"
            "flags\t\t: amx_tile\n")
    assert common.cpu_isa(zen5) == ["avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni"]
    assert common.cpu_isa("model name\t: AMD EPYC\nflags\t\t: fpu fma avx2\n") == ["avx2", "fma"]
    assert common.cpu_isa("flags : avx2 amx_bf16 amx_tile avx512f") == ["avx2", "avx512f", "amx_tile", "amx_bf16"]
    assert common.cpu_isa("model name : avx2 in the name\n") == []


def test_machine_records_the_instruction_set_and_the_auto_precision():
    import torch

    from fdn.nn.precision import cpu_has_bf16

    info = common.machine()
    assert set(info["cpu_isa"]) <= set(common.ISA_FLAGS)
    assert info["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert info["auto_precision_cpu"] == ("bfloat16" if cpu_has_bf16() else "float32")
    assert ("avx512_bf16" in info["cpu_isa"] or "amx_bf16" in info["cpu_isa"]) == cpu_has_bf16()
