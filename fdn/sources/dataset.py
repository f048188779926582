"""Reader of a dataset folder: sequence folders listed by split in ``manifest.json`` (``fdn synth dataset``).

Layout::

    manifest.json      {"splits": {"train": ["train/city_0001_FV", ...], "val": [...], ...}, ...}
    train/city_0001_FV/  one sequence folder per entry: a path relative to the dataset folder

Errors name the manifest and the field (``splits`` / ``splits.<split>[k]``). An entry must
be a relative path that stays inside the dataset folder (no absolute path, no ``..``
component: a manifest that reaches outside its folder reads a different dataset when the
folder is copied, and a symbolic link inside the folder is the way to share sequences),
and, after ``os.path.normpath`` (``train/a``, ``./train/a/``, ``train//a`` are one folder),
appears once: twice in one split it is counted twice, in two splits (train and test) it
is a test-set leak. :meth:`DatasetFolder.problems` lists every such problem (``fdn
doctor``); :meth:`DatasetFolder.splits`, which every reader goes through, raises the first.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from fdn.sources.base import FormatError, MissingDataError, read_json, require_folder

__all__ = ["MANIFEST", "DatasetFolder", "Member", "is_dataset_folder"]

MANIFEST = "manifest.json"


def is_dataset_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a manifest.json."""
    return (Path(path) / MANIFEST).is_file()


@dataclass(frozen=True)
class Member:
    """One sequence folder of a dataset: ``label`` ("train/city_0001_FV"), ``path``, and
    ``where`` (the entry that lists it: "<dataset>/manifest.json: field 'splits.train[0]'")."""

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

    def _read(self) -> tuple[dict[str, list], list[tuple[str, str]]]:
        """(the manifest's splits as written, [(field, problem)] of their entries in manifest order);
        ``field`` is "splits.<split>" or "splits.<split>[k]"."""
        data = read_json(self.manifest)
        splits = data.get("splits") if isinstance(data, dict) else None
        if not isinstance(splits, dict):
            raise FormatError(f"{self.manifest}: field 'splits' missing or not an object")
        problems: list[tuple[str, str]] = []
        seen: dict[str, str] = {}  # normalised entry -> the field that listed it first
        for name, folders in splits.items():
            if not isinstance(folders, list):
                problems.append((f"splits.{name}", f"{self.manifest}: field 'splits.{name}' must be a list of folder "
                                 f"names, got {type(folders).__name__} {folders!r}"))  # fmt: skip
                continue
            for k, folder in enumerate(folders):
                key = f"splits.{name}[{k}]"
                field = f"{self.manifest}: field '{key}'"
                # "" would resolve to the dataset folder itself, read as if it were a sequence
                if not isinstance(folder, str) or not folder:
                    problems.append((key, f"{field} must be a folder name (a non-empty string), got {folder!r}"))
                    continue
                if os.path.isabs(folder):
                    problems.append((key, f"{field} is an absolute path ({folder!r}); entries are folders relative "
                                     f"to the dataset folder {self.path} (link a sequence in with a symbolic link)"))  # fmt: skip
                    continue
                norm = os.path.normpath(folder)
                if ".." in Path(folder).parts or norm == ".":
                    problems.append((key, f"{field} ({folder!r}) leaves the dataset folder or names it itself; "
                                     "entries are sequence folders inside it, without '..' components"))  # fmt: skip
                    continue
                if norm in seen:
                    first = seen[norm]
                    if first.startswith(f"splits.{name}["):
                        problems.append((key, f"{field} ({folder!r}) is listed twice: '{first}' is the same folder "
                                         f"{norm!r} (its snippets would count twice)"))  # fmt: skip
                    else:
                        problems.append((key, f"{field} ({folder!r}) is also in '{first}' (the same folder {norm!r}): "
                                         "a sequence in two splits, a test-set leak"))  # fmt: skip
                    continue
                seen[norm] = key
        return splits, problems

    def problems(self) -> list[str]:
        """Every problem of the manifest's entries, one line each naming manifest.json and the entry
        (what ``fdn doctor`` reports); FormatError when the manifest is unreadable or has no 'splits'."""
        return [message for _, message in self._read()[1]]

    def splits(self) -> dict[str, list[str]]:
        """{split: [folder as written in the manifest, ...]}; FormatError naming the first bad entry
        (every reader goes through here: train, eval, score, the doctor)."""
        splits, problems = self._read()
        if problems:
            raise FormatError(problems[0][1])
        return splits

    def _resolve(self, folder: str) -> Path:
        return self.path / os.path.normpath(folder)

    def sequences(self, split: str) -> list[Path]:
        """The folders of ``split``, resolved against the dataset; FormatError when there is no such split."""
        splits = self.splits()
        if split not in splits:
            raise FormatError(f"{self.manifest}: no split '{split}' in 'splits' (have {sorted(splits)})")
        return [self._resolve(f) for f in splits[split]]

    def members(self, skip_bad: bool = False) -> list[Member]:
        """Every folder of every split, in manifest order. ``skip_bad``: leave out the entries
        :meth:`problems` names (the doctor, which reported them, checks the others) instead of raising."""
        if skip_bad:
            splits, problems = self._read()
        else:
            splits, problems = self.splits(), []
        bad = {key for key, _ in problems}
        return [Member(f"{split}/{Path(f).name}", self._resolve(f), f"{self.manifest}: field 'splits.{split}[{k}]'")
                for split, folders in splits.items() if f"splits.{split}" not in bad
                for k, f in enumerate(folders) if f"splits.{split}[{k}]" not in bad]  # fmt: skip

    def validate(self) -> None:
        """The manifest's entries (:meth:`problems`) and every folder they name is a folder
        (MissingDataError / FormatError naming the entry)."""
        for m in self.members():
            require_folder(m.path, "sequence folder", m.where)

    def __len__(self) -> int:
        return len(self.members())

    def __repr__(self) -> str:
        return f"DatasetFolder({str(self.path)!r})"
