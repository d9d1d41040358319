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
