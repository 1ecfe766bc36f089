"""VIRDO's meshes of scenes: marching cubes of the nominal or the deformed SDF.

A nominal scene is rendered from its object's SDF f_obj alone; a deformed
one from f_obj(x + d(x)), d conditioned on the force code of the scene's
contact points and reaction force and on the object code. Only the scene's
object id, contact points and force are read, never its ground truth.
"""

from __future__ import annotations

import functools
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from tqdm.auto import tqdm

from ssd_jax.data import Scene
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from ssd_jax.virdo.marching import render
from ssd_jax.virdo.model import Params, VirdoNetworks


@functools.lru_cache(maxsize=8)
def _sdf_programs(networks: VirdoNetworks):
    """Jitted (weights..., points) -> sdf functions for one network layout, compiled once."""
    nominal = jax.jit(lambda object_weights, points: networks.sdf(object_weights, points))
    deformed = jax.jit(
        lambda object_weights, deform_weights, points: networks.deformed_sdf(
            object_weights, deform_weights, points
        )[0]
    )
    return nominal, deformed


@functools.lru_cache(maxsize=8)
def _weight_programs(networks: VirdoNetworks):
    """Jitted generators of the main nets' weights: (params, object_id[, contact, mask, force])."""

    def object_weights(params, object_id):
        return networks.object_weights(params, params["object_codes"][object_id])

    def deform_weights(params, object_id, contact, contact_mask, force):
        force_code, _ = networks.force_code(params, contact, contact_mask, force)
        return networks.deform_weights(params, force_code, params["object_codes"][object_id])

    return jax.jit(object_weights), jax.jit(deform_weights)


def render_nominal(
    networks: VirdoNetworks, params: Params, object_id: int, resolution: int, chunk: int,
    keep_largest_component: bool = False, narrow_band: bool = False,
) -> trimesh.Trimesh | ReconstructionFailure:
    """Marching cubes of object ``object_id``'s nominal SDF."""
    nominal_fn, _ = _sdf_programs(networks)
    weights = _weight_programs(networks)[0](params, object_id)
    return render(
        lambda points: nominal_fn(weights, points), object_id, None, resolution, chunk,
        keep_largest_component, narrow_band,
    )


def render_scene(
    networks: VirdoNetworks, params: Params, scene: Scene
) -> trimesh.Trimesh | ReconstructionFailure:
    """The mesh VIRDO gives for ``scene`` (its object id, contact and force only), or why not."""
    config = networks.config
    num_objects = params["object_codes"].shape[0]
    if not 0 <= scene.object_id < num_objects:
        return ReconstructionFailure(
            scene.object_id, scene.deform_id,
            f"object {scene.object_id} has no object code (the model was trained on "
            f"{num_objects} object ids)",
        )
    if scene.is_nominal:
        return render_nominal(
            networks, params, scene.object_id, config.mesh_resolution, config.render_chunk,
            config.keep_largest_component, config.narrow_band,
        )
    if len(scene.contact) == 0:
        return ReconstructionFailure(scene.object_id, scene.deform_id, "no contact points")
    _, deformed_fn = _sdf_programs(networks)
    object_weights_fn, deform_weights_fn = _weight_programs(networks)
    object_weights = object_weights_fn(params, scene.object_id)
    contact = jnp.asarray(scene.contact)
    deform_weights = deform_weights_fn(
        params, scene.object_id, contact, jnp.ones(len(contact), bool), jnp.asarray(scene.force)
    )
    return render(
        lambda points: deformed_fn(object_weights, deform_weights, points),
        scene.object_id, scene.deform_id, config.mesh_resolution, config.render_chunk,
        config.keep_largest_component, config.narrow_band,
    )


def reconstruct(
    model: TrainedModel, scenes: Sequence[Scene], progress: bool = False
) -> list[trimesh.Trimesh | ReconstructionFailure]:
    """One mesh (or failure) per scene; with ``progress``, a bar and the time per shape."""
    if model.method != "virdo":
        raise ValueError(f"virdo.reconstruct got a model of method {model.method!r}")
    networks = VirdoNetworks(model.config)
    results, seconds = [], []
    for scene in tqdm(scenes, desc="virdo render", disable=not progress, dynamic_ncols=True):
        start = time.perf_counter()
        results.append(render_scene(networks, model.params, scene))
        seconds.append(time.perf_counter() - start)
    if progress and seconds:
        print(
            f"VIRDO rendering at {model.config.mesh_resolution}^3: {np.mean(seconds):.2f} s per shape "
            f"(median {np.median(seconds):.2f} s, {len(seconds)} shapes, first includes compilation)"
        )
    return results
