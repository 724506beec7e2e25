"""argparse value types shared by the commands, so a bad number is a usage error, not a traceback."""

from __future__ import annotations

import argparse


def _integer(text: str, lowest: int, highest: int | None, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < lowest or (highest is not None and value > highest):
        raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds, thread counts)."""
    return _integer(text, 0, None, "an integer >= 0")


def positive_int(text: str) -> int:
    """An integer >= 1 (counts)."""
    return _integer(text, 1, None, "an integer >= 1")


def port(text: str) -> int:
    """A TCP port, 0 meaning any free one."""
    return _integer(text, 0, 65535, "a TCP port from 0 to 65535")
