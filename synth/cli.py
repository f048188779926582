"""Moved (issue 18): the command line of synth lives in fdn_cli.synth, the command is ``fdn synth``."""

from fdn._moved import moved

__getattr__ = moved("synth.cli", "fdn_cli.synth", "fdn synth", run=__name__ == "__main__")
