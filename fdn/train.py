"""Moved (issue 18): the trainer lives in fdn.training.train, the command is ``fdn train``."""

from fdn._moved import moved

__getattr__ = moved("fdn.train", "fdn.training.train", "fdn train", run=__name__ == "__main__")
