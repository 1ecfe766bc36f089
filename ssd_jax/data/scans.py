"""One scanned surface: a closed triangle mesh or a point cloud with normals, read with its file checked,
and sampled into a scene's query points as the simulator samples its own shapes.

    surface = read_surface("press_03.stl")            # Surface: vertices, and faces or normals
    query, dense = sample_scan(surface, Sampling(), rng)   # in the normalised frame

Files: a mesh as PLY, OBJ or STL (read by trimesh, duplicate vertices merged),
or a point cloud as a PLY with vertex properties ``nx``, ``ny``, ``nz`` and no
faces. At most ``MAX_SURFACE_FILE_BYTES``; a PLY's header is checked against
the bytes it holds before trimesh reads it (``ssd_jax.data.ply``), so a small
file declaring 2 GB of vertices is refused, not allocated. A mesh must be
closed (every edge shared by two faces) and consistently wound, since its
signed distance is otherwise undefined; one wound inward is turned outward.
A cloud must be non-empty, its normals non-zero.

Sampling (``Sampling``, counts per scene; defaults: the simulator's ``paper``
preset): a mesh goes through ``ssd_jax.sim.sampling`` unchanged: on-surface
points by area with their face normals, near-surface points with Gaussian
offsets, points uniform in [-1, 1]^3, the exact signed distance and closest
point from libigl, and a dense ``surface`` cloud. A point cloud has no exact
distance: its on-surface points and dense cloud are drawn from its points,
and an off-surface point's closest point is its nearest cloud point (a k-d
tree), its signed distance that distance signed by the nearest point's normal,
exact up to the cloud's spacing.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ssd_jax.data.ply import read_ply_header, read_ply_vertices
from ssd_jax.data.scene import DataError
from ssd_jax.sim.sampling import MIN_OFF_SURFACE_DISTANCE, QueryPoints, sample_query_points, sample_surface

MESH_SUFFIXES = (".ply", ".obj", ".stl")
MAX_SURFACE_FILE_BYTES = 1 << 30
NORMAL_PROPERTIES = ("x", "y", "z", "nx", "ny", "nz")


@dataclasses.dataclass(frozen=True)
class Sampling:
    """Points per scene of each kind (``ssd_jax.sim.dataset.Preset``'s meaning), normalised units."""

    on_surface: int = 7000
    near: int = 8000
    uniform: int = 6000
    surface: int = 25000
    near_sigmas: tuple[float, ...] = (0.005, 0.02, 0.08)


@dataclasses.dataclass(frozen=True)
class Surface:
    """A scanned surface: ``vertices`` (V, 3) float64 and either ``faces`` (F, 3) int64 of a closed,
    outward-wound mesh or unit ``normals`` (V, 3) float64 of a point cloud (the other None)."""

    vertices: np.ndarray
    faces: np.ndarray | None = None
    normals: np.ndarray | None = None

    def mapped(self, rotation: np.ndarray, translation: np.ndarray, factor: float) -> "Surface":
        """The surface with every point x moved to (x @ rotation.T + translation) * factor and its normals
        rotated: (3, 3) rotation, (3,) translation."""
        vertices = (self.vertices @ rotation.T + translation) * factor
        normals = None if self.normals is None else self.normals @ rotation.T
        return Surface(vertices, self.faces, normals)


def _closed_mesh(mesh: trimesh.Trimesh, path: Path) -> Surface:
    """The mesh as a Surface; refused unless it has faces, is closed and consistently wound."""
    if len(mesh.faces) == 0:
        raise DataError(f"{path}: field 'surface': a mesh without faces (give a point cloud as a PLY with "
                        "vertex normals nx, ny, nz)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise DataError(f"{path}: field 'surface': mesh vertices hold NaN/inf values")
    if not mesh.is_watertight:
        open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
        raise DataError(f"{path}: field 'surface': an open mesh ({open_edges} boundary edges, or edges of more "
                        "than two faces), whose signed distance is undefined; close it, or give the scan as a "
                        "point cloud with normals")
    if not mesh.is_winding_consistent:
        raise DataError(f"{path}: field 'surface': a closed mesh whose faces are not consistently wound, so "
                        "inside and outside are undefined")
    if mesh.volume < 0:
        mesh.invert()
    return Surface(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))


def _cloud(path: Path) -> Surface:
    """The point cloud of a PLY without faces: its points and unit normals; refused empty or without normals."""
    columns = read_ply_vertices(path, NORMAL_PROPERTIES)
    if len(columns) == 0:
        raise DataError(f"{path}: field 'surface': an empty point cloud (0 vertices)")
    points, normals = columns[:, :3], columns[:, 3:]
    if not np.all(np.isfinite(columns)):
        raise DataError(f"{path}: field 'surface': point cloud values hold NaN/inf")
    length = np.linalg.norm(normals, axis=1)
    if np.any(length == 0):
        raise DataError(f"{path}: field 'surface': {int(np.sum(length == 0))} of {len(points)} points have a "
                        "zero normal")
    return Surface(points, normals=normals / length[:, None])


def read_surface(path: Path) -> Surface:
    """The mesh or point cloud of a scan file (module docstring), in the file's own units and frame."""
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise DataError(f"{path}: field 'surface': unknown file type '{path.suffix}' (expected "
                        f"{', '.join(MESH_SUFFIXES)})")
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    size = path.stat().st_size
    if size > MAX_SURFACE_FILE_BYTES:
        raise DataError(f"{path}: {size:,} bytes, more than the {MAX_SURFACE_FILE_BYTES:,} a scan may have")
    if path.suffix.lower() == ".ply":
        header = read_ply_header(path)
        read_ply_vertices(path)  # the header's counts checked against the bytes, before trimesh reads them
        if not any(element.name == "face" and element.count for element in header.elements):
            return _cloud(path)
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as error:  # a third-party parser of an untrusted file: whatever it raises
        raise DataError(f"{path}: field 'surface': not a readable mesh ({type(error).__name__}: {error})") from None
    return _closed_mesh(mesh, path)


def _nearest_signed(queries: np.ndarray, tree: cKDTree, cloud: np.ndarray,
                    normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n,) distance to the nearest cloud point, signed by its normal, and (n, 3) that point, of (n, 3)
    queries."""
    distance, index = tree.query(queries)
    closest = cloud[index]
    side = np.einsum("nd,nd->n", queries - closest, normals[index])
    return np.where(side < 0, -distance, distance), closest


def sample_cloud_query_points(cloud: np.ndarray, normals: np.ndarray, sampling: Sampling,
                              rng: np.random.Generator) -> QueryPoints:
    """On-surface points drawn from a (K, 3) cloud with its (K, 3) unit normals, then near-surface and
    cube-uniform off-surface points with the cloud's nearest-point distance (module docstring); ``face``
    holds each point's cloud index."""
    on = rng.choice(len(cloud), sampling.on_surface, replace=len(cloud) < sampling.on_surface)
    oversampled = int(1.05 * sampling.near) + 8
    sigma = np.asarray(sampling.near_sigmas, np.float64)[np.arange(oversampled) % len(sampling.near_sigmas)]
    near = cloud[rng.integers(len(cloud), size=oversampled)] + sigma[:, None] * rng.normal(size=(oversampled, 3))
    uniform = rng.uniform(-1.0, 1.0, size=(int(1.05 * sampling.uniform) + 8, 3))
    tree = cKDTree(cloud)
    chosen = []
    for candidates, wanted in ((np.clip(near, -1.0, 1.0), sampling.near), (uniform, sampling.uniform)):
        sdf, closest = _nearest_signed(candidates, tree, cloud, normals)
        keep = np.flatnonzero(np.abs(sdf) >= MIN_OFF_SURFACE_DISTANCE)[:wanted]
        if len(keep) < wanted:
            raise DataError(f"only {len(keep)} of {wanted} off-surface points away from the cloud")
        chosen.append((candidates[keep], sdf[keep], closest[keep]))
    off_points, off_sdf, off_closest = (np.concatenate(parts) for parts in zip(*chosen))
    offset = off_points - off_closest
    off_normals = np.sign(off_sdf)[:, None] * offset / np.linalg.norm(offset, axis=1, keepdims=True)
    return QueryPoints(
        points=np.concatenate([cloud[on], off_points]),
        sdf=np.concatenate([np.zeros(len(on)), off_sdf]),
        normals=np.concatenate([normals[on], off_normals]),
        closest=np.concatenate([cloud[on], off_closest]),
        face=np.concatenate([on, np.full(len(off_points), -1)]).astype(np.int64),
    )


def sample_scan(surface: Surface, sampling: Sampling, rng: np.random.Generator) -> tuple[QueryPoints, np.ndarray]:
    """(query points, (S, 3) dense surface cloud) of a surface already in the normalised frame."""
    if surface.faces is not None:
        query = sample_query_points(surface.vertices, surface.faces, sampling.on_surface, sampling.near,
                                    sampling.uniform, sampling.near_sigmas, rng)
        return query, sample_surface(surface.vertices, surface.faces, sampling.surface, rng)[0]
    query = sample_cloud_query_points(surface.vertices, surface.normals, sampling, rng)
    count = min(sampling.surface, len(surface.vertices))
    return query, surface.vertices[rng.choice(len(surface.vertices), count, replace=False)]
