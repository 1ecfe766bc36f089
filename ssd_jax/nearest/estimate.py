"""State estimation with the lookup: the training surface of the object that best fits the observations.

Among the library's scenes of the object (its nominal scene included), the
one whose kept surface is nearest the observed points by one-way Chamfer
(mean squared distance from each observation to that surface, by k-d tree)
answers, as the ``SurfacePoints`` of that scene. The measured force is not
used: the observations pick the scene. A fixed draw of ``OBSERVED_POINTS``
observations (seed 0) enters the fit, which bounds its time.

    answer = estimate(model, object_id, force, observed)   # SurfacePoints or a ReconstructionFailure
"""

from __future__ import annotations

import numpy as np

from ssd_jax.chamfer import one_way_kdtree
from ssd_jax.methods import ReconstructionFailure, SurfacePoints, TrainedModel
from ssd_jax.nearest.train import Library
from ssd_jax.data.partial import checked_observation

OBSERVED_POINTS = 2048  # observations drawn (with replacement) into the fit


def estimate(model: TrainedModel, object_id: int, force, observed) -> SurfacePoints | ReconstructionFailure:
    """The library surface of ``object_id`` that best fits ``observed`` (N, 3); ``force`` (3,) is only checked."""
    checked_observation(force, observed)
    library: Library = model.extras
    rows = np.flatnonzero(library.object_id == object_id)
    if len(rows) == 0:
        return ReconstructionFailure(object_id, None, f"object {object_id} has no training scene")
    observed = np.asarray(observed, np.float64)[np.random.default_rng(0).integers(0, len(observed), OBSERVED_POINTS)]
    best = min(rows, key=lambda row: one_way_kdtree(observed, library.surface[row]))
    return SurfacePoints(library.surface[best], library.normals[best])
