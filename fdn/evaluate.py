"""Moved (issue 18): the evaluation lives in fdn.evaluation.evaluate, the command is ``fdn eval``."""

from fdn._moved import moved

__getattr__ = moved("fdn.evaluate", "fdn.evaluation.evaluate", "fdn eval", run=__name__ == "__main__")
