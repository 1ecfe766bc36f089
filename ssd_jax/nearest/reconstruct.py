"""The lookup: each scene answered with a training scene's ground-truth surface.

For a deformed scene, the training scene of the same object whose
standardised (force, contact centroid) is nearest; for a nominal scene, or an
object with no deformed training scene, the object's nominal training scene.
The answer is a ``SurfacePoints`` (the kept surface points with their
normals), scored like a mesh: the metric draws its fixed number of points
from it with its fixed seed.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ssd_jax.data import Scene
from ssd_jax.data.kept_surface import NOMINAL
from ssd_jax.methods import ReconstructionFailure, SurfacePoints, TrainedModel
from ssd_jax.nearest.loss import feature_distances
from ssd_jax.nearest.model import features
from ssd_jax.nearest.train import Library


def nearest_row(library: Library, object_id: int, force: np.ndarray | None,
                contact: np.ndarray | None) -> int | str:
    """The library row answering (object, force, contact), or the reason there is none.

    ``force``/``contact`` None (a nominal query) asks for the nominal scene; a
    query whose standardised features overflow (a force of 3e38, say) has none.
    """
    of_object = library.object_id == object_id
    if not np.any(of_object):
        return f"object {object_id} has no training scene"
    deformed = of_object & (library.deform_id != NOMINAL)
    if force is not None and np.any(deformed):
        rows = np.flatnonzero(deformed)
        standardise = library.standardiser
        distances = feature_distances(standardise(features(force, contact)), standardise(library.features[rows]))
        if not np.all(np.isfinite(distances)):
            return "the query's standardised (force, contact centroid) is not finite"
        return int(rows[np.argmin(distances)])
    nominal = np.flatnonzero(of_object & (library.deform_id == NOMINAL))
    if len(nominal) == 0:
        return f"object {object_id} has no nominal training scene"
    return int(nominal[0])


def _answer(library: Library, object_id: int, deform_id: int | None, force, contact):
    row = nearest_row(library, object_id, force, contact)
    if isinstance(row, str):
        return ReconstructionFailure(object_id, deform_id, row)
    return SurfacePoints(library.surface[row], library.normals[row])


def reconstruct(model: TrainedModel, scenes: Sequence[Scene]) -> list[SurfacePoints | ReconstructionFailure]:
    """One training surface (or failure) per scene, from its object id, contact points and force."""
    library: Library = model.extras
    return [_answer(library, s.object_id, s.deform_id, None if s.is_nominal else s.force,
                    None if s.is_nominal else s.contact) for s in scenes]


def render(model: TrainedModel, object_id: int, contact: np.ndarray | None,
           force: np.ndarray) -> SurfacePoints | ReconstructionFailure:
    """The answer for one (object, contact, force); no contact or a zero force asks for the nominal shape."""
    nominal = contact is None or not np.any(np.asarray(force) != 0)
    return _answer(model.extras, object_id, None, None if nominal else force, None if nominal else contact)
