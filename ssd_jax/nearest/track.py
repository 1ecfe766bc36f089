"""The lookup's tracker: every frame retrieves again, the training surface that best fits its observations.

The lookup has no code to carry: each frame is answered as its state
estimate answers (``ssd_jax.nearest.estimate``), the record of the object
whose kept surface is nearest the frame's observations, the measured force
breaking near-ties, but by the config's robust one-way term
(``ssd_jax.robust.robust_best_fit``), so stray points are held back. Its
answer is that scene's ``SurfacePoints``, not a mesh.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ssd_jax import retrieval
from ssd_jax.methods import SurfacePoints, TrainedModel
from ssd_jax.robust import CANDIDATES, RobustLoss, robust_best_fit


@dataclasses.dataclass(frozen=True)
class TrackConfig:
    """Settings of the lookup's tracker."""

    loss: RobustLoss = RobustLoss("mean")
    observed_points: int = retrieval.OBSERVED_POINTS  # observations drawn into a frame's fits
    seed: int = 0  # their draw

    def __post_init__(self):
        if not isinstance(self.observed_points, int) or self.observed_points < 1:
            raise ValueError(f"TrackConfig.observed_points must be a positive integer, got {self.observed_points!r}")


@dataclasses.dataclass(frozen=True)
class State:
    """What the lookup needs each frame: the object and the settings."""

    object_id: int
    config: TrackConfig


def initial_state(model: TrainedModel, object_id: int, config: TrackConfig) -> State:
    """The lookup's state; ValueError for an object of which the records hold no scene."""
    if not np.any(model.extras.object_id == object_id):
        raise ValueError(f"object {object_id} has no training scene in the lookup's records")
    return State(object_id, config)


def step(model: TrainedModel, state: State, force: np.ndarray,
         observed: np.ndarray) -> tuple[SurfacePoints, State]:
    """(the frame's retrieved surface, the same state) from checked observations (N, 3) and force (3,)."""
    records, config = model.extras, state.config
    row = robust_best_fit(records, state.object_id, observed, force, config.loss, model.config.fit_tolerance,
                          config.observed_points, config.seed)
    return SurfacePoints(records.surface[row], records.normals[row]), state


def tuning_grid() -> dict[str, TrackConfig]:
    """The settings ``experiments.tracking`` chooses among on training sequences: each robust loss."""
    return {loss.label: TrackConfig(loss=loss) for loss in CANDIDATES}
