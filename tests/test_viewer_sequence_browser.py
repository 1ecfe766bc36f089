"""``python -m ssd_jax view --sequence`` on the tests' smoke SSD run, and its page in headless Chromium.

The sequence is the simulator's (``ssd_jax.sim.sequence``) of a test scene
of the run's split, 12 frames, with frame 2 emptied (a bad frame), written
and read back as its file. In the page the frame slider is moved with the
keyboard (one step, to the end, back to the start), then Play and Pause are
clicked: play must go on past the refused frame, Pause must hold the shown
frame, and Play again must stop at the last frame. After each step the
server's shown frame, its slider, the observed points and the mesh are
checked against a tracker of its own run over the same frames in order
(the mesh must equal that tracker's mesh of the frame, or be hidden where
it refused the frame), and the page must name the refused frame. The
command serves the page on 127.0.0.1 only, as the viewer does; a sequence
of an object the run has no code for is refused in one line.
"""

from __future__ import annotations

import dataclasses
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ssd_jax.data.sequence import read_sequence, write_sequence
from ssd_jax.sim.sequence import SequenceOptions, simulate_sequences
from ssd_jax.viewer.playback import finite_rows, load_sequence_session
from ssd_jax.viewer.player import serve_sequence
from ssd_jax.viewer.session import ViewError
from tests.test_viewer import REPOSITORY, connects, first_line, listening_addresses, local_addresses, train_viewer_runs
from tests.test_viewer_browser import TIMEOUT_MS, viewer_page, wait_for_update, wait_until

UP, DOWN, EMPTY = 8, 4, 2  # the ramp's frames, and the frame seen as no point
PLAY_SECONDS = 1.0  # between two frames of play: slow enough for a click on Pause to arrive mid-sequence


@pytest.fixture(scope="module")
def sequence_file(tmp_path_factory):
    """(the smoke SSD run, the sequence file of one of its split's test scenes, frame EMPTY emptied)."""
    ssd_run, _, split = train_viewer_runs(tmp_path_factory.getbasetemp())
    scene = split.test.deformed()[0]
    sequence = simulate_sequences("tiny", 0, [scene.key], SequenceOptions(up=UP, down=DOWN, surface_points=1500),
                                  progress=False)[0]
    observed = list(sequence.observed)
    observed[EMPTY] = np.zeros((0, 3), np.float32)
    path = tmp_path_factory.mktemp("sequence") / "sequence.npz"
    return ssd_run, write_sequence(dataclasses.replace(sequence, observed=tuple(observed)), path)


@pytest.fixture(scope="module")
def player(sequence_file):
    shown = serve_sequence(load_sequence_session(*sequence_file), "127.0.0.1", 0, frame_seconds=PLAY_SECONDS)
    yield shown
    shown.stop()


@pytest.fixture(scope="module")
def expected(sequence_file):
    """Every frame's answer from a tracker of its own, over the same frames in order."""
    session = load_sequence_session(*sequence_file)
    return [session.tracker.update(points, force)
            for points, force in zip(session.sequence.observed, session.sequence.force)]


def assert_shows(player, expected, index: int) -> None:
    """The server shows frame ``index``: its slider, observed points, and the tracker's mesh (hidden if refused)."""
    assert player.index == index and player.frame_slider.value == index
    np.testing.assert_allclose(player.observed.points, finite_rows(player.playback.sequence.observed[index]))
    if index == EMPTY:
        assert not player.mesh.visible and not player.observed.visible
        return
    assert player.mesh.visible and expected[index].is_watertight
    np.testing.assert_allclose(player.mesh.vertices, expected[index].vertices, atol=1e-5)


def click(page, name: str) -> None:
    page.get_by_role("button", name=name).click()


def test_the_page_plays_the_sequence_with_its_slider_play_and_pause(player, expected):
    last = UP + DOWN - 1
    assert [frame for frame, answer in enumerate(expected) if not hasattr(answer, "vertices")] == [EMPTY]
    with viewer_page(player) as page:
        first = np.array(player.mesh.vertices)
        assert_shows(player, expected, 0)
        slider = page.get_by_role("slider").first
        assert slider.get_attribute("aria-valuemax") == str(last)
        slider.focus()
        update = player.updates + 1
        page.keyboard.press("ArrowRight")
        wait_for_update(page, update)
        assert_shows(player, expected, 1)
        assert np.abs(np.array(player.mesh.vertices) - first).max() > 1e-4, "the mesh did not change"

        page.keyboard.press("End")
        wait_until(lambda: player.index == last, "the server showing the last frame")
        assert_shows(player, expected, last)
        assert player.playback.tracker.frame == last + 1  # every frame tracked, in order
        page.get_by_text(f"Tracked {last + 1} of {last + 1} frames; refused frames: {EMPTY}.").wait_for(
            timeout=TIMEOUT_MS)
        page.keyboard.press("Home")
        wait_until(lambda: player.index == 0, "the server showing frame 0")
        assert_shows(player, expected, 0)
        assert player.playback.tracker.frame == last + 1  # shown from the kept answers

        click(page, "Play")
        wait_until(lambda: player.index > EMPTY, "play going on past the refused frame")
        click(page, "Pause")
        wait_until(lambda: not player.playing, "the server pausing")
        paused = player.index
        time.sleep(2.5 * PLAY_SECONDS)
        assert player.index == paused < last, "play went on after Pause"
        assert_shows(player, expected, paused)
        page.wait_for_function("v => document.querySelector('[role=slider]').getAttribute('aria-valuenow') == v",
                               arg=str(paused), timeout=TIMEOUT_MS)

        click(page, "Play")
        wait_until(lambda: player.index == last and not player.playing, "play stopping at the last frame")
        assert_shows(player, expected, last)
        wait_for_update(page, player.updates)
        assert player.playback.tracker.frame == last + 1


def test_a_sequence_of_an_object_the_run_has_no_code_for_is_refused(sequence_file, tmp_path):
    run, path = sequence_file
    other = write_sequence(dataclasses.replace(read_sequence(path), object_id=7), tmp_path / "object7.npz")
    with pytest.raises(ViewError, match=re.escape(f"--sequence {other}: --run {run} cannot track it (object 7 "
                                                  "has no trained code")):
        load_sequence_session(run, other)


def test_view_with_a_sequence_listens_on_127_0_0_1_only_by_default(sequence_file):
    run, path = sequence_file
    others = local_addresses() - {"127.0.0.1"}
    command = [sys.executable, "-m", "ssd_jax", "view", "--run", str(run), "--sequence", str(path), "--port", "0"]
    process = subprocess.Popen(command, cwd=REPOSITORY, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = first_line(process.stdout, 240, r"SSD viewer: http://")
        assert re.match(rf"SSD viewer: http://127\.0\.0\.1:\d+ \(run {re.escape(str(run))}, sequence "
                        rf"{re.escape(str(path))}: object \d+, {UP + DOWN} frames\)", line), line
        port = int(re.search(r":(\d+) ", line).group(1))
        assert listening_addresses(process.pid) == {("127.0.0.1", port)}
        assert connects("127.0.0.1", port)
        assert not any(connects(address, port) for address in others), others
    finally:
        process.send_signal(signal.SIGINT)
        _, errors = process.communicate(timeout=60)
    assert process.returncode == 0 and "warning" not in errors.lower()
