"""Tracking: the whole shape of a held object at every frame of a depth stream, from its points and the force.

    tracker = Tracker(model, object_id)              # any registered method's trained model
    for points, force in frames:
        answer = tracker.update(points, force)      # a mesh (SurfacePoints for nearest) or a ReconstructionFailure
    tracker.refused                                  # [(frame, reason)] of the frames it could not use

Each frame is answered from the previous one: the method's part
(``TRACKERS``: ``ssd_jax.<method>.track``, imported by name as the registry
imports a method) keeps a state, such as SSD's or VIRDO's contact code, and
starts the frame's search from it with few steps; the first frame, and a
frame the state explains far worse than the last, start cold. Each method
module exports

    TrackConfig                          its settings (a frozen dataclass with a ``loss``: ssd_jax.robust)
    initial_state(model, object_id, config) -> state     ValueError for an object it cannot track
    step(model, state, force, observed) -> (answer, state)
    tuning_grid() -> {label: TrackConfig}                the settings experiments.tracking chooses among

A bad frame (no point, a non-finite point or force, a force of magnitude
above ``force_limit``, points far outside the data's frame) is refused by its
number: ``update`` returns a ``ReconstructionFailure`` whose reason starts
"frame N:", the state is left as it was and the next frame goes on from it.
An answer with a non-finite coordinate is refused the same way, so one bad
frame never poisons the track.
"""

from __future__ import annotations

import importlib
from types import ModuleType

import numpy as np

from ssd_jax import methods
from ssd_jax.data.scene import MAX_FORCE_NEWTONS
from ssd_jax.methods import ReconstructionFailure, TrainedModel

TRACKERS = {
    "ssd": "ssd_jax.ssd.track",
    "virdo": "ssd_jax.virdo.track",
    "nearest": "ssd_jax.nearest.track",
}
EXPORTS = ("TrackConfig", "initial_state", "step", "tuning_grid")
REFUSED_REACH = 1.0  # observed points this far (normalised units) past the frame [-1, 1]^3 refuse the frame
FORCE_LIMIT_FACTOR = 2.0  # force_limit_of: frames may carry up to this times the largest training |force|


def tracker_module(method: str) -> ModuleType:
    """The tracking part of ``method``, checked against the exports above."""
    if method not in TRACKERS:
        raise ValueError(f"no tracker for method {method!r}; trackers: {', '.join(TRACKERS)}")
    module = importlib.import_module(TRACKERS[method])
    missing = [name for name in EXPORTS if not hasattr(module, name)]
    if missing:
        raise TypeError(f"{TRACKERS[method]} does not export {', '.join(missing)}")
    return module


def force_limit_of(ranges: dict, object_id: int) -> float | None:
    """FORCE_LIMIT_FACTOR times the largest |force| of the object's deformed training scenes
    (``ranges``: ``methods.training_range``'s document), or None where it has none."""
    entry = ranges.get(str(object_id), {})
    return FORCE_LIMIT_FACTOR * entry["force_norm"][1] if "force_norm" in entry else None


def frame_problem(observed, force, force_limit: float) -> str | None:
    """Why a frame's observed points (N, 3) and force (3,) cannot be tracked from, or None."""
    force = np.asarray(force, np.float64)
    observed = np.asarray(observed, np.float64)
    if force.shape != (3,) or not np.all(np.isfinite(force)):
        return f"the force must be 3 finite numbers, got {np.ravel(force).tolist()!r}"
    magnitude = float(np.linalg.norm(force))
    if magnitude > force_limit:
        return f"|force| = {magnitude:.4g} N is outside the range [0, {force_limit:.4g}] N"
    if observed.ndim != 2 or observed.shape[1] != 3:
        return f"observed points must be an (N, 3) array, got shape {observed.shape}"
    if len(observed) == 0:
        return "no observed point"
    bad = int(np.sum(~np.all(np.isfinite(observed), axis=1)))
    if bad:
        return f"{bad} of {len(observed)} observed points have a non-finite coordinate"
    reach = methods.outside_frame(observed)
    if reach > REFUSED_REACH:
        return f"observed points reach {reach:.3g} past the frame [-1, 1]^3 (other units?)"
    return None


class Tracker:
    """Tracks one object of a trained model frame by frame (the module docstring).

    Args:
      model: a trained model of a method in ``TRACKERS``.
      object_id: the tracked object.
      config: the method's ``TrackConfig`` (None: its defaults).
      force_limit: the largest |force| (newtons) a frame may carry; None: the data's limit.
    """

    def __init__(self, model: TrainedModel, object_id: int, config=None, force_limit: float | None = None):
        self.module = tracker_module(model.method)
        self.model = model
        self.object_id = int(object_id)
        self.config = self.module.TrackConfig() if config is None else config
        self.force_limit = MAX_FORCE_NEWTONS if force_limit is None else float(force_limit)
        if not self.force_limit > 0:
            raise ValueError(f"force_limit must be > 0 N, got {force_limit!r}")
        self.state = self.module.initial_state(model, self.object_id, self.config)
        self.frame = 0
        self.refused: list[tuple[int, str]] = []

    def update(self, observed, force):
        """The shape at the next frame from its observed points (N, 3) and force (3,), or a
        ``ReconstructionFailure`` naming the frame (the state then stays as it was)."""
        frame, self.frame = self.frame, self.frame + 1
        problem = frame_problem(observed, force, self.force_limit)
        if problem is None:
            answer, state = self.module.step(self.model, self.state, np.asarray(force, np.float32),
                                             np.asarray(observed, np.float32))
            answer = methods.finite_or_failure(answer, self.object_id, None)
            if not isinstance(answer, ReconstructionFailure):
                self.state = state
                return answer
            problem = answer.reason
        self.refused.append((frame, problem))
        return ReconstructionFailure(self.object_id, None, f"frame {frame}: {problem}")
