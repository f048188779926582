"""Frozen, versioned test suites: fixed rendered scenes with exact distance, so that any model can be scored.

``fdn synth suite --version 1 --out DIR`` renders suite v1 (synth/suites/v1.toml: the
scenes, seeds, size, frames and shading) as a dataset in the WoodScape schema and
writes ``DIR/suite.json``: the version, the scored region (``crop``, the network-size
crop of the paper at 1280x966), the SHA-256 of the definition, and the SHA-256 of every
ground-truth file. ``fdn score`` (fdn.evaluation.score) checks those hashes, so two
people's numbers are comparable only when they scored the same ground truth: a render on
another machine or Mitsuba version whose distance differs is refused in one line.

A suite's definition never changes: :data:`SUITES` pins each definition file's SHA-256
(tests/test_score.py fails when a file is edited); a new suite is a new version.
The render is resumable and shardable as any dataset (synth.dataset).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fdn.atomic import file_sha256
from fdn.errors import UserError
from fdn.evaluation.score import SUITE_FILE
from synth.dataset import load_config, render_dataset_shard
from synth.io import write_json

__all__ = ["SUITES", "SUITE_FILE", "SUITES_DIR", "Suite", "ground_truth_hashes", "render_suite", "suite"]

SUITES_DIR = Path(__file__).resolve().parent / "suites"


@dataclass(frozen=True)
class Suite:
    """One frozen suite: its version, definition (a dataset TOML), pinned hash and scored crop [x0, y0, w, h]."""

    version: int
    definition: Path
    definition_sha256: str
    crop: tuple[int, int, int, int]
    description: str


SUITES: dict[int, Suite] = {
    1: Suite(
        version=1,
        definition=SUITES_DIR / "v1.toml",
        definition_sha256="4f370ba27578b47478ddbfd1a2c3602d5a4e6ec81f507c87017d7cb9427a1ca3",
        crop=(128, 64, 1024, 512),  # the paper's 1024x512 network-size crop of the 1280x966 front camera
        description="3 presets x 2 test scenes x 6 frames at 1280x966 (front camera), 3 fit scenes",
    ),
}


def suite(version: int) -> Suite:
    """The suite of ``version``; UserError listing the versions; a definition that was edited is refused."""
    if version not in SUITES:
        raise UserError(f"--version {version}: no such suite (versions: {', '.join(str(v) for v in SUITES)})")
    s = SUITES[version]
    got = file_sha256(s.definition)
    if got != s.definition_sha256:
        raise UserError(f"{s.definition}: the definition of suite v{version} was edited (SHA-256 {got[:12]}..., pinned "
                        f"{s.definition_sha256[:12]}...); a suite never changes: define a new version instead")
    return s


def ground_truth_hashes(root: str | os.PathLike) -> dict[str, str]:
    """{relative path: SHA-256} of every ground-truth file (``*/*/distance/*.npy``) of a rendered dataset."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): file_sha256(p) for p in sorted(root.glob("*/*/distance/*.npy"))}


def render_suite(s: Suite | int, out_dir: str | os.PathLike, progress: bool = True,
                 shard: tuple[int, int] | None = None) -> dict[str, Any] | None:  # fmt: skip
    """Render (resumably, this shard of) suite ``s`` into ``out_dir``; once complete, write suite.json and return it."""
    s = suite(s) if isinstance(s, int) else s
    out = Path(out_dir)
    result = render_dataset_shard(s.definition, out, progress=progress, shard=shard)
    if not result.manifest_written:
        return None
    cfg = load_config(s.definition)
    record = {
        "version": s.version,
        "name": cfg["name"],
        "description": s.description,
        "definition_sha256": s.definition_sha256,
        "size": list(cfg["size"]),
        "crop": list(s.crop),
        "splits": result.manifest["splits"],
        "ground_truth": ground_truth_hashes(out),
    }
    write_json(out / SUITE_FILE, record)
    return record
