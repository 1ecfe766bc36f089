"""Load cases: a contact force pressing a disc-shaped patch on a utensil's blade.

Each object gets ``count`` load cases, generated without solving anything:

* magnitudes: one per stratum of a log-uniform range (stratum i spans
  ``[lo * r^(i/n), lo * r^((i+1)/n)]`` with ``r = hi/lo``, jittered inside its
  stratum's middle), so no two are equal and they cover the range evenly;
  then shuffled;
* directions: mostly normal to the blade (+-y) with a tangential part of
  angle up to ``MAX_TANGENTIAL_ANGLE`` from the normal; exactly half of the
  cases have a positive y component (the *Direction* split) in a shuffled order;
* contact centres: planform parameters (s, t) spread over the outer part of
  the blade, away from its outline. A force with a positive y component
  pushes the blade's bottom face (smallest y) upward, and vice versa.

Deformation ids are unique across objects: object i owns
``count * i ... count * i + count - 1`` (VIRDO's numbering).
"""

from __future__ import annotations

import dataclasses

import numpy as np

MAX_TANGENTIAL_ANGLE = np.deg2rad(35.0)
# Contact centres: |s| up to this, t over this fraction of the blade, measured from its tip end.
CENTRE_MAX_ABS_S = 0.55
CENTRE_BLADE_FRACTION = (0.45, 0.97)


@dataclasses.dataclass(frozen=True)
class LoadCase:
    """One contact force on one object.

    Fields:
      deform_id: the deformation's id, unique across objects.
      force: (3,) float64, the force on the object in newtons (the reaction force of the data).
      centre_st: (s, t) planform parameters of the patch centre (see geometry.Utensil.planform).
    """

    deform_id: int
    force: np.ndarray
    centre_st: tuple[float, float]

    @property
    def pushes_bottom_face(self) -> bool:
        """True when the force points to +y, so it presses the face of smallest y."""
        return bool(self.force[1] > 0)

    @property
    def magnitude(self) -> float:
        return float(np.linalg.norm(self.force))


def stratified_magnitudes(
    count: int, low: float, high: float, rng: np.random.Generator
) -> np.ndarray:
    """(count,) distinct magnitudes, one per log-uniform stratum of [low, high], shuffled."""
    if not 0 < low < high:
        raise ValueError(f"stratified_magnitudes: need 0 < low < high, got {low}, {high}")
    position = (np.arange(count) + rng.uniform(0.1, 0.9, size=count)) / count
    return rng.permutation(low * (high / low) ** position)


def face_directions(count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) unit vectors, +-y with a tangential tilt; exactly count/2 have y > 0."""
    if count % 2:
        raise ValueError(f"face_directions: need an even number of load cases, got {count}")
    signs = rng.permutation(np.repeat([1.0, -1.0], count // 2))
    tilt = MAX_TANGENTIAL_ANGLE * np.sqrt(rng.uniform(size=count))
    azimuth = rng.uniform(0.0, 2.0 * np.pi, size=count)
    return np.stack(
        [np.sin(tilt) * np.cos(azimuth), signs * np.cos(tilt), np.sin(tilt) * np.sin(azimuth)],
        axis=1,
    )


def contact_centres(
    count: int, blade_t_range: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """(count, 2) planform parameters (s, t) of patch centres, stratified along the blade."""
    t_start, t_end = blade_t_range
    lo, hi = CENTRE_BLADE_FRACTION
    along = rng.permutation((np.arange(count) + rng.uniform(size=count)) / count)
    t = t_start + (t_end - t_start) * (lo + (hi - lo) * along)
    s = rng.uniform(-CENTRE_MAX_ABS_S, CENTRE_MAX_ABS_S, size=count)
    return np.stack([s, t], axis=1)


def make_load_cases(
    object_id: int,
    count: int,
    force_range: tuple[float, float],
    blade_t_range: tuple[float, float],
    rng: np.random.Generator,
) -> tuple[LoadCase, ...]:
    """The ``count`` load cases of object ``object_id``, ids ``count*object_id + 0..count-1``."""
    magnitudes = stratified_magnitudes(count, *force_range, rng)
    forces = face_directions(count, rng) * magnitudes[:, None]
    centres = contact_centres(count, blade_t_range, rng)
    return tuple(
        LoadCase(count * object_id + i, forces[i], (float(centres[i, 0]), float(centres[i, 1])))
        for i in range(count)
    )
