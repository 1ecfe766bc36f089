"""Playing a tracking sequence, without any GUI: the sequence, its tracker, and every frame's answer kept.

    session = load_sequence_session("runs/ssd", "seq.npz")     # the SSD run, the sequence, a fresh Tracker
    session = load_sequence_session("runs/ssd", "seq_in_metres.npz", units="metric")
    playback = Playback(session.sequence, session.tracker)
    shown = playback.frame(12)       # tracks frames 0-12 in order (those not tracked yet), keeps each answer
    shown = playback.frame(3)        # kept: no tracking
    next_frame(12, len(playback))    # 13; None after the last frame

The tracker (``ssd_jax.track.Tracker``) is warm-started from frame to frame,
so frames are tracked in order, each once: asking for a frame past the
tracked ones tracks every frame up to it, asking for an earlier one returns
its kept answer. A bad frame (no point, a non-finite value, a force outside
the range) is kept as the tracker's ``ReconstructionFailure`` ("frame N:
...") and the frames after it are tracked from the state before it, as the
tracker does.

With ``units="metric"`` the sequence file's lengths are metres in the
object's frame: the session maps the sequence into the normalised frame by
the transform the run's data records of the object (``ssd_jax.units``),
tracks it there, and keeps that ``transform`` for the page to show the
frames in metres.

``load_sequence_session`` raises ``ViewError`` with one line naming the
option and file at fault: a sequence file that is missing or refused by its
reader, a run that is not a readable SSD run, a sequence of an object the
run has no code for.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import trimesh

from ssd_jax.data import DataError
from ssd_jax.data.sequence import FrameSequence, read_sequence
from ssd_jax.data.transform import IDENTITY, ObjectTransform
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from ssd_jax.track import Tracker, force_limit_of
from ssd_jax.units import NORMALISED, sequence_to_normalised
from ssd_jax.viewer.session import ViewError, dataset_path, load_ssd_run, read_dataset, shown_transforms


@dataclasses.dataclass(frozen=True)
class SequenceSession:
    """What a sequence view reads from disk, once, and the tracker that follows it."""

    model: TrainedModel  # the SSD run
    sequence: FrameSequence  # in the normalised frame
    tracker: Tracker  # fresh: no frame tracked yet
    run_dir: Path
    sequence_path: Path
    transform: ObjectTransform = IDENTITY  # the normalised frame to the shown units (metres for metric)


@dataclasses.dataclass(frozen=True)
class TrackedFrame:
    """One frame's answer: the tracker's mesh or its refusal, and the seconds the tracker took."""

    index: int
    answer: trimesh.Trimesh | ReconstructionFailure
    seconds: float

    @property
    def refused(self) -> bool:
        return isinstance(self.answer, ReconstructionFailure)


def load_sequence_session(run: str | Path, sequence_file: str | Path, units: str = NORMALISED) -> SequenceSession:
    """Reads the SSD run and the sequence (lengths in ``units``) and starts a tracker of the sequence's
    object, frames carrying up to the run's force limit of it (``ssd_jax.track.force_limit_of``);
    ViewError if any is unusable."""
    path = Path(sequence_file)
    if not path.is_file():
        raise ViewError(f"--sequence {path}: no such file")
    try:
        sequence = read_sequence(path)
    except (DataError, OSError) as error:
        raise ViewError(f"--sequence {path}: unreadable sequence ({str(error).splitlines()[0]})") from None
    run_dir, record, model = load_ssd_run(run)
    transform = IDENTITY
    if units != NORMALISED:
        data_path, data_source = dataset_path(None, record, run_dir)
        transforms = shown_transforms(units, read_dataset(data_path, data_source), data_path,
                                      [sequence.object_id], data_source)
        transform = transforms[sequence.object_id]
    sequence = sequence_to_normalised(sequence, transform)
    limit = force_limit_of((record or {}).get("training_range") or {}, sequence.object_id)
    try:
        tracker = Tracker(model, sequence.object_id, force_limit=limit)
    except ValueError as error:
        raise ViewError(f"--sequence {path}: --run {run_dir} cannot track it ({error})") from None
    return SequenceSession(model, sequence, tracker, run_dir, path, transform)


class Playback:
    """A sequence's frames, tracked in order once by ``tracker`` (anything with ``update(observed, force)``,
    as ``ssd_jax.track.Tracker``, fresh), each frame's answer kept."""

    def __init__(self, sequence: FrameSequence, tracker):
        self.sequence = sequence
        self.tracker = tracker
        self.tracked: list[TrackedFrame] = []  # frames 0 .. len - 1, in order

    def __len__(self) -> int:
        return len(self.sequence)

    def frame(self, index: int) -> TrackedFrame:
        """Frame ``index`` (0 <= index < len), tracking the frames up to it that are not tracked yet."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} is outside the sequence's frames 0-{len(self) - 1}")
        while len(self.tracked) <= index:
            frame = len(self.tracked)
            start = time.perf_counter()
            answer = self.tracker.update(self.sequence.observed[frame], self.sequence.force[frame])
            self.tracked.append(TrackedFrame(frame, answer, time.perf_counter() - start))
        return self.tracked[index]

    def refused_frames(self) -> list[int]:
        """The numbers of the tracked frames the tracker refused, ascending."""
        return [frame.index for frame in self.tracked if frame.refused]


def next_frame(index: int, count: int) -> int | None:
    """The frame that play shows after ``index`` of ``count`` frames, or None after the last."""
    return index + 1 if index + 1 < count else None


def finite_rows(points: np.ndarray) -> np.ndarray:
    """(K, 3) float32: the rows of ``points`` (N, 3) whose every coordinate is finite (what can be drawn)."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    return points[np.all(np.isfinite(points), axis=1)]


def frame_text(sequence: FrameSequence, index: int) -> str:
    """'Frame 3 of 0-44: load 13 %, force (0.10, -2.00, 0.30) N, 812 observed points'."""
    force = ", ".join(f"{v:.2f}" for v in sequence.force[index])
    return (f"Frame {index} of 0-{len(sequence) - 1}: load {100 * float(sequence.fraction[index]):.0f} %, "
            f"force ({force}) N, {len(sequence.observed[index])} observed points")


def status_line(shown: TrackedFrame, tracked: int, count: int, refused: list[int]) -> str:
    """The shown frame's answer (a mesh, or why it was refused) and the track so far: how many of the
    ``count`` frames are tracked and the ``refused`` frames' numbers."""
    if shown.refused:
        reason = shown.answer.reason.removeprefix(f"frame {shown.index}: ")
        answer = f"Frame {shown.index} refused: {reason}."
    else:
        answer = f"Frame {shown.index}: the tracked mesh, {len(shown.answer.vertices)} vertices."
    bad = f"refused frames: {', '.join(map(str, refused))}" if refused else "no refused frame"
    return f"{answer} Tracked {tracked} of {count} frames; {bad}."
