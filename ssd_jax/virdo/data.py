"""Scenes as padded device arrays, and one scene's ``SceneBatch`` per training step.

VIRDO trains on one scene per Adam step. Scenes have different numbers of
query points and contact points, so they are stacked with padding and masks
(``PackedScenes``, via ``ssd_jax.data.packing``) once, on the device; a
jitted step picks its scene by index and, when ``points_per_step`` is set,
draws that many of the scene's real query points uniformly without
replacement (and as many rows of the object's nominal scene, whose on-surface
ones are the correspondence target). With ``points_per_step=None`` every real
point is used, as VIRDO does.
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
    loss's target.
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


@flax.struct.dataclass
class PackedScenes:
    """S scenes stacked with padding (rows past a scene's count have mask False).

    points (S, M, 3) float32, sdf (S, M), normals (S, M, 3), mask (S, M) bool,
    count (S,) float32 real query points per scene; contact (S, C, 3),
    contact_mask (S, C) bool, force (S, 3); object_index (S,) int32; and
    nominal_row (S,) int32: the row of the scene's object's nominal scene in
    ``nominal`` (a PackedScenes of the nominal scenes), -1 when not needed.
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
    if nominal is None:
        nominal_points = jnp.zeros((1, 3), jnp.float32)
        nominal_mask = jnp.zeros((1,), bool)
    else:
        row = packed.nominal_row[index]
        nominal_rows = draw_without_replacement(key_nominal, nominal.mask[row], points_per_step)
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
    )
