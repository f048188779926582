"""Moved (issue 18): inference lives in fdn.inference, the command is ``fdn predict``."""

from fdn._moved import moved

__getattr__ = moved("fdn.predict", "fdn.inference", "fdn predict", run=__name__ == "__main__")
