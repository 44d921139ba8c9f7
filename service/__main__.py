"""The ``sidestep`` command line: run, detect, demo, sim-vehicle, check-config.

A user's mistake (bad input, bad configuration) is one clear message on stderr and a non-zero
exit, never a traceback; anything else is a fault and propagates.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from service import __version__
from service.errors import ConfigError, FrameError, InputError, SourceError

EX_USAGE = 2
EX_DATAERR = 65  # a frame or file the vision core cannot take
EX_NOINPUT = 66  # an input that cannot be opened or read
EX_CONFIG = 78  # sysexits EX_CONFIG: systemd and operators recognise it

# Subcommand -> module with add_arguments(parser) and main(args) -> int; imported on use so
# that `sidestep check-config` does not pay for OpenCV or MAVSDK.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("service.app", "the service: camera, perception, decisions, vehicle"),
    "detect": (
        "service.detect_cli",
        "offline detection on a video, image folder or synthetic:SEED",
    ),
    "demo": ("service.demo", "one closed-loop encounter: simulated vehicle, synthetic camera"),
    "sim-vehicle": ("service.sim.vehicle", "the simulated PX4 vehicle on MAVLink/UDP loopback"),
    "check-config": ("service.check_config", "validate a configuration file"),
}


def _parser(modules: dict[str, object]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sidestep", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"sidestep {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        module = modules.get(name)
        if module is not None:
            module.add_arguments(p)  # type: ignore[attr-defined]
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    modules: dict[str, object] = {}
    if command in COMMANDS:
        modules[command] = importlib.import_module(COMMANDS[command][0])
    args = _parser(modules).parse_args(argv)
    entry: Callable[[argparse.Namespace], int] = modules[args.command].main  # type: ignore[attr-defined]
    try:
        return entry(args)
    except ConfigError as exc:
        print(f"sidestep {args.command}: {exc}", file=sys.stderr)
        return EX_CONFIG
    except SourceError as exc:
        print(f"sidestep {args.command}: {exc}", file=sys.stderr)
        return EX_NOINPUT
    except (FrameError, InputError) as exc:
        print(f"sidestep {args.command}: {exc}", file=sys.stderr)
        return EX_DATAERR
    except ValueError as exc:
        # Library functions raise ValueError naming the input for a user's bad value.
        print(f"sidestep {args.command}: {exc}", file=sys.stderr)
        return EX_USAGE
    except KeyboardInterrupt:
        print(f"sidestep {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
