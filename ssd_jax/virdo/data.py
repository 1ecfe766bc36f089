"""Scenes as padded device arrays, and one scene's ``SceneBatch`` per training step.

VIRDO trains on one scene per Adam step. Scenes have different numbers of
query points and contact points, so they are stacked with padding and masks
(``PackedScenes``, via ``ssd_jax.data.packing``) once, on the device; a
jitted step picks its scene by index and, when ``points_per_step`` is set,
draws that many of the scene's real query points uniformly without
replacement (and as many rows of the object's nominal scene, whose on-surface
ones are the correspondence target). With ``points_per_step=None`` every real
point is used, as VIRDO does.

Surface-first rows (``surface_first``). When a step takes every row, the
scenes' rows are reordered once so that each scene's on-surface points come
first and ``surface_rows`` (static) bounds them: rows[surface_rows:] hold no
on-surface point. The losses then take the SDF's gradient with respect to the
points (the normal term) and search the correspondence Chamfer's neighbours
on rows[:surface_rows] only, where those terms can be non-zero: the same
loss, since every term is a sum over rows that is zero elsewhere, for about a
third of the gradient's work and a ninth of the neighbour search on the
simulator's scenes (7,000 on-surface points of 21,000).
"""

from __future__ import annotations

from typing import Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ssd_jax.data import Scene
from ssd_jax.data.packing import draw_without_replacement, pad_rows, row_mask


@flax.struct.dataclass
class SceneBatch:
    """One scene's query points for one step; padded rows have ``mask`` False.

    points (N, 3) float32, sdf (N,) (exactly 0 marks an on-surface point),
    normals (N, 3), mask (N,) bool; scene_points () float32: the scene's
    number of real query points M; contact (C, 3), contact_mask (C,) bool,
    force (3,); object_index () int32; nominal_points (K, 3), nominal_mask
    (K,) bool: the object's nominal on-surface points, the correspondence
    loss's target; surface_rows (static int or None): no row from
    surface_rows on is an on-surface point (None: any row may be).
    """

    points: jax.Array
    sdf: jax.Array
    normals: jax.Array
    mask: jax.Array
    scene_points: jax.Array
    contact: jax.Array
    contact_mask: jax.Array
    force: jax.Array
    object_index: jax.Array
    nominal_points: jax.Array
    nominal_mask: jax.Array
    surface_rows: int | None = flax.struct.field(pytree_node=False, default=None)

    @property
    def rows_with_surface(self) -> int:
        """The leading rows that may hold on-surface points: ``surface_rows``, or every row."""
        return self.points.shape[0] if self.surface_rows is None else self.surface_rows


@flax.struct.dataclass
class PackedScenes:
    """S scenes stacked with padding (rows past a scene's count have mask False).

    points (S, M, 3) float32, sdf (S, M), normals (S, M, 3), mask (S, M) bool,
    count (S,) float32 real query points per scene; contact (S, C, 3),
    contact_mask (S, C) bool, force (S, 3); object_index (S,) int32; and
    nominal_row (S,) int32: the row of the scene's object's nominal scene in
    ``nominal`` (a PackedScenes of the nominal scenes), -1 when not needed;
    surface_rows (static int or None): set by ``surface_first``, every scene's
    on-surface rows lie before it.
    """

    points: jax.Array
    sdf: jax.Array
    normals: jax.Array
    mask: jax.Array
    count: jax.Array
    contact: jax.Array
    contact_mask: jax.Array
    force: jax.Array
    object_index: jax.Array
    nominal_row: jax.Array
    surface_rows: int | None = flax.struct.field(pytree_node=False, default=None)

    @property
    def num_scenes(self) -> int:
        """S."""
        return int(self.points.shape[0])


def pack(scenes: Sequence[Scene], nominal_rows: Sequence[int] | None = None) -> PackedScenes:
    """Stacks scenes into padded device arrays; ``nominal_rows`` as in ``PackedScenes``."""
    if not scenes:
        raise ValueError("pack: no scenes to pack")
    num_points = max(len(s.points) for s in scenes)
    num_contact = max(1, max(len(s.contact) for s in scenes))  # nominal scenes have none
    counts = [len(s.points) for s in scenes]
    rows = [-1] * len(scenes) if nominal_rows is None else list(nominal_rows)
    return PackedScenes(
        points=jnp.asarray(pad_rows([s.points for s in scenes], num_points)),
        sdf=jnp.asarray(pad_rows([s.sdf for s in scenes], num_points)),
        normals=jnp.asarray(pad_rows([s.normals for s in scenes], num_points)),
        mask=jnp.asarray(row_mask(counts, num_points)),
        count=jnp.asarray(np.asarray(counts, np.float32)),
        contact=jnp.asarray(pad_rows([s.contact for s in scenes], num_contact)),
        contact_mask=jnp.asarray(row_mask([len(s.contact) for s in scenes], num_contact)),
        force=jnp.asarray(np.stack([s.force for s in scenes]).astype(np.float32)),
        object_index=jnp.asarray(np.array([s.object_id for s in scenes], np.int32)),
        nominal_row=jnp.asarray(np.array(rows, np.int32)),
    )


def _round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple


def surface_first(packed: PackedScenes, multiple: int = 1) -> PackedScenes:
    """``packed`` with each scene's on-surface rows first (stably; the rest keep their order) and
    ``surface_rows`` set to the largest on-surface count, both it and the row count rounded up to
    ``multiple`` with masked rows (so that either part splits evenly among that many devices)."""
    mask, sdf = np.asarray(packed.mask), np.asarray(packed.sdf)
    on = mask & (sdf == 0.0)
    order = np.argsort(~on, axis=1, kind="stable")
    surface_rows = _round_up(max(1, int(on.sum(axis=1).max())), multiple)
    rows = _round_up(max(mask.shape[1], surface_rows), multiple)

    def reorder(array) -> jax.Array:
        array = np.take_along_axis(np.asarray(array), order.reshape(order.shape + (1,) * (np.ndim(array) - 2)),
                                   axis=1)
        padding = [(0, 0), (0, rows - array.shape[1])] + [(0, 0)] * (array.ndim - 2)
        return jnp.asarray(np.pad(array, padding))

    return packed.replace(points=reorder(packed.points), sdf=reorder(packed.sdf),
                          normals=reorder(packed.normals), mask=reorder(packed.mask),
                          surface_rows=surface_rows)


def scene_batch(
    packed: PackedScenes,
    nominal: PackedScenes | None,
    index: jax.Array,
    key: jax.Array,
    points_per_step: int | None,
) -> SceneBatch:
    """The ``SceneBatch`` of scene ``index`` (traced int), jit-able.

    ``nominal`` (the nominal scenes) supplies the correspondence target; with
    None (pretraining) the target is an empty placeholder.
    """
    key_scene, key_nominal = jax.random.split(key)
    rows = draw_without_replacement(key_scene, packed.mask[index], points_per_step)
    every_row = rows.shape[0] == packed.mask.shape[1]  # rows in order: a surface-first layout holds
    if nominal is None:
        nominal_points = jnp.zeros((1, 3), jnp.float32)
        nominal_mask = jnp.zeros((1,), bool)
    else:
        row = packed.nominal_row[index]
        nominal_rows = draw_without_replacement(key_nominal, nominal.mask[row], points_per_step)
        if nominal_rows.shape[0] == nominal.mask.shape[1] and nominal.surface_rows is not None:
            nominal_rows = nominal_rows[: nominal.surface_rows]
        nominal_points = nominal.points[row][nominal_rows]
        nominal_mask = nominal.mask[row][nominal_rows] & (nominal.sdf[row][nominal_rows] == 0.0)
    return SceneBatch(
        points=packed.points[index][rows],
        sdf=packed.sdf[index][rows],
        normals=packed.normals[index][rows],
        mask=packed.mask[index][rows],
        scene_points=packed.count[index],
        contact=packed.contact[index],
        contact_mask=packed.contact_mask[index],
        force=packed.force[index],
        object_index=packed.object_index[index],
        nominal_points=nominal_points,
        nominal_mask=nominal_mask,
        surface_rows=packed.surface_rows if every_row else None,
    )
