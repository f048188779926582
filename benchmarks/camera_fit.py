"""The conversion fit between camera models: a Kannala-Brandt fit of the WoodScape front camera, with its residual.

    python -m benchmarks.camera_fit     # at a clean commit: benchmarks/results/camera_fit.json

fdn.geometry.central.fit_kannala_brandt fits OpenCV's fisheye model (4 coefficients) to
WoodScape's 4th-order polynomial over the angles the image shows; the record holds the
fitted calibration (WoodScape-layout JSON, loadable by fdn.sources.calibration.load_camera)
and the residuals over every pixel: the largest radius error, the largest and median angle
between the rays of the two models, the largest reprojection error.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from benchmarks.common import RESULTS, commit, machine, write_json
from fdn.geometry.camera import FisheyeCamera
from fdn.geometry.central import fit_kannala_brandt
from fdn.paths import default_calibration


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.camera_fit", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    front = FisheyeCamera.from_woodscape(default_calibration())
    kb, residuals = fit_kannala_brandt(front)
    payload = {"commit": commit(), "machine": machine(),
               "results": {"source": "fdn/resources/front.json (WoodScape front camera, radial_poly)",
                           "theta_fitted_deg": [0.0, math.degrees(front.theta_image)],
                           "kannala_brandt": kb.to_woodscape(), "residuals": residuals}}  # fmt: skip
    out = write_json(Path(args.out) if args.out else RESULTS / "camera_fit.json", payload)
    print(f"Kannala-Brandt fit of the front camera: {residuals}\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
