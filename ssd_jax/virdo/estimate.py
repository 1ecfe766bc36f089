"""State estimation with VIRDO, by its published recipe (MMintLab/VIRDO, ``colab/inference.ipynb``).

The networks are frozen and only the 4-d contact feature c is fitted: it
passes through the force MLP with the measured force, z = F_force([c, f]),
whose code conditions the deformation network. The loss is the mean |SDF|
of the deformed shape at the observed points; Adam at 3e-2 runs 60
iterations from c ~ N(0, 0.01^2) (VIRDO's values; the observations here are
a fixed draw of ``observed_points`` of them). The mesh is then marching
cubes of the deformed SDF under the fitted code, at the run's render settings.

    mesh = estimate(model, object_id, force, observed)     # or a ReconstructionFailure
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from ssd_jax import layers, training
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from ssd_jax.data.partial import checked_observation
from ssd_jax.virdo import model as networks
from ssd_jax.virdo.reconstruct import _deformed_sdf, _object_layers, mesh_sdf


@dataclasses.dataclass(frozen=True)
class EstimateConfig:
    """VIRDO's inference settings."""

    iterations: int = 60  # Adam steps (VIRDO: 60)
    learning_rate: float = 3e-2  # Adam's rate (VIRDO: 3e-2)
    init_std: float = 0.01  # c starts N(0, init_std^2) (VIRDO: 0.01)
    observed_points: int = 2048  # observations drawn (with replacement) into the loss
    seed: int = 0  # the start's and the observations' draws


def _deform_layers(params: dict, object_id: jax.Array, code: jax.Array, force: jax.Array) -> list[dict]:
    """The deformation net's layers under contact code (c,) and force (3,)."""
    z = layers.dense(params["force_net"]["force_code"], jnp.concatenate([code, force]))
    return networks.deform_weights(params, z, params["object_codes"][object_id])


def mean_abs_sdf(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array,
                 code: jax.Array) -> jax.Array:
    """Mean |f_obj(x + d(x))| over the (M, 3) observations under contact code (c,)."""
    object_layers = networks.object_weights(params, params["object_codes"][object_id])
    values, _ = networks.deformed_sdf(object_layers, _deform_layers(params, object_id, code, force), observed)
    return jnp.mean(jnp.abs(values))


@functools.partial(jax.jit, static_argnames=("iterations", "learning_rate"))
def fit_contact_code(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array,
                     init_code: jax.Array, iterations: int, learning_rate: float) -> tuple[jax.Array, jax.Array]:
    """Adam on the contact code (c,), networks frozen: (final code, its loss)."""
    loss = functools.partial(mean_abs_sdf, params, object_id, force, observed)
    code, _ = training.adam_scan(lambda current, _key: loss(current), init_code, jax.random.PRNGKey(0), iterations,
                                 learning_rate)
    return code, loss(code)


_code_deform_layers = jax.jit(_deform_layers)  # the deformation net's layers of the fitted code, once


def estimate(model: TrainedModel, object_id: int, force, observed,
             config: EstimateConfig = EstimateConfig()) -> trimesh.Trimesh | ReconstructionFailure:
    """The whole shape of ``object_id`` under ``force`` (3,) from ``observed`` (N, 3) points (VIRDO's recipe)."""
    force, observed = checked_observation(force, observed)
    if object_id not in model.extras["trained_objects"]:
        trained = ", ".join(map(str, sorted(model.extras["trained_objects"])))
        return ReconstructionFailure(object_id, None, f"object {object_id} has no trained object code "
                                     f"(trained objects: {trained})")
    rng = np.random.default_rng(config.seed)
    init = rng.normal(0.0, config.init_std, model.config.main.contact_code_size).astype(np.float32)
    draw = rng.integers(0, len(observed), config.observed_points)
    params, object_j, force_j = model.params, jnp.int32(object_id), jnp.asarray(force)
    code, _ = fit_contact_code(params, object_j, force_j, jnp.asarray(observed[draw]), jnp.asarray(init),
                               config.iterations, config.learning_rate)
    object_layers = _object_layers(params, object_j)  # generated once, not per chunk of the grid
    deform_layers = _code_deform_layers(params, object_j, code, force_j)
    return mesh_sdf(lambda points: _deformed_sdf(object_layers, deform_layers, points),
                    object_id, None, model.config.render)
