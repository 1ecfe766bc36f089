"""The lookup: each scene answered with a training scene's ground-truth surface.

For a deformed scene, the training scene of the same object nearest in (force, contact centroid) by
the config's rule (``ssd_jax.retrieval.nearest_by_features``); for a nominal scene, or an object with
no deformed training scene, the object's nominal training scene. The answer is a ``SurfacePoints``
(the kept surface points with their normals), scored like a mesh: the metric draws its fixed number
of points from it with its fixed seed.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ssd_jax import retrieval
from ssd_jax.data import Scene
from ssd_jax.methods import ReconstructionFailure, SurfacePoints, TrainedModel


def answer(model: TrainedModel, object_id: int, deform_id: int | None, force: np.ndarray | None,
           contact: np.ndarray | None) -> SurfacePoints | ReconstructionFailure:
    """The training surface answering (object, force (3,), contact (C, 3)); None for both: nominal."""
    records = model.extras
    row = retrieval.nearest_by_features(records, object_id, force, contact, model.config.rule)
    if isinstance(row, str):
        return ReconstructionFailure(object_id, deform_id, row)
    return SurfacePoints(records.surface[row], records.normals[row])


def reconstruct(model: TrainedModel, scenes: Sequence[Scene]) -> list[SurfacePoints | ReconstructionFailure]:
    """One training surface (or failure) per scene, from its object id, contact points and force."""
    return [answer(model, s.object_id, s.deform_id, None if s.is_nominal else s.force,
                   None if s.is_nominal else s.contact) for s in scenes]


def render(model: TrainedModel, object_id: int, contact: np.ndarray | None,
           force: np.ndarray) -> SurfacePoints | ReconstructionFailure:
    """The answer for one (object, contact, force); no contact or a zero force asks for the nominal shape."""
    nominal = contact is None or not np.any(np.asarray(force) != 0)
    return answer(model, object_id, None, None if nominal else force, None if nominal else contact)
