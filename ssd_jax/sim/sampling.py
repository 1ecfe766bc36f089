"""Query points on and around a closed triangle mesh, with exact signed distance and closest point.

VIRDO-style sampling of one shape (all in normalised coordinates):

* on-surface points, uniform by area, with the normal of their triangle;
  their signed distance is exactly 0 and their closest point is themselves;
* off-surface points: surface samples pushed along Gaussian noise of a few
  scales (near the surface) and points uniform in the cube [-1, 1]^3, with
  the exact signed distance (negative inside) and the exact closest point on
  the mesh from libigl's AABB tree (``igl.signed_distance``, sign from the
  pseudo-normal, valid for the closed, outward-oriented meshes used here).
  Their normal is the distance field's gradient, sign(d) (x - p*) / |x - p*|.
"""

from __future__ import annotations

import dataclasses

import igl
import numpy as np

# Off-surface points closer than this to the surface (normalised units) are dropped,
# so sdf == 0 marks exactly the on-surface points.
MIN_OFF_SURFACE_DISTANCE = 1e-5


@dataclasses.dataclass(frozen=True)
class QueryPoints:
    """Query points of one shape, on-surface points first.

    Fields (M = on + off points):
      points: (M, 3) float64; sdf: (M,) float64; normals: (M, 3) float64;
      closest: (M, 3) float64; face: (M,) int64, the triangle each point's
      closest point lies on.
    """

    points: np.ndarray
    sdf: np.ndarray
    normals: np.ndarray
    closest: np.ndarray
    face: np.ndarray


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) areas of the triangles ``faces`` (F, 3) over ``vertices`` (V, 3)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals, right-handed in each face's vertex order (outward here)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    return normal / np.linalg.norm(normal, axis=1, keepdims=True)


def sample_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    count: int,
    rng: np.random.Generator,
    face_subset: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniform by area on the mesh (or on ``face_subset`` of its faces).

    Returns:
      points (count, 3) float64 and the face index (count,) int64 of each.
    """
    candidates = np.arange(len(faces)) if face_subset is None else np.asarray(face_subset)
    areas = triangle_areas(vertices, faces[candidates])
    cumulative = np.cumsum(areas)
    chosen = candidates[
        np.minimum(
            np.searchsorted(cumulative, rng.uniform(0, cumulative[-1], count)), len(areas) - 1
        )
    ]
    root = np.sqrt(rng.uniform(size=count))
    second = rng.uniform(size=count)
    weights = np.stack([1.0 - root, root * (1.0 - second), root * second], axis=1)
    points = np.einsum("nk,nkd->nd", weights, vertices[faces[chosen]])
    return points, chosen


def signed_distance(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact signed distance (n,), closest face (n,) and closest point (n, 3) of points (n, 3)."""
    distance, face, closest, _ = igl.signed_distance(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64),
    )
    return distance, face, closest


def sample_query_points(
    vertices: np.ndarray,
    faces: np.ndarray,
    num_on_surface: int,
    num_near: int,
    num_uniform: int,
    near_sigmas: tuple[float, ...],
    rng: np.random.Generator,
) -> QueryPoints:
    """On-surface points, then near-surface and cube-uniform off-surface points, of one shape.

    Args:
      vertices, faces: a closed, outward-oriented triangle mesh inside [-1, 1]^3.
      num_on_surface, num_near, num_uniform: point counts of each kind.
      near_sigmas: standard deviations of the near-surface noise, used in equal shares.
      rng: the random stream.
    """
    on_points, on_face = sample_surface(vertices, faces, num_on_surface, rng)
    on_normals = face_normals(vertices, faces)[on_face]

    oversampled = int(1.05 * num_near) + 8
    near_points, _ = sample_surface(vertices, faces, oversampled, rng)
    sigma = np.asarray(near_sigmas, dtype=np.float64)[np.arange(oversampled) % len(near_sigmas)]
    near_points = np.clip(
        near_points + sigma[:, None] * rng.normal(size=(oversampled, 3)), -1.0, 1.0
    )
    uniform_points = rng.uniform(-1.0, 1.0, size=(int(1.05 * num_uniform) + 8, 3))

    chosen = []
    for candidates, wanted in ((near_points, num_near), (uniform_points, num_uniform)):
        distance, face, closest = signed_distance(candidates, vertices, faces)
        keep = np.flatnonzero(np.abs(distance) >= MIN_OFF_SURFACE_DISTANCE)[:wanted]
        if len(keep) < wanted:
            raise RuntimeError(
                f"sample_query_points: only {len(keep)} of {wanted} off-surface points"
            )
        chosen.append((candidates[keep], distance[keep], face[keep], closest[keep]))
    off_points, off_sdf, off_face, off_closest = (np.concatenate(parts) for parts in zip(*chosen))
    offset = off_points - off_closest
    off_normals = np.sign(off_sdf)[:, None] * offset / np.linalg.norm(offset, axis=1, keepdims=True)
    return QueryPoints(
        points=np.concatenate([on_points, off_points]),
        sdf=np.concatenate([np.zeros(num_on_surface), off_sdf]),
        normals=np.concatenate([on_normals, off_normals]),
        closest=np.concatenate([on_points, off_closest]),
        face=np.concatenate([on_face, off_face]).astype(np.int64),
    )
