"""The experiments' command-line entry: an error of the input is one line, ``--debug`` shows the traceback.

    if __name__ == "__main__":
        cli.run(main)

A refused output folder, a run directory in use or of another run, a
``DataError`` of the data, a missing file, a checkpoint that cannot be
written or a training stopped by a non-finite loss
(``ssd_jax.console.USER_ERRORS``) ends the command with ``error: <message>``
on stderr and exit status 1, and a warning is one line, ``warning: ...``;
with ``--debug`` anywhere in the arguments the exception propagates with its
traceback and warnings keep Python's format.
"""

from __future__ import annotations

import sys
from typing import Callable

from ssd_jax import host_memory
from ssd_jax.console import one_line_output

DEBUG_FLAG = "--debug"


def run(main: Callable[[list[str]], object], argv: list[str] | None = None) -> None:
    """Applies the host allocator setting (``ssd_jax.host_memory``), then calls ``main(argv)`` (default:
    the process's arguments, ``--debug`` removed) the module docstring's way."""
    argv = list(sys.argv[1:] if argv is None else argv)
    with one_line_output(DEBUG_FLAG in argv, f"(add {DEBUG_FLAG} for the traceback)"):
        host_memory.retain_freed_buffers()
        main([arg for arg in argv if arg != DEBUG_FLAG])
