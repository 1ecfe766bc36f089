"""``python -m ssd_jax view``: checks the port, reads the session, serves the viewer until Ctrl-C.

Every refusal is one line, ``error: ...`` (a ``SystemExit``): a missing or
unreadable run, dataset or comparison run, a port already in use, viser not
installed. The page needs no display on the server: open the printed
address in any browser (through ``ssh -L PORT:localhost:PORT`` from afar).
The session and viser are imported only when the command runs.
"""

from __future__ import annotations

import argparse
import errno
import socket
import time

INSTALL_HINT = "pip install -e '.[view]'"


def port_refusal(host: str, port: int) -> str | None:
    """Why ``host``:``port`` cannot be served, or None if it can (port 0 picks a free one)."""
    if port == 0:
        return None
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds it
        try:
            probe.bind((host, port))
        except OSError as error:
            reason = "already in use" if error.errno == errno.EADDRINUSE else error.strerror or str(error)
            return f"--port {port}: {host}:{port} is {reason}; choose another port with --port"
    return None


def address(host: str, port: int) -> str:
    """The page's URL: ``localhost`` for a server on every interface."""
    return f"http://{'localhost' if host in ('0.0.0.0', '::', '') else host}:{port}"


def command_view(args: argparse.Namespace) -> None:
    """Serves ``args.run`` (with ``args.data``, ``args.compare``) on ``args.host``:``args.port`` until Ctrl-C."""
    try:
        from ssd_jax.viewer.app import serve
    except ModuleNotFoundError as error:
        if (error.name or "").split(".")[0] != "viser":
            raise
        raise SystemExit(f"error: the viewer needs viser, which is not installed; {INSTALL_HINT}") from None
    from ssd_jax.viewer.session import ViewError, load_session

    refusal = port_refusal(args.host, args.port)
    if refusal is not None:
        raise SystemExit(f"error: {refusal}")
    try:
        session = load_session(args.run, args.data, args.compare)
    except ViewError as error:
        raise SystemExit(f"error: {error}") from None
    viewer = serve(session, args.host, args.port)
    print(f"SSD viewer: {address(args.host, viewer.server.get_port())} (run {session.run_dir}, "
          f"{len(session.objects)} objects, {len(session.comparisons)} comparison runs); Ctrl-C stops it", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        viewer.stop()
