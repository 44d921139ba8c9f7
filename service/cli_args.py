"""argparse value types shared by the command-line tools: each names what it expected."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

MAX_SPEEDUP = 4.0  # MAVSDK's setpoints run on the wall clock; beyond this they get sparse


def whole_number(minimum: int) -> Callable[[str], int]:
    """An integer of at least ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            bound = "0 or more" if minimum == 0 else f"at least {minimum}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        return value

    return parse


def positive_number(noun: str = "number") -> Callable[[str], float]:
    """A finite number above 0; ``noun`` names it in the messages ("number of seconds")."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {noun}, got {text!r}") from None
        if not (math.isfinite(value) and value > 0.0):
            raise argparse.ArgumentTypeError(f"must be a positive {noun}, got {text!r}")
        return value

    return parse


def speedup(text: str) -> float:
    """A simulation speed-up factor in (0, MAX_SPEEDUP]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and 0.0 < value <= MAX_SPEEDUP):
        raise argparse.ArgumentTypeError(
            f"must be above 0 and at most {MAX_SPEEDUP:g} (MAVSDK's setpoints run on the wall "
            f"clock), got {text!r}"
        )
    return value
