"""A fixed draw of a scene's ground-truth surface points with their normals, as the methods that
answer with a remembered training surface keep it (the ``nearest`` lookup, SSD's scene memory).

    points, normals = kept_surface(scene, count=10_000, seed=0)   # (count, 3) float32 each
    rows = kept_rows(scenes, count=10_000, seed=0)    # every scene's ids and kept points, stacked
    arrays = read_arrays(path, KEPT_ROW_FIELDS)       # such rows read back from an .npz, checked

The draw depends on (seed, object id, deform id) only, so two methods keeping the same scene with
the same seed keep the same points.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ssd_jax.data.checked_npz import INTEGER, REAL, ArraySpec
from ssd_jax.data.scene import Scene

NOMINAL = -1  # deform id of a nominal scene in kept rows
KEPT_ROW_FIELDS = {  # kept_rows' arrays as a file must hold them (ssd_jax.data.checked_npz.read_arrays)
    "object_id": ArraySpec(INTEGER, ("n",), minimum=0),
    "deform_id": ArraySpec(INTEGER, ("n",), minimum=NOMINAL),
    "surface": ArraySpec(REAL, ("n", "P", 3)),
    "normals": ArraySpec(REAL, ("n", "P", 3)),
}


def kept_surface(scene: Scene, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points of the scene's surface cloud (drawn by ``seed``) and their normals,
    each the normal of its nearest on-surface query point."""
    rng = np.random.default_rng([seed, scene.object_id, 0 if scene.deform_id is None else scene.deform_id + 1])
    rows = rng.choice(len(scene.surface), count, replace=len(scene.surface) < count)
    points = scene.surface[rows]
    on = scene.on_surface
    _, nearest = cKDTree(scene.points[on]).query(points)
    return points.astype(np.float32), scene.normals[on][nearest].astype(np.float32)


def kept_rows(scenes: Sequence[Scene], count: int, seed: int) -> dict[str, np.ndarray]:
    """The scenes' ids and kept surfaces as arrays: object_id (n,) and deform_id (n,) int64 (NOMINAL
    for a nominal scene), surface and normals (n, count, 3) float32."""
    kept = [kept_surface(scene, count, seed) for scene in scenes]
    return {
        "object_id": np.array([s.object_id for s in scenes], np.int64),
        "deform_id": np.array([NOMINAL if s.is_nominal else s.deform_id for s in scenes], np.int64),
        "surface": np.stack([points for points, _ in kept]),
        "normals": np.stack([normals for _, normals in kept]),
    }
