"""What every command line of the project shares: one-line errors and warnings, bounded integer options.

    with one_line_output(debug, hint):  # an input error ends in one line on stderr, exit status 1
        run_the_command()
    parser.add_argument("--seed", type=bounded_int(0, 2**31 - 1))

A user error (``USER_ERRORS``: a ``DataError`` or other ``ValueError``, a
missing or unwritable file, a training stopped by a non-finite loss) ends the
command with ``error: <message on one line> <hint>``; with ``debug`` it
propagates with its traceback. Inside the block a warning is one line,
``warning: <message>``, without the source line Python shows beside it
(``debug`` keeps Python's own format).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import warnings
from typing import Callable, Iterator

USER_ERRORS = (ValueError, OSError, FloatingPointError)


def one_line(error: BaseException | Warning | str) -> str:
    """A message on one line (an exception's type name when it has none)."""
    text = " ".join(str(error).split())
    return text or type(error).__name__


def show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning`` in one line: ``warning: <message>`` on stderr."""
    print(f"warning: {one_line(message)}", file=sys.stderr if file is None else file, flush=True)


@contextlib.contextmanager
def one_line_output(debug: bool, hint: str) -> Iterator[None]:
    """Runs the block with one-line warnings, turning a user error into ``SystemExit("error: ...")``
    (``hint`` appended); with ``debug``, Python's own warnings and the error's traceback."""
    if debug:
        yield
        return
    shown = warnings.showwarning
    warnings.showwarning = show_warning
    try:
        yield
    except USER_ERRORS as error:
        raise SystemExit(f"error: {one_line(error)} {hint}".rstrip()) from None
    finally:
        warnings.showwarning = shown


def bounded_int(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer from ``low`` to ``high`` (both included; None: no upper bound)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low or (high is not None and value > high):
            bounds = f"from {low:,} to {high:,}" if high is not None else f"of at least {low:,}"
            raise argparse.ArgumentTypeError(f"must be an integer {bounds}, got {text}")
        return value

    return parse
