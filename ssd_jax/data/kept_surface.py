"""A fixed draw of a scene's ground-truth surface points with their normals, as the methods that
answer with a remembered training surface keep it (the ``nearest`` lookup, SSD's scene memory).

    points, normals = kept_surface(scene, count=10_000, seed=0)   # (count, 3) float32 each

The draw depends on (seed, object id, deform id) only, so two methods keeping the same scene with
the same seed keep the same points.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ssd_jax.data.scene import Scene


def kept_surface(scene: Scene, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points of the scene's surface cloud (drawn by ``seed``) and their normals,
    each the normal of its nearest on-surface query point."""
    rng = np.random.default_rng([seed, scene.object_id, 0 if scene.deform_id is None else scene.deform_id + 1])
    rows = rng.choice(len(scene.surface), count, replace=len(scene.surface) < count)
    points = scene.surface[rows]
    on = scene.on_surface
    _, nearest = cKDTree(scene.points[on]).query(points)
    return points.astype(np.float32), scene.normals[on][nearest].astype(np.float32)
