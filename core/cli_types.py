"""argparse types shared by the command lines, scripts, benches and examples."""
from __future__ import annotations

import argparse


def at_least(minimum: int):
    """An integer >= minimum (a count or a size), refused by argparse in one line otherwise."""
    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{value} is below {minimum}")
        return value

    parse.__name__ = f"integer >= {minimum}"  # argparse names it in "invalid ... value"
    return parse


def above_zero(text: str) -> float:
    """A number > 0 (a size), refused by argparse in one line otherwise."""
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{value:g} is not above 0")
    return value


above_zero.__name__ = "number > 0"
