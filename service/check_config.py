"""``sidestep check-config FILE``: validate a configuration and say exactly what is wrong."""

from __future__ import annotations

import argparse
from pathlib import Path

from service.config import load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="configuration file (TOML)")


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.file)  # ConfigError -> every problem listed, exit 78
    print(f"{args.file}: ok (digest {cfg.digest()})")
    return 0
