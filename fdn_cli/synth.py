"""``fdn synth``: render synthetic fisheye sequences and datasets (Mitsuba 3).

    fdn synth render --preset city --seed 3 --frames 60 --size 640x483 [--spp N]
                     [--shading path|albedo] [--calib FILE] [--fps 30] --out DIR
    fdn synth dataset --config FILE --out DIR [--shard I/N]
    fdn synth verify DIR [--config FILE]
    fdn synth suite --version 1 --out DIR [--shard I/N]   (the frozen test suites, synth/suite.py)

Bad input (preset, size, numbers, calibration, output path) is reported in one
line without a traceback; the exit status is 2. SIGTERM stops a render the way
Ctrl-C does (temp files removed, exit status 143); re-running the same command
resumes it.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
from pathlib import Path

from fdn.errors import UserError
from synth.dataset import dataset_command, resolve_shard, verify_command
from synth.release import main_release
from synth.render import MAX_EXPOSURE_EV
from synth.suite import render_suite
from synth.sequence import (MAX_FPS, MAX_SEED, MAX_WORLD_DURATION_S, MIN_FPS, SequenceError, check_seed, parse_size,
                            render_sequence)

__all__ = ["main"]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _seed(text: str) -> int:
    """argparse type: a scene seed, 0 <= seed <= MAX_SEED (beyond 32 bits a seed would alias a smaller one)."""
    try:
        return check_seed(int(text))
    except (ValueError, SequenceError):
        raise argparse.ArgumentTypeError(f"expected an integer in [0, {MAX_SEED}], got {text!r}") from None


def _float_in(lo: float, hi: float, hi_open: bool = False):
    """argparse type: a finite float in [lo, hi] (or [lo, hi)); inf, nan and out-of-range values are refused."""
    interval = f"[{lo:g}, {hi:g}{')' if hi_open else ']'}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number in {interval}, got {text!r}") from None
        if not (math.isfinite(value) and lo <= value and (value < hi if hi_open else value <= hi)):
            raise argparse.ArgumentTypeError(f"expected a finite number in {interval}, got {text!r}")
        return value

    return parse


def _size(text: str) -> tuple[int, int]:

    try:
        return parse_size(text)
    except SequenceError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Render synthetic fisheye sequences (WoodScape schema) with Mitsuba 3.")
    sub = p.add_subparsers(dest="command", required=True, metavar="{render,dataset,verify,suite}")
    r = sub.add_parser("render", help="render one sequence folder (resumable)")
    r.add_argument("--preset", required=True, help="scene preset: city, residential, suburban, or a preset TOML file")
    r.add_argument("--seed", type=_seed, default=0, help="scene seed (also seeds the sampler)")
    r.add_argument("--frames", type=_positive_int, default=60)
    r.add_argument("--size", type=_size, default=(640, 483), help="WIDTHxHEIGHT, default 640x483")
    r.add_argument("--fps", type=_float_in(MIN_FPS, MAX_FPS), default=30.0,
                   help=f"frames per second, {MIN_FPS:g} to {MAX_FPS:g} (default 30)")
    r.add_argument("--spp", type=_positive_int, default=None, help="samples per pixel of path shading")
    r.add_argument("--shading", choices=("path", "albedo"), default="path")
    r.add_argument("--exposure-ev", type=_float_in(-MAX_EXPOSURE_EV, MAX_EXPOSURE_EV), default=0.0,
                   help="path shading: stops added to the metered exposure (default 0; +1 doubles the radiance "
                        "before the tone curve)")
    r.add_argument("--albedo-samples", type=_positive_int, default=None,
                   help="albedo shading: sub-pixel rays averaged per pixel, a perfect square "
                        "(default 16; 1 = the pixel-centre ray only)")
    r.add_argument("--calib", default=None, help="WoodScape calibration JSON (default: the packaged real WoodScape front calibration)")
    r.add_argument("--start-time", type=_float_in(0.0, MAX_WORLD_DURATION_S, hi_open=True), default=0.0,
                   help=f"time of frame 0 on the trajectory, seconds (0 <= t < {MAX_WORLD_DURATION_S:g})")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--max-memory-gb", type=_float_in(1e-3, 1e6), default=None,
                   help="refuse a size whose estimated memory is above this (default $FDN_MAX_MEMORY_GB or 75%% of RAM)")
    r.add_argument("--out", required=True, help="output sequence folder")
    d = sub.add_parser("dataset", help="render a train/val/test set from a TOML config (resumable)")
    d.add_argument("--config", required=True, help="dataset TOML (see synth/configs/small.toml)")
    d.add_argument("--out", required=True)
    d.add_argument("--no-progress", action="store_true")
    d.add_argument("--layout", choices=("sequences", "woodscape-release"), default="sequences",
                   help="sequence folders with a manifest (default), or the WoodScape release's pairs (synth/release.py)")
    d.add_argument("--cameras", default="FV", help="woodscape-release: cameras to render, e.g. FV,MVL,MVR,RV")
    d.add_argument("--camera-calib", action="append", default=[], metavar="CAM=FILE",
                   help="woodscape-release: a real calibration for a rig camera (default: synthetic stand-ins)")
    d.add_argument("--shard", default=None, metavar="I/N",
                   help="render shard I of N (0 <= I < N) so that N processes fill one folder; default: "
                        "$FDN_SHARD, else a Slurm job array's index, else everything")
    s = sub.add_parser("suite", help="render a frozen, versioned test suite with suite.json (ground-truth SHA-256)")
    s.add_argument("--version", type=_positive_int, required=True, help="suite version (synth/suite.py: SUITES)")
    s.add_argument("--out", required=True)
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--shard", default=None, metavar="I/N", help="render shard I of N (as fdn synth dataset)")
    v = sub.add_parser("verify", help="list missing or incomplete frames of a dataset folder (exit 1 if any)")
    v.add_argument("dir", help="dataset folder")
    v.add_argument("--config", default=None, help="dataset TOML to check against (default: DIR/manifest.json)")
    return p


def _terminated(signum: int, frame: object) -> None:
    # SystemExit unwinds like Ctrl-C: the atomic writers delete their temp files
    print("fdn synth: terminated; run the same command again to resume", file=sys.stderr)
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None, prog: str = "fdn synth") -> int:
    """Entry point; returns the exit status."""
    parser = _parser(prog)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.command == "render" and args.start_time + args.frames / args.fps > MAX_WORLD_DURATION_S:
        parser.error(
            f"--start-time + --frames / --fps = {args.start_time:g} + {args.frames} / {args.fps:g} s is more than "
            f"the {MAX_WORLD_DURATION_S:g} s a world covers"
        )
    try:
        previous = signal.signal(signal.SIGTERM, _terminated)
    except ValueError:  # not the main thread: leave signals alone
        previous = None
    try:
        return _run(args, prog)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _suite(args: argparse.Namespace) -> int:
    shard = resolve_shard(args.shard)
    record = render_suite(args.version, args.out, progress=not args.no_progress, shard=None if shard is None else shard[0])
    if record is None:
        print(f"{args.out}: other shards' sequences are not complete yet; the shard that completes the suite writes "
              "suite.json")  # fmt: skip
    else:
        print(f"{Path(args.out) / 'suite.json'}: suite v{record['version']}, {len(record['ground_truth'])} ground-truth "
              f"files hashed; score a model on it with fdn score --data {args.out} --predictions DIR")  # fmt: skip
    return 0


def _run(args: argparse.Namespace, prog: str) -> int:
    try:
        if args.command == "render":

            res = render_sequence(
                args.out,
                args.preset,
                args.seed,
                frames=args.frames,
                size=args.size,
                fps=args.fps,
                spp=args.spp,
                shading=args.shading,
                exposure_ev=args.exposure_ev,
                albedo_samples=args.albedo_samples,
                calib=args.calib,
                start_time=args.start_time,
                progress=not args.no_progress,
                max_memory_gb=args.max_memory_gb,
            )
            print(
                f"{res['out_dir']}: {len(res['rendered'])} frames rendered, {len(res['skipped'])} kept "
                f"({res['seconds']:.1f} s)"
            )
        elif args.command == "verify":

            return verify_command(args.dir, args.config)
        elif args.command == "suite":

            return _suite(args)
        elif args.layout == "woodscape-release":

            if resolve_shard(args.shard) is not None:
                raise UserError("--shard / FDN_SHARD / a Slurm array: sharding renders --layout sequences only")
            main_release(args)
        else:

            return dataset_command(args.config, args.out, args.shard, progress=not args.no_progress)
    except UserError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except PermissionError as e:
        print(f"{prog}: error: {e.filename or args.out}: not writable ({e.strerror})", file=sys.stderr)
        return 2
    except OSError as e:  # disk full, read-only file system, ...: name the file, no traceback
        print(f"{prog}: error: {e.filename or args.out}: {e.strerror or e}", file=sys.stderr)
        return 2
    return 0
