"""Moved (issue 18): the ONNX export lives in fdn.onnx_export, the command is ``fdn export``."""

from fdn._moved import moved

__getattr__ = moved("fdn.export", "fdn.onnx_export", "fdn export", run=__name__ == "__main__")
