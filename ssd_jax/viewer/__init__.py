"""The interactive viewer: press an object with a force and watch SSD deform it live, in the browser (viser).

    python -m ssd_jax view --run DIR [--data PATH] [--compare RUN ...] [--port 8080] [--host 0.0.0.0]

Modules: ``session`` (what a view reads and computes, without a GUI: the run,
its dataset, the training force range, contact patches, the fast SSD
render), ``app`` (the viser server's GUI and scene; needs the ``view``
extra), ``command`` (the subcommand's handler). Importing this package does
not import viser.
"""

from ssd_jax.viewer.command import command_view

__all__ = ["command_view"]
