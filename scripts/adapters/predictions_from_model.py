"""Write the prediction folder `fdn score` reads, from any depth or distance model.

    python scripts/adapters/predictions_from_model.py --suite data/suite_v1 --out preds/ \
        --model mypackage.mymodule:predict [--kind depth]

``--model MODULE:FUNCTION`` names your function ``predict(rgb uint8 [H, W, 3]) -> float
[h, w]`` metres (distance, or z-depth with ``--kind depth``; any size of the frame's
aspect ratio). Every test frame of the suite is read from ``<sequence>/rgb/`` and its
prediction written as ``<out>/<sequence>/<frame>.npy``, the names `fdn score` looks for.
Then::

    fdn score --data data/suite_v1 --predictions preds/ [--kind depth] --out score/

``--model constant:7.5`` (a number) writes a constant map: a smoke test of the loop.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

import cv2
import numpy as np


def _model(spec: str):
    module, _, name = spec.partition(":")
    if module == "constant":
        value = float(name)
        return lambda rgb: np.full(rgb.shape[:2], value, np.float32)
    return getattr(importlib.import_module(module), name)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", required=True, help="a rendered suite (or any dataset with manifest.json)")
    parser.add_argument("--out", required=True, help="the prediction folder to write")
    parser.add_argument("--model", required=True, help="MODULE:FUNCTION, predict(rgb) -> [h, w] metres")
    parser.add_argument("--split", default="test")
    args = parser.parse_args(argv)
    root = Path(args.suite)
    predict = _model(args.model)
    sequences = json.loads((root / "manifest.json").read_text())["splits"][args.split]
    count = 0
    for seq in sequences:
        out = Path(args.out) / Path(seq).name
        out.mkdir(parents=True, exist_ok=True)
        for image in sorted((root / seq / "rgb").glob("*.png")):
            rgb = np.ascontiguousarray(cv2.imread(str(image), cv2.IMREAD_COLOR)[:, :, ::-1])
            np.save(out / f"{image.stem}.npy", np.asarray(predict(rgb), dtype=np.float32))
            count += 1
    print(f"{count} predictions in {args.out}; now: fdn score --data {root} --predictions {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
