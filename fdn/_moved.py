"""The module paths fdn had before its subpackages (issue 18) that a user may have typed.

``python -m fdn.train`` (or ``fdn.evaluate``, ``fdn.predict``, ``fdn.export``,
``fdn.kitti_eigen``) still resolves: each of those files is a stub that calls
:func:`moved`. Run, it exits with one line naming the ``fdn`` command to use;
imported, any name it is asked for raises an ImportError naming the new home,
instead of Python's bare "cannot import name".
"""

from __future__ import annotations

import sys
from typing import Callable, NoReturn

__all__ = ["moved"]


def moved(old: str, new: str, command: str, run: bool) -> Callable[[str], NoReturn]:
    """The module ``__getattr__`` of the stub at ``old``; ``run`` (its ``__name__ == "__main__"``): exit 2.

    ``new`` is the module that holds the code now, ``command`` the ``fdn`` command that runs it.
    An ImportError rather than an AttributeError, because ``from old import name`` replaces an
    AttributeError's message with its own "cannot import name".
    """
    if run:
        usage = " ".join(command.split()[:2])  # "fdn eval --kitti-split SPLIT" -> "fdn eval"
        print(f"python -m {old} has moved: run `{command} ...` instead (`{usage} --help` lists the options)",
              file=sys.stderr)
        raise SystemExit(2)

    def __getattr__(name: str) -> NoReturn:
        if name.startswith("__"):  # probes such as __path__ or __wrapped__ expect an AttributeError
            raise AttributeError(name)
        raise ImportError(f"{old} has moved to {new} (its command: `{command}`); import {name} from there",
                          name=old)

    return __getattr__
