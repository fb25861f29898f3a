"""Argument types shared by the ``gatelord`` subcommands (``cli.py``, ``jobs.sweep``).

Each turns the text of a command-line option into a value or raises
``argparse.ArgumentTypeError`` that names the bad value and what was expected.
"""

from __future__ import annotations

import argparse


def _integer(text: str, minimum: int, expected: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {value}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _integer(text, 1, "a positive integer")


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value}")
    return value


def count(text: str) -> int:
    """An integer >= 0."""
    return _integer(text, 0, "an integer >= 0")


def names(text: str) -> tuple[str, ...]:
    """A comma-separated list of names (``rrc,shepherd``); blanks around commas are dropped."""
    return tuple(s for s in (p.strip() for p in text.split(",")) if s)
