"""Hand-built datasets for tests: spheres whose radius and centre shift with the force, and planes.

Every field is exact: a sphere of centre c and radius r has sdf(x) = |x-c| - r
and closest point c + r (x-c)/|x-c|, so tests have an analytic reference.
"""

from __future__ import annotations

import numpy as np

from ssd_jax.data import Dataset, Scene


def sphere_points(rng: np.random.Generator, count: int) -> np.ndarray:
    """(count, 3) unit vectors, uniform on the sphere."""
    v = rng.normal(size=(count, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def make_sphere_scene(
    object_id: int,
    deform_id: int | None,
    force: np.ndarray,
    rng: np.random.Generator,
    num_surface: int = 64,
    num_off: int = 64,
) -> Scene:
    """A sphere scene whose centre moves by 0.05*force and whose radius grows with object_id."""
    radius = 0.4 + 0.1 * object_id
    centre = 0.05 * np.asarray(force, dtype=np.float64)
    on = centre + radius * sphere_points(rng, num_surface)
    off = rng.uniform(-0.9, 0.9, size=(num_off, 3))
    rel = off - centre
    dist = np.linalg.norm(rel, axis=1)
    points = np.concatenate([on, off])
    sdf = np.concatenate([np.zeros(num_surface), dist - radius])
    closest = np.concatenate([on, centre + radius * rel / dist[:, None]])
    normals = (closest - centre) / radius
    contact = np.zeros((0, 3)) if deform_id is None else on[:5]
    return Scene(
        object_id=object_id,
        deform_id=deform_id,
        points=points,
        sdf=sdf,
        normals=normals,
        closest=closest,
        surface=centre + radius * sphere_points(rng, 2 * num_surface),
        contact=contact,
        force=force,
        scale=0.1,
    )


def make_forces(num_deformations: int, rng: np.random.Generator) -> np.ndarray:
    """(k, 3) forces with distinct magnitudes and alternating sign of the y component."""
    directions = sphere_points(rng, num_deformations)
    directions[:, 1] = np.abs(directions[:, 1]) * np.where(np.arange(num_deformations) % 2, -1, 1)
    magnitudes = np.linspace(0.5, 3.0, num_deformations)
    return directions * magnitudes[:, None]


def make_dataset(num_objects: int = 3, num_deformations: int = 6, seed: int = 0) -> Dataset:
    """``num_objects`` spheres, each nominal + ``num_deformations`` forces; ids unique across objects."""
    rng = np.random.default_rng(seed)
    scenes = []
    for obj in range(num_objects):
        scenes.append(make_sphere_scene(obj, None, np.zeros(3), rng))
        for j, force in enumerate(make_forces(num_deformations, rng)):
            scenes.append(make_sphere_scene(obj, obj * num_deformations + j, force, rng))
    return Dataset(tuple(scenes), tuple(f"sphere{i}" for i in range(num_objects)))


def plane_points(height: float, count: int = 300) -> np.ndarray:
    """(count, 3) float32 points of the plane z = height, x and y uniform in [-0.4, 0.4]."""
    xy = np.random.default_rng(1).uniform(-0.4, 0.4, (count, 2))
    return np.column_stack([xy, np.full(count, height)]).astype(np.float32)


def plane_scene(object_id: int, deform_id: int | None, height: float) -> Scene:
    """The plane z = height as a scene: points above and below it, their closest points, its surface."""
    rng = np.random.default_rng(object_id * 10 + (deform_id or 0))
    xy = rng.uniform(-0.4, 0.4, (400, 2))
    z = np.concatenate([np.full(100, height), height + rng.uniform(-0.3, 0.3, 300)])
    points = np.column_stack([xy, z])
    nominal = deform_id is None
    return Scene(object_id=object_id, deform_id=deform_id, points=points, sdf=z - height,
                 normals=np.tile([0.0, 0.0, 1.0], (400, 1)), closest=np.column_stack([xy, np.full(400, height)]),
                 surface=plane_points(height, 500), contact=np.zeros((0, 3)) if nominal else points[:5],
                 force=np.zeros(3) if nominal else np.array([1.0, 0.0, 0.0]), scale=1.0)
