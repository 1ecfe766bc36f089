"""VIRDO's meshes: marching cubes of the nominal or the deformed SDF on a grid over [-1, 1]^3.

A nominal shape is rendered from its object's SDF f_obj alone; a deformed one
from f_obj(x + d(x)), d conditioned on the force code of the contact points
and reaction force and on the object code. ``reconstruct`` reads only a
scene's object id, contact points and force, never its ground truth.

    meshes = reconstruct(model, scenes)                  # one mesh (or failure) per scene
    mesh = render(model, object_id, contact, force)      # contact None: the nominal shape
    mesh = mesh_sdf(sdf_fn, object_id, deform_id, RenderConfig(...))   # any jitted SDF

Marching cubes as VIRDO (``sdf_meshing.create_mesh``, from DeepSDF): the SDF
on an N^3 grid with corner (-1, -1, -1) and spacing 2 / (N - 1),
``skimage.measure.marching_cubes`` at level 0, "nothing appeared" when the
SDF does not change sign on the grid. Here:

* the SDF is evaluated by a jitted function on chunks of a fixed size (the
  last chunk padded), so every call has one shape and compiles once;
* with ``RenderConfig.narrow_band`` it is evaluated exactly only near its
  zero level set (``evaluate_narrow_band``); by default on the dense grid;
* the grid is closed: one layer of "outside" values is added around it, so
  an SDF still negative on the grid's boundary (a learned SDF extrapolated
  past the end of a utensil's handle, say) gives a surface capped at the
  boundary, inside [-1, 1]^3, rather than an open one. VIRDO's mesher leaves
  such a surface open; its evaluation samples points on the mesh and never
  asks for a closed one, while here every reconstruction must be watertight;
* no sign change, a non-finite SDF, an empty mesh, a non-finite vertex or a
  mesh that is still not watertight give a ``ReconstructionFailure`` with
  the reason, never a silent drop;
* VIRDO evaluates every vertex marching cubes returns, floaters included, so
  every connected component is kept by default (``keep_largest_component``
  drops all but the largest, by face count, when asked).
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import skimage.measure
import trimesh
from tqdm.auto import tqdm

from ssd_jax.data import Scene
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from ssd_jax.virdo import model as networks
from ssd_jax.virdo.config import RenderConfig
from ssd_jax.virdo.model import Params

SdfFn = Callable[[jax.Array], jax.Array]  # (chunk, 3) float32 -> (chunk,) float32
OUTSIDE = 1.0  # value of the layer that closes the grid: far outside any surface in [-1, 1]^3


def grid_points(resolution: int) -> np.ndarray:
    """(resolution^3, 3) float32 grid over [-1, 1]^3, x slowest, z fastest ('ij' order)."""
    axis = np.linspace(-1.0, 1.0, resolution, dtype=np.float32)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1)
    return grid.reshape(-1, 3)


def evaluate_on_grid(sdf_fn: SdfFn, resolution: int, chunk: int) -> np.ndarray:
    """SDF values on the grid, (resolution, resolution, resolution) float32, axis 0 = x.

    ``sdf_fn`` should be jitted; it always receives (chunk, 3) arrays.
    """
    return _evaluate_points(sdf_fn, grid_points(resolution), chunk).reshape((resolution,) * 3)


def _evaluate_points(sdf_fn: SdfFn, points: np.ndarray, chunk: int) -> np.ndarray:
    """(P, 3) -> (P,) float32, in calls of exactly ``chunk`` points (the last one padded)."""
    total = points.shape[0]
    num_chunks = -(-total // chunk)
    padded = np.zeros((num_chunks * chunk, 3), np.float32)
    padded[:total] = points
    values = [sdf_fn(jnp.asarray(padded[i * chunk : (i + 1) * chunk])) for i in range(num_chunks)]
    return np.concatenate([np.asarray(v) for v in values])[:total].astype(np.float32)


def _separable_upsample(coarse: np.ndarray, coarse_index: np.ndarray,
                        resolution: int) -> np.ndarray:
    """Trilinear interpolation of values at grid indices ``coarse_index`` (per axis) to every
    index: (K, K, K) -> (resolution,) * 3 float32."""
    fine = np.arange(resolution)
    values = coarse
    for axis in range(3):
        values = np.apply_along_axis(lambda line: np.interp(fine, coarse_index, line), axis, values)
    return values.astype(np.float32)


def _cell_lookup(coarse_index: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """For each fine index along an axis: the coarse cell it lies in, and the cell on its left
    (the same cell except on a cell boundary, which two cells share)."""
    fine = np.arange(resolution)
    num_cells = len(coarse_index) - 1
    cell = np.clip(np.searchsorted(coarse_index, fine, side="right") - 1, 0, num_cells - 1)
    on_boundary = np.isin(fine, coarse_index)
    left = np.where(on_boundary, np.maximum(cell - 1, 0), cell)
    return cell, left


def evaluate_narrow_band(
    sdf_fn: SdfFn, resolution: int, chunk: int, stride: int = 4, band_factor: float = 2.0
) -> np.ndarray:
    """SDF values on the grid, evaluated exactly only near the zero level set.

    The SDF is first evaluated every ``stride`` grid points (and on the last
    one). A coarse cell is *active* when its corners change sign or one has
    |sdf| <= ``band_factor`` x the cell's diagonal (a true SDF has every
    corner of a cell the surface crosses within one diagonal of it). Every
    grid point of an active cell is evaluated exactly; the others, all
    farther from the surface, get the trilinear interpolation of their
    cell's corners, which has the corners' sign. Marching cubes then gives
    the mesh of the dense grid wherever the SDF is within ``band_factor`` of
    a distance; a learned SDF that is not (steep floaters between coarse
    points) can be missed, so VIRDO's own schedule (``paper``) uses the
    dense grid. Returns (resolution,)*3 float32, axis 0 = x.
    """
    coarse_index = np.unique(np.r_[np.arange(0, resolution, stride), resolution - 1])
    axis = np.linspace(-1.0, 1.0, resolution, dtype=np.float32)
    coarse_axis = axis[coarse_index]
    coarse_points = np.stack(np.meshgrid(coarse_axis, coarse_axis, coarse_axis, indexing="ij"), -1)
    coarse = _evaluate_points(sdf_fn, coarse_points.reshape(-1, 3), chunk).reshape(
        (len(coarse_index),) * 3
    )
    corners = np.stack(
        [coarse[i : i + coarse.shape[0] - 1, j : j + coarse.shape[1] - 1,
                k : k + coarse.shape[2] - 1]
         for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    )
    spacing = 2.0 / (resolution - 1)
    band = band_factor * np.sqrt(3.0) * stride * spacing
    sign_change = (corners.min(0) < 0.0) & (corners.max(0) > 0.0)
    active = (np.abs(corners).min(0) <= band) | sign_change
    values = _separable_upsample(coarse, coarse_index, resolution)
    cell, left = _cell_lookup(coarse_index, resolution)
    fine_active = np.zeros((resolution,) * 3, bool)
    for ix in (cell, left):
        for iy in (cell, left):
            for iz in (cell, left):
                fine_active |= active[np.ix_(ix, iy, iz)]
    where = np.nonzero(fine_active)
    if where[0].size:
        points = np.stack([axis[where[0]], axis[where[1]], axis[where[2]]], -1)
        values[where] = _evaluate_points(sdf_fn, points, chunk)
    return values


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
        return ReconstructionFailure(
            object_id, deform_id, f"marching cubes at {resolution}^3: {reason}"
        )

    if not np.all(np.isfinite(values)):
        return failure(f"{int(np.size(values) - np.isfinite(values).sum())} non-finite SDF values")
    low, high = float(values.min()), float(values.max())
    if not low < 0.0 < high:
        return failure(f"no surface: the SDF does not change sign (min {low:.4g}, max {high:.4g})")
    spacing = 2.0 / (resolution - 1)
    closed = np.pad(values, 1, constant_values=OUTSIDE)
    vertices, faces, _, _ = skimage.measure.marching_cubes(
        closed, level=0.0, spacing=(spacing,) * 3
    )
    # The caps on the boundary lie within spacing * |sdf| / OUTSIDE of it; clip them onto it.
    vertices = np.clip(vertices - 1.0 - spacing, -1.0, 1.0)
    if not np.all(np.isfinite(vertices)):
        return failure("non-finite vertices")
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    if len(mesh.faces) == 0:
        return failure("no surface: empty mesh")
    if keep_largest_component:
        mesh = _largest_component(mesh)
    if not mesh.is_watertight:
        return failure(
            f"mesh is not watertight ({len(mesh.faces)} faces, "
            f"{len(mesh.split(only_watertight=False))} components); the surface has holes or "
            "non-manifold edges"
        )
    return mesh


def mesh_sdf(
    sdf_fn: SdfFn, object_id: int, deform_id: int | None, render: RenderConfig
) -> trimesh.Trimesh | ReconstructionFailure:
    """Marching cubes of ``sdf_fn`` on the ``render.resolution``^3 grid over [-1, 1]^3 (the SDF
    evaluated densely, or only near its zero level set with ``render.narrow_band``)."""
    if render.narrow_band:
        values = evaluate_narrow_band(sdf_fn, render.resolution, render.chunk)
    else:
        values = evaluate_on_grid(sdf_fn, render.resolution, render.chunk)
    return mesh_from_grid(values, object_id, deform_id, render.keep_largest_component)


@jax.jit
def _nominal_sdf(object_layers: list[dict], points: jax.Array) -> jax.Array:
    return networks.sdf(object_layers, points)


@jax.jit
def _deformed_sdf(object_layers: list[dict], deform_layers: list[dict],
                  points: jax.Array) -> jax.Array:
    return networks.deformed_sdf(object_layers, deform_layers, points)[0]


@jax.jit
def _object_layers(params: Params, object_id: jax.Array) -> list[dict]:
    return networks.object_weights(params, params["object_codes"][object_id])


@jax.jit
def _deform_layers(params: Params, object_id: jax.Array, contact: jax.Array,
                   contact_mask: jax.Array, force: jax.Array) -> list[dict]:
    code, _ = networks.force_code(params, contact, contact_mask, force)
    return networks.deform_weights(params, code, params["object_codes"][object_id])


def render_nominal(
    params: Params, object_id: int, render: RenderConfig
) -> trimesh.Trimesh | ReconstructionFailure:
    """Marching cubes of object ``object_id``'s nominal SDF (its code: row ``object_id``)."""
    object_layers = _object_layers(params, object_id)
    return mesh_sdf(lambda points: _nominal_sdf(object_layers, points), object_id, None, render)


def render_deformed(
    params: Params, object_id: int, deform_id: int | None, contact: np.ndarray, force: np.ndarray,
    render: RenderConfig,
) -> trimesh.Trimesh | ReconstructionFailure:
    """Marching cubes of f_obj(x + d(x)) under contact points (C, 3), C >= 1, and force (3,)."""
    object_layers = _object_layers(params, object_id)
    contact = jnp.asarray(contact, jnp.float32)
    deform_layers = _deform_layers(
        params, object_id, contact, jnp.ones(len(contact), bool), jnp.asarray(force, jnp.float32)
    )
    return mesh_sdf(
        lambda points: _deformed_sdf(object_layers, deform_layers, points),
        object_id, deform_id, render,
    )


def _shape(
    model: TrainedModel, object_id: int, deform_id: int | None, contact: np.ndarray | None,
    force: np.ndarray,
) -> trimesh.Trimesh | ReconstructionFailure:
    """One shape, or why not: nominal when ``contact`` is None, else deformed."""
    trained = model.extras["trained_objects"]
    if object_id not in trained:
        return ReconstructionFailure(
            object_id, deform_id,
            f"object {object_id} has no trained object code (trained objects: "
            f"{', '.join(map(str, sorted(trained)))})",
        )
    render = model.config.render
    if contact is None:
        return render_nominal(model.params, object_id, render)
    if len(contact) == 0:
        return ReconstructionFailure(object_id, deform_id, "no contact points")
    if not (np.all(np.isfinite(contact)) and np.all(np.isfinite(force))):
        return ReconstructionFailure(object_id, deform_id, "non-finite contact points or force")
    return render_deformed(model.params, object_id, deform_id, contact, force, render)


def _check_model(model: TrainedModel) -> None:
    if model.method != "virdo":
        raise ValueError(f"virdo got a model of method {model.method!r}")


def reconstruct(
    model: TrainedModel, scenes: Sequence[Scene], progress: bool = False
) -> list[trimesh.Trimesh | ReconstructionFailure]:
    """One mesh (or failure) per scene; with ``progress``, a bar and the time per shape."""
    _check_model(model)
    results, seconds = [], []
    for scene in tqdm(scenes, desc="virdo render", disable=not progress, dynamic_ncols=True):
        start = time.perf_counter()
        contact = None if scene.is_nominal else scene.contact
        results.append(_shape(model, scene.object_id, scene.deform_id, contact, scene.force))
        seconds.append(time.perf_counter() - start)
    if progress and seconds:
        print(
            f"VIRDO rendering at {model.config.render.resolution}^3: {np.mean(seconds):.2f} s per "
            f"shape (median {np.median(seconds):.2f} s, {len(seconds)} shapes, first includes "
            "compilation)"
        )
    return results


def render(
    model: TrainedModel, object_id: int, contact: np.ndarray | None, force: np.ndarray
) -> trimesh.Trimesh | ReconstructionFailure:
    """One shape: object ``object_id`` under contact points (C, 3) and force (3,).

    ``contact=None`` is the nominal shape (VIRDO's object SDF alone); it needs
    a zero force, since VIRDO has no contact location to put a force at.
    """
    _check_model(model)
    force = np.asarray(force, np.float32).reshape(3)
    if contact is None:
        if np.any(force != 0.0):
            return ReconstructionFailure(
                object_id, None, "VIRDO needs contact points for a non-zero force (contact=None "
                "is the nominal shape)"
            )
        return _shape(model, object_id, None, None, force)
    contact = np.asarray(contact, np.float32).reshape(-1, 3)
    return _shape(model, object_id, None, contact, force)
