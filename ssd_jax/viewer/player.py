"""The viewer's sequence player (viser): a tracking sequence frame by frame, the tracked mesh over what was seen.

Panel: the run and the sequence; a Frame slider; Play and Pause; the
ground-truth toggle; the frame's load, force and observed points; the time
the tracker took for it; the status: the shown frame's answer, or why the
tracker refused it, and every refused frame so far by number. Scene: the
tracked mesh (SSD's displaced template, see-through while the ground truth
shows), the frame's observed points (dark) and its ground truth (the
sequence's surface points of that frame, green, at most TRUTH_POINTS_SHOWN
of them).

Frames are tracked in order, once (``playback.Playback``): moving the slider
forward tracks the frames up to it, moving it back shows a kept answer at
once. Play shows the next frame every ``frame_seconds`` (slower where the
tracker takes longer) until the last frame or Pause; Play at the last frame
starts again from frame 0. A refused frame hides the mesh, is named in the
status, and play goes on.

The playback's sequence and answers are in the normalised frame; the page
shows them mapped by ``transform`` (the session's: metres of the object for
``--units metric``, the identity otherwise), the camera and point sizes
with them.

What a page sends is checked on the server (``validate.check_frame``): a
frame that is not a whole number within the sequence is refused with a
message in the panel, the slider goes back to the shown frame (and to its
bounds, if the page rewrote them), and nothing is tracked.

    viewer = SequenceViewer(playback, viser.ViserServer(host="127.0.0.1", port=8080), title, transform=IDENTITY)
    viewer.frame_slider.value = 5     # fires on_update: tracks frames 1-5, shows frame 5
    viewer.play()                     # a thread shows frame 6, 7, ... until the last
    viewer.pause()
"""

from __future__ import annotations

import threading
import time

import numpy as np
import trimesh
import viser

from ssd_jax.data.transform import IDENTITY, ObjectTransform
from ssd_jax.viewer.app import (CAMERA_DIRECTION, SEE_THROUGH, SSD_COLOUR, TRUTH_COLOUR, TRUTH_POINT_SIZE,
                                TRUTH_POINTS_SHOWN, evenly_spaced)
from ssd_jax.viewer.playback import (Playback, SequenceSession, finite_rows, frame_text, next_frame,
                                     status_line)
from ssd_jax.viewer.validate import Refused, check_frame

PLAY_FRAME_SECONDS = 0.1  # the time between two frames of play: ten frames a second, at most
OBSERVED_COLOUR = (40, 40, 40)
OBSERVED_POINT_SIZE = 0.007  # normalised units
STOP_SECONDS = 10.0  # longest wait for the play thread's current frame when the viewer stops


class SequenceViewer:
    """The GUI and scene of one sequence's playback on a viser server; every handler takes ``_lock``."""

    def __init__(self, playback: Playback, server: viser.ViserServer, title: str,
                 frame_seconds: float = PLAY_FRAME_SECONDS, transform: ObjectTransform = IDENTITY):
        self.playback = playback
        self.server = server
        self.frame = transform  # the normalised frame to the page's units
        self.frame_seconds = float(frame_seconds)
        self._lock = threading.RLock()
        self._syncing = False  # True while the viewer sets its own handles (their callbacks then do nothing)
        self.updates = 0
        self.index = 0  # the shown frame
        self.playing = False
        self.mesh: viser.MeshHandle | None = None  # made at the first mesh shown, again when the faces change
        self._faces: np.ndarray | None = None  # (F, 3) the mesh node's faces
        self._wake = threading.Event()  # set while playing or stopping
        self._closed = threading.Event()
        self._build_scene()
        self._build_gui(title)
        self._show(0)
        self._player = threading.Thread(target=self._play_loop, daemon=True, name="viewer-play")
        self._player.start()

    # --- construction -------------------------------------------------------------------------------

    def shown(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float32: normalised points (N, 3) in the page's units."""
        return self.frame.to_metres(points).astype(np.float32)

    def _build_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+y")
        self.server.initial_camera.look_at = tuple(self.shown(np.zeros((1, 3)))[0])
        self.server.initial_camera.position = tuple(self.shown(np.array([CAMERA_DIRECTION]))[0])
        empty = np.zeros((0, 3), np.float32)
        self.observed = scene.add_point_cloud("/observed", empty, OBSERVED_COLOUR,
                                              point_size=OBSERVED_POINT_SIZE * self.frame.scale, precision="float32")
        self.truth = scene.add_point_cloud("/ground_truth", empty, TRUTH_COLOUR,
                                           point_size=TRUTH_POINT_SIZE * self.frame.scale, precision="float32")

    def _build_gui(self, title: str) -> None:
        gui, last = self.server.gui, len(self.playback) - 1
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.main_panel.dock_right()
        gui.add_markdown(title)
        self.frame_slider = gui.add_slider("Frame", 0, last, step=1, initial_value=0,
                                           marks=((0, "0"), (last, str(last))))
        self.frame_slider.on_update(self._on_frame)
        self.play_button = gui.add_button("Play")
        self.play_button.on_click(lambda _event: self.play())
        self.pause_button = gui.add_button("Pause", disabled=True)
        self.pause_button.on_click(lambda _event: self.pause())
        self.truth_checkbox = gui.add_checkbox("Ground truth", True)
        self.truth_checkbox.on_update(self._on_truth)
        self.frame_text = gui.add_markdown("")
        self.timing_text = gui.add_markdown("")
        self.status_text = gui.add_markdown("")

    # --- handlers -----------------------------------------------------------------------------------

    def _on_frame(self, _event) -> None:
        with self._lock:
            if self._syncing:
                return
            self._sync(self._set_slider_bounds)  # a page may have sent other bounds
            try:
                index = check_frame(self.frame_slider.value, len(self.playback))
            except Refused as refusal:
                self._sync(lambda: setattr(self.frame_slider, "value", self.index))
                self.status_text.content = f"Refused: {refusal}; frame {self.index} stays shown."
                return
            self._show(index)

    def _on_truth(self, _event) -> None:
        with self._lock:
            self._show_truth(bool(self.truth_checkbox.value))

    def play(self) -> None:
        """Plays from the shown frame (from frame 0 when the last is shown)."""
        with self._lock:
            if next_frame(self.index, len(self.playback)) is None:
                self._show(0)
            self._set_playing(True)

    def pause(self) -> None:
        """Stops play at the shown frame."""
        with self._lock:
            self._set_playing(False)

    def stop(self, timeout: float = STOP_SECONDS) -> None:
        """Ends play's thread (waiting up to ``timeout`` for its current frame), then the server."""
        self._closed.set()
        self._wake.set()
        self._player.join(timeout)
        self.server.stop()

    # --- play ---------------------------------------------------------------------------------------

    def _set_playing(self, playing: bool) -> None:
        self.playing = playing
        self.play_button.disabled, self.pause_button.disabled = playing, not playing
        if playing:
            self._wake.set()
        else:
            self._wake.clear()

    def _play_loop(self) -> None:
        while self._wake.wait() and not self._closed.is_set():
            start = time.perf_counter()
            with self._lock:
                if self.playing:
                    self._advance()
            if self._closed.wait(max(0.0, self.frame_seconds - (time.perf_counter() - start))):
                return

    def _advance(self) -> None:
        """Shows the next frame; pauses once the last is shown (or when showing fails, saying why)."""
        count = len(self.playback)
        try:
            index = next_frame(self.index, count)
            if index is not None:
                self._show(index)
        except Exception as error:  # shown in the page: the server keeps serving
            self._set_playing(False)
            self.status_text.content = f"Play stopped at frame {self.index}: {type(error).__name__}: {error}"
            return
        if next_frame(self.index, count) is None:
            self._set_playing(False)

    # --- showing ------------------------------------------------------------------------------------

    def _sync(self, change) -> None:
        """Applies a change to the viewer's own handles with their callbacks silenced."""
        syncing, self._syncing = self._syncing, True
        try:
            change()
        finally:
            self._syncing = syncing

    def _set_slider_bounds(self) -> None:
        """Puts the frame slider's bounds back to the sequence's frames where they differ."""
        if self.frame_slider.min != 0:
            self.frame_slider.min = 0
        if self.frame_slider.max != len(self.playback) - 1:
            self.frame_slider.max = len(self.playback) - 1

    def _show(self, index: int) -> None:
        """Shows frame ``index`` (tracking the frames up to it first) and pushes it to every page."""
        start = time.perf_counter()
        sequence, before = self.playback.sequence, len(self.playback.tracked)
        shown = self.playback.frame(index)
        seen = finite_rows(sequence.observed[index])
        self.observed.points = self.shown(seen)
        self.observed.visible = len(seen) > 0
        self.truth.points = self.shown(evenly_spaced(sequence.surface(index), TRUTH_POINTS_SHOWN))
        if shown.refused:
            if self.mesh is not None:
                self.mesh.visible = False
        else:
            self._show_mesh(shown.answer)
        self.index = index
        self._sync(lambda: setattr(self.frame_slider, "value", index))
        self.server.flush()  # send now, not at the end of the message window
        self.updates += 1
        tracked_now = len(self.playback.tracked) - before
        how = f"{tracked_now} frame(s) tracked now" if tracked_now else "kept"
        self.timing_text.content = (f"Tracker {1e3 * shown.seconds:.1f} ms on frame {index} ({how}); shown in "
                                    f"{1e3 * (time.perf_counter() - start):.1f} ms, update #{self.updates}")
        self.frame_text.content = frame_text(sequence, index)
        self.status_text.content = status_line(shown, len(self.playback.tracked), len(self.playback),
                                                self.playback.refused_frames())

    def _show_mesh(self, mesh: trimesh.Trimesh) -> None:
        """Moves the mesh node's vertices, or makes the node anew where the faces differ from its own."""
        faces = np.asarray(mesh.faces)
        if self.mesh is None or not np.array_equal(self._faces, faces):
            self.mesh = self.server.scene.add_mesh_simple("/tracked", self.shown(mesh.vertices), faces,
                                                          color=SSD_COLOUR, side="double")
            self._faces = faces.copy()
            self._show_truth(bool(self.truth_checkbox.value))
        else:
            self.mesh.vertices = self.shown(mesh.vertices)
        self.mesh.visible = True

    def _show_truth(self, visible: bool) -> None:
        """Shows or hides the ground-truth points, the mesh see-through while they show."""
        self.truth.visible = visible
        if self.mesh is not None:
            self.mesh.opacity = SEE_THROUGH if visible else None


def serve_sequence(session: SequenceSession, host: str, port: int,
                   frame_seconds: float = PLAY_FRAME_SECONDS) -> SequenceViewer:
    """A viser server on ``host``:``port`` (0: any free port) playing the session's sequence."""
    sequence = session.sequence
    title = (f"**SSD** `{session.run_dir}` tracking `{session.sequence_path.name}`: object {sequence.object_id}, "
             f"{len(sequence)} frames, lengths " + ("normalised" if session.transform == IDENTITY else "in metres"))
    return SequenceViewer(Playback(sequence, session.tracker), viser.ViserServer(host=host, port=port, verbose=False),
                          title, frame_seconds, session.transform)
