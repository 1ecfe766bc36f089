"""The viewer's sequence player (``ssd_jax.viewer.playback``, ``ssd_jax.viewer.player``) with a counting tracker.

The tracker here answers frame t with a box moved by 0.1 t (an icosphere
from frame ``SPHERE_FROM`` on, so the mesh's faces change) and refuses an
empty frame as ``ssd_jax.track.Tracker`` does, counting its calls: the
frames must be tracked in order, each once, an earlier frame shown from
what was kept, and the refused frames named by number. The player runs on
a real viser server driven from Python (setting a handle fires its
callbacks, as a page does): the slider, Play (which goes on past the bad
frame and stops at the last), Pause, the ground-truth toggle, and a page's
frames outside the sequence, which are refused and track nothing. The
command's refusals of ``--sequence`` come last.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh
import viser

from ssd_jax import __main__ as cli
from ssd_jax.data.sequence import FrameSequence, write_sequence
from ssd_jax.methods import ReconstructionFailure
from ssd_jax.sim.sequence import load_fractions, surface_draw
from ssd_jax.viewer.app import SEE_THROUGH, TRUTH_POINTS_SHOWN, evenly_spaced
from ssd_jax.viewer.command import exposure_warning
from ssd_jax.viewer.playback import Playback, frame_text, next_frame, status_line
from ssd_jax.viewer.player import SequenceViewer
from ssd_jax.viewer.validate import Refused, check_frame

FRAMES, EMPTY, SPHERE_FROM = 6, 2, 4


def box_sequence(frames: int = FRAMES, empty: int = EMPTY) -> FrameSequence:
    """A sequence of a unit box squeezed along z as the load ramps, frame ``empty`` seen as no point."""
    box = trimesh.creation.box()
    vertices, faces = np.asarray(box.vertices), np.asarray(box.faces)
    displacement = np.zeros_like(vertices)
    displacement[:, 2] = -0.2 * vertices[:, 2]
    fraction = load_fractions(frames - 2, 2)
    surface_faces, weights = surface_draw(vertices, faces, 300, np.random.default_rng(0))
    observed = [(vertices + share * displacement).astype(np.float32) for share in fraction]
    observed[empty] = np.zeros((0, 3), np.float32)
    return FrameSequence(object_id=0, deform_id=1, fraction=fraction,
                         force=(fraction[:, None] * np.float32([0.0, -2.0, 0.0])).astype(np.float32),
                         camera=np.tile(np.float32([0.0, 0.0, 3.0]), (frames, 1)), observed=tuple(observed),
                         rest_vertices=vertices.astype(np.float32), displacement=displacement.astype(np.float32),
                         faces=faces, surface_faces=surface_faces, surface_weights=weights.astype(np.float32),
                         noise_std=0.0, outlier_fraction=0.0, seed=0, scale=0.1)


def answer_of(frame: int) -> trimesh.Trimesh:
    """The counting tracker's mesh of frame ``frame``."""
    mesh = trimesh.creation.box() if frame < SPHERE_FROM else trimesh.creation.icosphere(subdivisions=1)
    return trimesh.Trimesh(mesh.vertices + [0.1 * frame, 0.0, 0.0], mesh.faces, process=False)


class CountingTracker:
    """Answers each ``update`` with ``answer_of`` its frame number; refuses an empty frame; records the calls."""

    def __init__(self):
        self.calls: list[int] = []

    def update(self, observed, force):
        frame = len(self.calls)
        self.calls.append(frame)
        if len(observed) == 0:
            return ReconstructionFailure(0, None, f"frame {frame}: no observed point")
        return answer_of(frame)


@pytest.fixture
def player():
    tracker = CountingTracker()
    shown = SequenceViewer(Playback(box_sequence(), tracker), viser.ViserServer(host="127.0.0.1", port=0,
                                                                              verbose=False),
                           "**test**", frame_seconds=0.05)
    yield shown, tracker
    shown.stop()


def wait_until(condition, what: str, seconds: float = 30.0) -> None:
    end = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < end, f"{what} did not happen within {seconds:.0f} s"
        time.sleep(0.01)


def test_playback_tracks_frames_in_order_once_and_keeps_each_answer():
    tracker = CountingTracker()
    playback = Playback(box_sequence(), tracker)
    third = playback.frame(3)
    assert tracker.calls == [0, 1, 2, 3] and third.index == 3 and third.seconds >= 0
    np.testing.assert_array_equal(third.answer.vertices, answer_of(3).vertices)
    assert playback.frame(1) is playback.tracked[1] and tracker.calls == [0, 1, 2, 3]  # kept, not tracked again
    assert playback.frame(2).refused and playback.refused_frames() == [EMPTY]
    playback.frame(5)
    assert tracker.calls == list(range(FRAMES))
    with pytest.raises(IndexError, match="frame 6 is outside the sequence's frames 0-5"):
        playback.frame(6)


def test_next_frame_status_line_and_frame_text():
    assert next_frame(3, 5) == 4 and next_frame(4, 5) is None
    playback = Playback(box_sequence(), CountingTracker())
    assert status_line(playback.frame(2), 3, FRAMES, [2]) == (
        "Frame 2 refused: no observed point. Tracked 3 of 6 frames; refused frames: 2.")
    assert status_line(playback.frame(1), 3, FRAMES, []) == (
        "Frame 1: the tracked mesh, 8 vertices. Tracked 3 of 6 frames; no refused frame.")
    assert frame_text(playback.sequence, 3) == (
        "Frame 3 of 0-5: load 100 %, force (0.00, -2.00, 0.00) N, 8 observed points")


def test_check_frame_takes_whole_numbers_in_the_sequence_only():
    assert [check_frame(v, FRAMES) for v in (0, 5, 3.0, np.int64(2))] == [0, 5, 3, 2]
    for value, words in ((-1, "outside the sequence's frames 0-5"), (6, "frame 6 is outside"),
                         (2.5, "not a whole number"), (float("nan"), "not a whole number"),
                         (float("inf"), "not a whole number"), ("3", "is not a number"), (True, "is not a number")):
        with pytest.raises(Refused, match=words):
            check_frame(value, FRAMES)


def test_the_slider_tracks_forward_once_and_shows_kept_frames_back(player):
    viewer, tracker = player
    sequence = viewer.playback.sequence
    assert viewer.index == 0 and tracker.calls == [0] and viewer.updates == 1
    np.testing.assert_allclose(viewer.mesh.vertices, answer_of(0).vertices, atol=1e-6)
    np.testing.assert_allclose(viewer.observed.points, sequence.observed[0], atol=1e-6)
    np.testing.assert_allclose(viewer.truth.points, evenly_spaced(sequence.surface(0), TRUTH_POINTS_SHOWN),
                               atol=1e-6)
    assert viewer.mesh.opacity == SEE_THROUGH  # the ground truth shows

    viewer.frame_slider.value = 3
    assert viewer.index == 3 and tracker.calls == [0, 1, 2, 3]
    np.testing.assert_allclose(viewer.mesh.vertices, answer_of(3).vertices, atol=1e-6)
    assert viewer.status_text.content.endswith("Tracked 4 of 6 frames; refused frames: 2.")
    assert "3 frame(s) tracked now" in viewer.timing_text.content

    viewer.frame_slider.value = EMPTY
    assert not viewer.mesh.visible and not viewer.observed.visible
    assert viewer.status_text.content.startswith("Frame 2 refused: no observed point.")
    viewer.frame_slider.value = 1
    assert viewer.mesh.visible and tracker.calls == [0, 1, 2, 3] and "(kept)" in viewer.timing_text.content
    np.testing.assert_allclose(viewer.mesh.vertices, answer_of(1).vertices, atol=1e-6)

    box_node = viewer.mesh
    viewer.frame_slider.value = SPHERE_FROM  # other faces: the mesh node is made anew
    assert viewer.mesh is not box_node and len(viewer.mesh.faces) == len(answer_of(SPHERE_FROM).faces)
    np.testing.assert_allclose(viewer.mesh.vertices, answer_of(SPHERE_FROM).vertices, atol=1e-6)
    assert viewer.mesh.opacity == SEE_THROUGH

    viewer.truth_checkbox.value = False
    assert not viewer.truth.visible and viewer.mesh.opacity is None


def test_a_page_cannot_send_a_frame_outside_the_sequence(player):
    viewer, tracker = player
    viewer.frame_slider.value = 1
    updates = viewer.updates
    viewer.frame_slider.max = 1000  # a page rewriting the slider's bounds
    viewer.frame_slider.value = 999
    assert viewer.status_text.content == ("Refused: frame 999 is outside the sequence's frames 0-5; frame 1 "
                                          "stays shown.")
    assert viewer.index == 1 and viewer.frame_slider.value == 1 and viewer.frame_slider.max == FRAMES - 1
    assert tracker.calls == [0, 1] and viewer.updates == updates


def test_play_goes_on_past_a_refused_frame_stops_at_the_last_and_pauses(player):
    viewer, tracker = player
    viewer.play()
    assert viewer.playing and viewer.play_button.disabled and not viewer.pause_button.disabled
    wait_until(lambda: not viewer.playing, "play reaching the last frame")
    assert viewer.index == FRAMES - 1 and viewer.frame_slider.value == FRAMES - 1
    assert tracker.calls == list(range(FRAMES))  # every frame once, the refused one included
    assert viewer.status_text.content.endswith("Tracked 6 of 6 frames; refused frames: 2.")
    assert not viewer.play_button.disabled and viewer.pause_button.disabled

    viewer.frame_seconds = 0.5
    viewer.play()  # at the last frame: from frame 0 again
    assert viewer.index == 0
    wait_until(lambda: viewer.index >= 1, "play showing the next frame")
    viewer.pause()
    paused = viewer.index
    time.sleep(1.2)
    assert viewer.index == paused < FRAMES - 1 and not viewer.playing
    assert tracker.calls == list(range(FRAMES))  # kept answers: nothing tracked again


def test_view_refuses_a_bad_sequence_or_the_sliders_options_with_it(tmp_path):
    def refusal(arguments):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["view", "--run", str(tmp_path / "run"), "--port", "0", *arguments])
        message = str(exit_info.value)
        assert "\n" not in message
        return message

    absent = tmp_path / "absent.npz"
    assert refusal(["--sequence", str(absent)]) == f"error: --sequence {absent}: no such file"
    damaged = tmp_path / "damaged.npz"
    damaged.write_bytes(b"not a zip")
    assert refusal(["--sequence", str(damaged)]).startswith(f"error: --sequence {damaged}: unreadable sequence (")
    good = write_sequence(box_sequence(), tmp_path / "box.npz")
    assert refusal(["--sequence", str(good)]) == f"error: --run {tmp_path / 'run'}: no such directory"
    assert refusal(["--sequence", str(good), "--compare", "runs/nearest", "--save-dir", "views"]) == (
        "error: --compare, --save-dir: not used with --sequence (it plays the sequence's own frames); leave it out")
    warning = exposure_warning("0.0.0.0", 8080, None)  # the player saves nothing
    assert "can open the page, drive it; leave --host out" in warning and "save" not in warning
