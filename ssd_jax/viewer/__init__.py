"""The interactive viewer: press an object with a force and watch SSD deform it live, in the browser (viser).

    python -m ssd_jax view --run DIR [--data PATH] [--compare RUN ...] [--port 8080] [--host 127.0.0.1]
                           [--save-dir DIR] [--units normalised|metric]
    python -m ssd_jax view --run DIR --sequence FILE [--port 8080] [--host 127.0.0.1]   # play a sequence
                           [--units normalised|metric]

Modules: ``session`` (what a view reads and computes, without a GUI: the run,
its dataset, the training force range, contact patches, the fast SSD
render), ``playback`` (a tracking sequence's frames tracked in order once
and kept, without a GUI), ``validate`` (what the server accepts from a
page: names, forces, frames, rays, choices; the one way Save PLY writes),
``app`` and ``player`` (the viser server's GUI and scene of the force
sliders and of a sequence; they need the ``view`` extra), ``command`` (the
subcommand's options and handler). Importing this package does not import
viser.
"""

from ssd_jax.viewer.command import add_options, command_view

__all__ = ["add_options", "command_view"]
