"""``fdn doctor DATA``: the command line of fdn.sources.doctor (the preflight of a data folder)."""

from __future__ import annotations

import argparse
from typing import Sequence

from fdn.sources import doctor
from fdn.sources.doctor import diagnose, format_report
from fdn.sources.vehicle import MAX_GAP, MAX_SPEED_KMH, NEIGHBOUR_INTERVAL_S

__all__ = ["main"]


def main(argv: Sequence[str] | None = None, prog: str = "fdn doctor") -> int:
    """``fdn doctor DATA``: the report of fdn.sources.doctor; exit 1 when it found an error."""
    parser = argparse.ArgumentParser(prog=prog, description=doctor.__doc__.split("\n\n")[0].split(": ", 1)[-1])
    parser.add_argument("data", help="the data folder (layout detected)")
    parser.add_argument("--split", help="WoodScape release: check only the samples of this split file")
    parser.add_argument("--static-kmh", type=float, default=2.0, help="static threshold (paper: 2 km/h)")
    parser.add_argument("--max-speed-kmh", type=float, default=MAX_SPEED_KMH, help="faster is a warning (units check)")
    parser.add_argument("--max-gap", type=float, default=MAX_GAP,
                        help="a frame interval over this many times the typical one is a warning")
    parser.add_argument("--max-interval-s", type=float, default=NEIGHBOUR_INTERVAL_S,
                        help="a frame interval over this is a warning (over 10 s, or under 1 ms: an error, as in the readers)")
    parser.add_argument("--snippet-length", type=int, default=3, help="N of the training snippets of sequences (paper: 3)")
    parser.add_argument("--max-problems", type=int, default=200, help="problem lines printed")
    parser.add_argument("--quick", action="store_true",
                        help="read image headers only (size, colour mode) instead of decoding every frame: "
                             "faster, but a truncated or corrupt frame passes")
    args = parser.parse_args(list(argv) if argv is not None else None)
    report = diagnose(args.data, static_kmh=args.static_kmh, max_speed_kmh=args.max_speed_kmh, max_gap=args.max_gap,
                      max_interval_s=args.max_interval_s, split=args.split, snippet_length=args.snippet_length,
                      quick=args.quick)  # fmt: skip
    print(format_report(report, args.max_problems))
    return 1 if report.errors else 0
