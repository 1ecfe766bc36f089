"""``python -m ssd_jax view``: checks the address and save folder, reads the session, serves the viewer until Ctrl-C.

With ``--sequence FILE`` (a tracking sequence, ``ssd_jax.data.sequence``)
the page plays that sequence instead (``player``): the run tracks the
sequence's object frame by frame, and the page shows each frame's observed
points, tracked mesh and ground truth. ``--data``, ``--compare`` and
``--save-dir`` belong to the force sliders' page and are refused with it.

``--units metric`` (``ssd_jax.units``) shows every geometry in metres of the
shown object, by the transform the data records of it, and Save PLY writes
metres; with ``--sequence`` the sequence file's lengths are then metres too.

The page listens on 127.0.0.1 unless ``--host`` names another interface;
then a warning on stderr says who can reach it (there is no
authentication). Save PLY writes only into ``--save-dir`` (default: a
``views`` folder beside the run, created on the first save).

Every refusal is one line, ``error: ...`` (a ``SystemExit``), and creates
nothing: a port outside 0-65535, an address that cannot be listened on
(not this machine's, an unknown host name, a port in use or reserved), a
save folder that is a file, a missing or unreadable run, dataset,
comparison run or sequence, a sequence of an object the run has no code
for, viser not installed. The page needs no display on the server: open
the printed address in any browser (through ``ssh -L PORT:localhost:PORT``
from afar). The session and viser are imported only when the command runs.
"""

from __future__ import annotations

import argparse
import errno
import ipaddress
import socket
import sys
import time
from pathlib import Path

from ssd_jax import units

INSTALL_HINT = "pip install -e '.[view]'"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
SAVE_FOLDER_NAME = "views"  # the default save folder, beside the run
MAX_PORT = 65_535
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def add_options(parser: argparse.ArgumentParser) -> None:
    """The ``view`` subcommand's options."""
    parser.add_argument("--run", required=True, help="SSD run directory")
    parser.add_argument("--data", help="dataset .npz or VIRDO pickle (default: the run's, else simulated 'paper')")
    parser.add_argument("--compare", action="append", default=[], metavar="RUN",
                        help="a run of another method (virdo, nearest) shown beside SSD's mesh; repeatable")
    parser.add_argument("--host", default=DEFAULT_HOST,
                        help=f"interface to listen on (default {DEFAULT_HOST}: this machine only; another "
                             "exposes the page, which has no authentication, to whoever reaches it)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="port of the page (0: any free port)")
    parser.add_argument("--save-dir", help=f"the only folder Save PLY writes into (default: "
                                           f"'{SAVE_FOLDER_NAME}' beside the run)")
    units.add_option(parser)
    parser.add_argument("--sequence", metavar="FILE",
                        help="a tracking sequence .npz: play it (the observed points, the run's tracked mesh and "
                             "the ground truth of each frame) instead of the force sliders")


def sequence_refusal(args: argparse.Namespace) -> str | None:
    """The refusal of the force sliders' options (``--data``, ``--compare``, ``--save-dir``) given with
    ``--sequence``, or None."""
    given = [option for option, value in (("--data", args.data), ("--compare", args.compare),
                                          ("--save-dir", getattr(args, "save_dir", None))) if value]
    if not given:
        return None
    return f"{', '.join(given)}: not used with --sequence (it plays the sequence's own frames); leave it out"


def port_number_refusal(port: int) -> str | None:
    """Why ``port`` is not a port number, or None (0 picks a free port)."""
    if 0 <= port <= MAX_PORT:
        return None
    return f"--port {port}: not a port number; give 1-{MAX_PORT} (0 picks a free one)"


def bind_refusal(host: str, port: int) -> str | None:
    """Why ``host``:``port`` cannot be listened on (what failed: the host or the port), or None if it can."""
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as error:
        return f"--host {host}: not an address or a known host name ({error.strerror})"
    family, _, _, _, sockaddr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds it
        try:
            probe.bind(sockaddr)
        except OSError as error:
            return _bind_error_text(host, port, error)
    return None


def _bind_error_text(host: str, port: int, error: OSError) -> str:
    """One line naming what a failed bind of ``host``:``port`` says about the host or the port."""
    if error.errno == errno.EADDRINUSE:
        return f"--port {port}: {host}:{port} is already in use; choose another port with --port"
    if error.errno == errno.EADDRNOTAVAIL:
        return (f"--host {host}: not an address of this machine ({error.strerror}); give one of its "
                f"interfaces' addresses, or leave --host out for {DEFAULT_HOST}")
    if error.errno == errno.EACCES:
        return (f"--port {port}: permission denied to listen on {host}:{port} (ports below 1024 need "
                "privileges); choose another port with --port")
    return f"--host {host} --port {port}: cannot listen there ({error.strerror or error})"


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` stands for is a loopback one (reachable from this machine only)."""
    if host in WILDCARD_HOSTS:
        return False
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror:
        return False
    return all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


def exposure_warning(host: str, port: int, save_dir: Path | None) -> str | None:
    """The warning for a page reachable from other machines (None on loopback): who can reach it, and
    that whoever does can drive it and save files into ``save_dir`` (None: a page that saves nothing),
    with no authentication."""
    if is_loopback(host):
        return None
    where = "every interface of this machine" if host in WILDCARD_HOSTS else host
    can = "drive it" if save_dir is None else f"drive it and save PLY files into {save_dir}"
    return (f"warning: --host {host}: the viewer listens on {where}, port {port}, with no authentication: "
            f"anyone who can reach it over the network can open the page, {can}; leave --host out "
            f"(127.0.0.1) and use ssh -L {port}:localhost:{port} unless everyone on that network is trusted")


def default_save_dir(run: str | Path) -> Path:
    """The save folder beside the run: ``<run's parent>/views``."""
    return Path(run).resolve().parent / SAVE_FOLDER_NAME


def address(host: str, port: int) -> str:
    """The page's URL: ``localhost`` for a server on every interface."""
    if host in WILDCARD_HOSTS:
        host = "localhost"
    return f"http://{f'[{host}]' if ':' in host else host}:{port}"


def command_view(args: argparse.Namespace) -> None:
    """Serves ``args.run`` (with ``args.data``, ``args.compare``; or playing ``args.sequence``) on
    ``args.host``:``args.port`` until Ctrl-C, saving PLY files only into ``args.save_dir``."""
    try:
        from ssd_jax.viewer.app import serve
        from ssd_jax.viewer.player import serve_sequence
    except ModuleNotFoundError as error:
        if (error.name or "").split(".")[0] != "viser":
            raise
        raise SystemExit(f"error: the viewer needs viser, which is not installed; {INSTALL_HINT}") from None
    from ssd_jax.viewer.playback import load_sequence_session
    from ssd_jax.viewer.session import ViewError, load_session
    from ssd_jax.viewer.validate import save_folder_refusal

    sequence = getattr(args, "sequence", None)
    save_dir = None if sequence else (
        Path(args.save_dir).resolve() if getattr(args, "save_dir", None) else default_save_dir(args.run))
    refusal = ((sequence_refusal(args) if sequence else None) or port_number_refusal(args.port)
               or bind_refusal(args.host, args.port) or (save_folder_refusal(save_dir) if save_dir else None))
    if refusal is not None:
        raise SystemExit(f"error: {refusal}")
    try:
        session = (load_sequence_session(args.run, sequence, args.units) if sequence
                   else load_session(args.run, args.data, args.compare, args.units))
    except ViewError as error:
        raise SystemExit(f"error: {error}") from None
    if sequence:
        viewer = serve_sequence(session, args.host, args.port)
        shown = (f"run {session.run_dir}, sequence {session.sequence_path}: object {session.sequence.object_id}, "
                 f"{len(session.sequence)} frames")
    else:
        viewer = serve(session, args.host, args.port, save_dir)
        shown = (f"run {session.run_dir}, {len(session.objects)} objects, {len(session.comparisons)} comparison "
                 f"runs; Save PLY writes into {save_dir}")
    port = viewer.server.get_port()
    warning = exposure_warning(args.host, port, save_dir)
    if warning is not None:
        print(warning, file=sys.stderr, flush=True)
    print(f"SSD viewer: {address(args.host, port)} ({shown}); Ctrl-C stops it", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        viewer.stop()
