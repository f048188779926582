"""The ``fdn`` command: one dispatcher above both packages.

fdn (the method) never imports synth (the rendered world); synth imports fdn.
This package sits above both, so it is the one place that names either. Each
subcommand's module is imported only when it runs: importing all of them costs
about 2 s (torch, Mitsuba, Dr.Jit), which ``fdn --help`` and ``fdn predict``
(no renderer needed) should not pay.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from fdn.errors import UserError

# name -> (module with main(argv, prog) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("fdn_cli.demo", "the main job: render a small synthetic set, train, evaluate, report"),
    "camera": ("fdn_cli.camera", "inspect a WoodScape calibration: field of view, isolines picture"),
    "synth": ("fdn_cli.synth", "render synthetic fisheye sequences and datasets (Mitsuba 3)"),
    "train": ("fdn_cli.train", "train FisheyeDistanceNet (self-supervised, scale-aware)"),
    "eval": ("fdn_cli.eval", "evaluate a checkpoint against ground-truth distance"),
    "score": ("fdn_cli.score", "score predictions of any model against exact ground truth (a frozen suite)"),
    "predict": ("fdn_cli.predict", "run a checkpoint on images, folders or videos"),
    "doctor": ("fdn_cli.doctor", "preflight a data folder: layout, calibrations, vehicle data, image sizes"),
    "export": ("fdn_cli.export", "export a checkpoint's distance network to ONNX (with a JSON sidecar)"),
    "publish": ("fdn_cli.publish", "write a benchmark run's DistanceNet as the shipped published model (fp16)"),
}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fdn",
        description="FisheyeDistanceNet: self-supervised scale-aware distance estimation on fisheye "
        "cameras, with a rendered ground-truth harness. Run `fdn COMMAND --help` for a command's options.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        _parser().parse_args(argv)  # prints help or a usage error and exits
        return 2
    command, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[command][0])
    try:
        return int(module.main(rest, prog=f"fdn {command}") or 0)
    except UserError as err:
        print(f"fdn {command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fdn {command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
