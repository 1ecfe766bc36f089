"""The experiments' command-line entry: an error of the input is one line, ``--debug`` shows the traceback.

    if __name__ == "__main__":
        cli.run(main)

A refused output folder, a run directory in use or of another run, a
``DataError`` of the data, a missing file or a training stopped by a
non-finite loss (ValueError, OSError, FloatingPointError) ends the command
with ``error: <message>`` on stderr and exit status 1; with ``--debug``
anywhere in the arguments the exception propagates with its traceback.
"""

from __future__ import annotations

import sys
from typing import Callable

from ssd_jax import host_memory

USER_ERRORS = (ValueError, OSError, FloatingPointError)
DEBUG_FLAG = "--debug"


def one_line(error: BaseException) -> str:
    """An error's message on one line (its type's name when it has none)."""
    return " ".join(str(error).split()) or type(error).__name__


def run(main: Callable[[list[str]], object], argv: list[str] | None = None) -> None:
    """Applies the host allocator setting (``ssd_jax.host_memory``), then calls ``main(argv)`` (default:
    the process's arguments, ``--debug`` removed) the module docstring's way."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = DEBUG_FLAG in argv
    try:
        host_memory.retain_freed_buffers()
        main([arg for arg in argv if arg != DEBUG_FLAG])
    except USER_ERRORS as error:
        if debug:
            raise
        raise SystemExit(f"error: {one_line(error)} (add {DEBUG_FLAG} for the traceback)") from None
