"""State estimation with the lookup: the training surface of the object that best fits the observations.

Among the records' scenes of the object (its nominal scene included), the one whose kept surface is
nearest the observed points by one-way Chamfer answers, the measured force breaking near-ties of fit
within the config's ``fit_tolerance`` (``ssd_jax.retrieval.best_fit``), as the ``SurfacePoints`` of
that scene.

    answer = estimate(model, object_id, force, observed)   # SurfacePoints or a ReconstructionFailure
"""

from __future__ import annotations

from ssd_jax import retrieval
from ssd_jax.data.partial import checked_observation
from ssd_jax.methods import ReconstructionFailure, SurfacePoints, TrainedModel

STRATEGIES = {"best_fit": "retrieval alone: the best one-way fit, the measured force breaking near-ties"}


def estimate(model: TrainedModel, object_id: int, force, observed,
             strategy: str = "best_fit") -> SurfacePoints | ReconstructionFailure:
    """The training surface of ``object_id`` that best fits ``observed`` (N, 3) under ``force`` (3,)."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown nearest estimate strategy {strategy!r}; choose from {', '.join(STRATEGIES)}")
    force, observed = checked_observation(force, observed)
    records = model.extras
    row = retrieval.best_fit(records, object_id, observed, force, model.config.fit_tolerance)
    if row is None:
        return ReconstructionFailure(object_id, None, f"object {object_id} has no training scene")
    return SurfacePoints(records.surface[row], records.normals[row])
