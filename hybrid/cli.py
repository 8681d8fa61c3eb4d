"""What every ``python -m hybrid.X`` command shares: logging set-up, argument types, and one error exit.

A command parses its arguments, then hands its body to :func:`run_command`, which turns any
:class:`hybrid.errors.HybridError` into one line ``error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

from hybrid.errors import HybridError

__all__ = ["run_command", "setup_logging", "size_argument"]

EXIT_USER_ERROR = 2


def setup_logging(quiet: bool = False) -> None:
    """INFO to stderr (WARNING with ``quiet``), one ``LEVEL name: message`` line each."""
    logging.basicConfig(
        level=logging.WARNING if quiet else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )


def run_command(body: Callable[[], int | None]) -> int:
    """Run a command's body; a ``HybridError`` becomes ``error: <message>`` on stderr and exit status 2."""
    try:
        return int(body() or 0)
    except HybridError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR


def size_argument(multiple: int = 1, lo: int = 1, hi: int = 1 << 16) -> Callable[[str], tuple[int, int]]:
    """An argparse type for ``WIDTHxHEIGHT``: each side in ``[lo, hi]`` and a multiple of ``multiple``."""

    def parse(text: str) -> tuple[int, int]:
        parts = text.lower().split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise argparse.ArgumentTypeError(f"size must look like WIDTHxHEIGHT (e.g. 320x256), got {text!r}")
        w, h = int(parts[0]), int(parts[1])
        if not (lo <= w <= hi and lo <= h <= hi):
            raise argparse.ArgumentTypeError(f"width and height must be in [{lo}, {hi}], got {w}x{h}")
        if w % multiple or h % multiple:
            raise argparse.ArgumentTypeError(
                f"width and height must be positive multiples of {multiple}, got {w}x{h}"
            )
        return w, h

    return parse
