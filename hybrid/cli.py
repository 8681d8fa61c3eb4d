"""What every ``python -m hybrid.X`` command shares: logging set-up, argument types, and one error exit.

A command parses its arguments, then hands its body to :func:`run_command`, which turns any
:class:`hybrid.errors.HybridError`, and any operating-system error (a read-only or full disk), into one line
``error: ...`` on stderr and exit status 2, and Ctrl-C into one line and exit status 130. Partial outputs
are removed by the writers themselves (``hybrid.outputs``), and training keeps its last checkpoint.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

from hybrid.errors import HybridError

__all__ = ["run_command", "setup_logging", "size_argument", "EXIT_USER_ERROR", "EXIT_INTERRUPTED"]

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C


def setup_logging(quiet: bool = False) -> None:
    """INFO to stderr (WARNING with ``quiet``), one ``LEVEL name: message`` line each."""
    logging.basicConfig(
        level=logging.WARNING if quiet else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )


def run_command(
    body: Callable[[], int | None], interrupted: str = "nothing incomplete was left behind"
) -> int:
    """Run a command's body: a ``HybridError`` or ``OSError`` becomes ``error: <message>`` on stderr and exit
    status 2; Ctrl-C becomes ``interrupted: <interrupted>`` and exit status 130."""
    try:
        return int(body() or 0)
    except HybridError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except OSError as e:
        where = f": {e.filename}" if e.filename else ""
        print(f"error: {e.strerror or e}{where}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt as e:  # the library may say what it left (e.g. a run without a checkpoint)
        print(f"interrupted: {e.args[0] if e.args else interrupted}", file=sys.stderr)
        return EXIT_INTERRUPTED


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


def lookup_argument(text: str) -> int | str:
    """argparse type of ``--lookup``: a frame step ``K >= 1`` or ``parallax``."""
    from learning.inference import parse_lookup

    try:
        return parse_lookup(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
