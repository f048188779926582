"""Reader of a dataset folder: sequence folders listed by split in ``manifest.json`` (``fdn synth dataset``).

Layout::

    manifest.json      {"splits": {"train": ["train/city_0001_FV", ...], "val": [...], ...}, ...}
    train/city_0001_FV/  one sequence folder per entry (a path relative to the dataset, or absolute)

Errors name the manifest and the field (``splits`` / ``splits.<split>``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from fdn.sources.base import FormatError, MissingDataError, read_json

__all__ = ["MANIFEST", "DatasetFolder", "Member", "is_dataset_folder"]

MANIFEST = "manifest.json"


def is_dataset_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a manifest.json."""
    return (Path(path) / MANIFEST).is_file()


@dataclass(frozen=True)
class Member:
    """One sequence folder of a dataset: ``label`` ("train/city_0001_FV"), ``path``, and
    ``where`` (the field that lists it: "<dataset>/manifest.json: field 'splits.train'")."""

    label: str
    path: Path
    where: str


class DatasetFolder:
    """A dataset folder (see the module docstring); ``splits()`` reads the manifest."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.manifest = self.path / MANIFEST
        if not self.manifest.is_file():
            raise MissingDataError(f"{self.manifest}: no manifest.json")

    def splits(self) -> dict[str, list[str]]:
        """{split: [folder as written in the manifest, ...]}; FormatError naming the field."""
        data = read_json(self.manifest)
        splits = data.get("splits") if isinstance(data, dict) else None
        if not isinstance(splits, dict):
            raise FormatError(f"{self.manifest}: field 'splits' missing or not an object")
        for name, folders in splits.items():
            if not isinstance(folders, list):
                raise FormatError(f"{self.manifest}: field 'splits.{name}' must be a list of folder names, "
                                  f"got {type(folders).__name__}")  # fmt: skip
            for k, folder in enumerate(folders):
                # "" would resolve to the dataset folder itself, read as if it were a sequence
                if not isinstance(folder, str) or not folder:
                    raise FormatError(f"{self.manifest}: field 'splits.{name}[{k}]' must be a folder name "
                                      f"(a non-empty string), got {folder!r}")  # fmt: skip
        return splits

    def _resolve(self, folder: str) -> Path:
        return Path(folder) if os.path.isabs(folder) else self.path / folder

    def sequences(self, split: str) -> list[Path]:
        """The folders of ``split``, resolved against the dataset; FormatError when there is no such split."""
        splits = self.splits()
        if split not in splits:
            raise FormatError(f"{self.manifest}: no split '{split}' in 'splits' (have {sorted(splits)})")
        return [self._resolve(f) for f in splits[split]]

    def members(self) -> list[Member]:
        """Every folder of every split, in manifest order."""
        return [Member(f"{split}/{Path(f).name}", self._resolve(f), f"{self.manifest}: field 'splits.{split}'")
                for split, folders in self.splits().items() for f in folders]  # fmt: skip

    def validate(self) -> None:
        """The manifest reads and every folder it lists exists (MissingDataError naming the field)."""
        for m in self.members():
            if not m.path.is_dir():
                raise MissingDataError(f"{m.where}: sequence folder {m.path} missing")

    def __len__(self) -> int:
        return len(self.members())

    def __repr__(self) -> str:
        return f"DatasetFolder({str(self.path)!r})"
