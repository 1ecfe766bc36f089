"""Marching-cubes rendering of an SDF on a grid over [-1, 1]^3, as VIRDO renders.

VIRDO (``sdf_meshing.create_mesh``, from DeepSDF) evaluates its SDF on an
N^3 grid with corner (-1, -1, -1) and spacing 2 / (N - 1), runs
``skimage.measure.marching_cubes`` at level 0, and reports "nothing appeared"
when the SDF does not change sign on the grid. Here:

* the SDF is evaluated by a jitted function on chunks of a fixed size (the
  last chunk padded), so every call has one shape and compiles once;
* no sign change, a non-finite SDF, an empty mesh, or a mesh that is not
  watertight (an open surface, e.g. one cut by the grid's boundary) give a
  ``ReconstructionFailure`` with the reason, never a silent drop;
* VIRDO evaluates every vertex marching cubes returns, floaters included, so
  every connected component is kept by default (``keep_largest_component``
  drops all but the largest, by face count, when asked).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import skimage.measure
import trimesh

from ssd_jax.methods import ReconstructionFailure

SdfFn = Callable[[jax.Array], jax.Array]  # (chunk, 3) float32 -> (chunk,) float32


def grid_points(resolution: int) -> np.ndarray:
    """(resolution^3, 3) float32 grid over [-1, 1]^3, x slowest, z fastest ('ij' order)."""
    axis = np.linspace(-1.0, 1.0, resolution, dtype=np.float32)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1)
    return grid.reshape(-1, 3)


def evaluate_on_grid(sdf_fn: SdfFn, resolution: int, chunk: int) -> np.ndarray:
    """SDF values on the grid, (resolution, resolution, resolution) float32, axis 0 = x.

    ``sdf_fn`` should be jitted; it always receives (chunk, 3) arrays.
    """
    points = grid_points(resolution)
    total = points.shape[0]
    chunk = min(chunk, total)
    num_chunks = -(-total // chunk)
    padded = np.zeros((num_chunks * chunk, 3), np.float32)
    padded[:total] = points
    values = [sdf_fn(jnp.asarray(padded[i * chunk : (i + 1) * chunk])) for i in range(num_chunks)]
    flat = np.concatenate([np.asarray(v) for v in values])[:total]
    return flat.reshape(resolution, resolution, resolution)


def _largest_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    pieces = mesh.split(only_watertight=False)
    return max(pieces, key=lambda piece: len(piece.faces)) if len(pieces) > 1 else mesh


def mesh_from_grid(
    values: np.ndarray,
    object_id: int,
    deform_id: int | None,
    keep_largest_component: bool = False,
) -> trimesh.Trimesh | ReconstructionFailure:
    """Zero level set of grid values over [-1, 1]^3 as a mesh, or the reason there is none."""
    resolution = values.shape[0]

    def failure(reason: str) -> ReconstructionFailure:
        return ReconstructionFailure(object_id, deform_id, f"marching cubes at {resolution}^3: {reason}")

    if not np.all(np.isfinite(values)):
        return failure(f"{int(np.size(values) - np.isfinite(values).sum())} non-finite SDF values")
    low, high = float(values.min()), float(values.max())
    if not low < 0.0 < high:
        return failure(f"no surface: the SDF does not change sign (min {low:.4g}, max {high:.4g})")
    spacing = 2.0 / (resolution - 1)
    vertices, faces, _, _ = skimage.measure.marching_cubes(values, level=0.0, spacing=(spacing,) * 3)
    mesh = trimesh.Trimesh(vertices - 1.0, faces, process=True)
    if len(mesh.faces) == 0:
        return failure("no surface: empty mesh")
    if keep_largest_component:
        mesh = _largest_component(mesh)
    if not mesh.is_watertight:
        return failure(
            f"mesh is not watertight ({len(mesh.faces)} faces, {len(mesh.split(only_watertight=False))} "
            "components); the surface is open, e.g. cut by the grid's boundary"
        )
    return mesh


def render(
    sdf_fn: SdfFn,
    object_id: int,
    deform_id: int | None,
    resolution: int,
    chunk: int,
    keep_largest_component: bool = False,
) -> trimesh.Trimesh | ReconstructionFailure:
    """Marching cubes of ``sdf_fn`` on the ``resolution``^3 grid over [-1, 1]^3."""
    values = evaluate_on_grid(sdf_fn, resolution, chunk)
    return mesh_from_grid(values, object_id, deform_id, keep_largest_component)
