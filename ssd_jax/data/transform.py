"""Each object's map between its normalised frame and metres: metres = normalised * scale + offset.

    transform = normalising_transform(states_in_metres)     # the paper's normalisation of one object
    normalised = transform.to_normalised(points_in_metres)
    transform = object_transform(dataset, object_id)         # what a dataset records of an object

The normalisation is the simulator's (``ssd_jax.sim.dataset``, step 3): one
per object, over the points of its nominal and every deformed state, the
centre of their bounding box moved to the origin and the largest half-extent
scaled to ``NORMALISED_EXTENT`` (0.9, a margin to the frame [-1, 1]^3).
``scale`` is each scene's ``Scene.scale`` (metres per normalised unit);
``offset`` (3,) is the object's entry of ``Dataset.object_offsets``, the
bounding-box centre in metres, zero where the data records none (the
simulator's data: its metres are then about that centre).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ssd_jax.data.scene import DataError, Dataset

NORMALISED_EXTENT = 0.9


@dataclasses.dataclass(frozen=True)
class ObjectTransform:
    """metres = normalised * scale + offset; ``scale`` > 0 (metres per unit), ``offset`` (3,) metres."""

    scale: float
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_metres(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float64 metres of (N, 3) normalised points."""
        return np.asarray(points, np.float64) * self.scale + np.asarray(self.offset)

    def to_normalised(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float64 normalised coordinates of (N, 3) points in metres."""
        return (np.asarray(points, np.float64) - np.asarray(self.offset)) / self.scale


IDENTITY = ObjectTransform(1.0)


def normalising_transform(points: np.ndarray) -> ObjectTransform:
    """The paper's normalisation of one object from the (N, 3) points (metres) of all its states."""
    points = np.asarray(points, np.float64)
    low, high = points.min(axis=0), points.max(axis=0)
    half_extent = float(0.5 * (high - low).max())
    if not half_extent > 0:
        raise DataError(f"the object's {len(points)} points are one point; no extent to normalise")
    return ObjectTransform(half_extent / NORMALISED_EXTENT, tuple(float(v) for v in 0.5 * (low + high)))


def object_transform(dataset: Dataset, object_id: int) -> ObjectTransform:
    """What ``dataset`` records of object ``object_id``: its scenes' one scale and its offset (zero where
    the dataset records no offsets); DataError where it has no scene or its scenes disagree on scale."""
    scales = sorted({scene.scale for scene in dataset if scene.object_id == object_id})
    if not scales:
        raise DataError(f"object {object_id}: no scene in the dataset, so no transform to metres")
    if len(scales) > 1:
        raise DataError(f"object {object_id}: its scenes have scales from {scales[0]:.6g} to {scales[-1]:.6g} m per "
                        "unit, not one transform to metres")
    offsets = dataset.object_offsets
    offset = tuple(float(v) for v in offsets[object_id]) if len(offsets) else IDENTITY.offset
    return ObjectTransform(scales[0], offset)
