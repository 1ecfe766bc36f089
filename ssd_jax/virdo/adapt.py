"""A new object without retraining, for VIRDO: fit only its object code, every network frozen.

    adapted = adapt(model, nominal_scene, deformed_scenes=())   # a TrainedModel that knows the object

VIRDO's object code enters both of its hyper-networks: the object SDF's
(stage 1) and, beside the force code, the deformation's (stage 2). The new
object gets a code row (started at the mean of the trained codes,
``ssd_jax.training.with_new_code_row``) and only that row is fitted, by Adam
on stage 1's loss on its nominal scene plus the mean of stage 2's loss over
its deformed scenes (the losses the networks were trained with, each step one
fresh draw of each stage's ``points_per_step`` query points per scene), the
way DeepSDF fits a shape code at test time. The force encoder, both
hyper-networks and the other codes stay as trained. The adapted model renders
the new object like any trained one; its ``train_seconds`` is the
adaptation's wall time.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Sequence

import jax
import jax.numpy as jnp

from ssd_jax import training
from ssd_jax.data import Dataset, Scene
from ssd_jax.methods import TrainedModel, check_new_object
from ssd_jax.virdo import model as virdo_model
from ssd_jax.virdo.config import VirdoConfig
from ssd_jax.virdo.data import PackedScenes, pack, scene_batch
from ssd_jax.virdo.loss import main_loss, pretrain_loss
from ssd_jax.virdo.train import check_training_set


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
    """Settings of VIRDO's adaptation (the same defaults as SSD's code fit)."""

    code_steps: int = 300  # Adam steps on the new object's code
    code_lr: float = 1e-2  # their rate
    seed: int = 0  # the point draws

    def __post_init__(self):
        if not isinstance(self.code_steps, int) or self.code_steps < 0:
            raise ValueError(f"AdaptConfig.code_steps must be an integer >= 0, got {self.code_steps!r}")
        if not self.code_lr > 0:
            raise ValueError(f"AdaptConfig.code_lr must be > 0, got {self.code_lr!r}")


def adaptation_loss(row: jax.Array, params: dict, object_id: jax.Array, nominal: PackedScenes,
                    deformed: PackedScenes | None, config: VirdoConfig, key: jax.Array) -> jax.Array:
    """Stage 1's loss on the nominal scene plus the mean of stage 2's over the deformed ones, with
    ``row`` (object_code_size,) as the object's code and every network frozen."""
    codes = params["object_codes"].at[object_id].set(row)
    nominal_key, deformed_key = jax.random.split(key)
    shape = {"object_codes": codes, "object_net": params["object_net"]}
    batch = scene_batch(nominal, None, jnp.int32(0), nominal_key, config.pretrain.points_per_step)
    total = pretrain_loss(shape, {}, batch, config)[0]
    if deformed is None:
        return total
    networks = {"object_codes": codes, "force_net": params["force_net"], "deform_net": params["deform_net"]}

    def one(index, scene_key):
        scene = scene_batch(deformed, nominal, index, scene_key, config.main.points_per_step)
        return main_loss(networks, {"object_net": params["object_net"]}, scene, config)[0]

    count = deformed.num_scenes
    return total + jnp.mean(jax.vmap(one)(jnp.arange(count), jax.random.split(deformed_key, count)))


@functools.partial(jax.jit, static_argnames=("config", "steps", "learning_rate"))
def _fit_code(params: dict, object_id: jax.Array, nominal: PackedScenes, deformed: PackedScenes | None,
              key: jax.Array, config: VirdoConfig, steps: int, learning_rate: float) -> tuple[jax.Array, jax.Array]:
    """(fitted code row, (steps,) losses): ``steps`` Adam steps on ``adaptation_loss``."""
    loss = lambda row, step_key: adaptation_loss(row, params, object_id, nominal, deformed, config,  # noqa: E731
                                                 step_key)
    return training.adam_scan(loss, params["object_codes"][object_id], key, steps, learning_rate)


def adapt(model: TrainedModel, nominal_scene: Scene, deformed_scenes: Sequence[Scene] = (),
          config: AdaptConfig = AdaptConfig()) -> TrainedModel:
    """A VIRDO model that also knows ``nominal_scene``'s object, from its scenes, without retraining."""
    if model.method != "virdo":
        raise ValueError(f"this adapt is VIRDO's; got a {model.method!r} model")
    started = time.perf_counter()
    check_new_object(model.extras["trained_objects"], nominal_scene, deformed_scenes)
    check_training_set(Dataset((nominal_scene, *deformed_scenes)))
    object_id = nominal_scene.object_id
    codes = training.with_new_code_row(model.params["object_codes"], object_id, model.extras["trained_objects"])
    params = {**model.params, "object_codes": codes}
    nominal = pack([nominal_scene])
    deformed = pack(list(deformed_scenes), [0] * len(deformed_scenes)) if deformed_scenes else None
    if config.code_steps:
        row, _ = _fit_code(params, jnp.int32(object_id), nominal, deformed, jax.random.PRNGKey(config.seed),
                           model.config, config.code_steps, config.code_lr)
        params = {**params, "object_codes": codes.at[object_id].set(row)}
    jax.block_until_ready(params)
    counts = virdo_model.parameter_counts(model.config, int(params["object_codes"].shape[0]))
    return dataclasses.replace(
        model, params=params, num_params=int(counts["total"]), train_seconds=time.perf_counter() - started,
        epochs=0, extras={**model.extras,
                          "trained_objects": frozenset({*model.extras["trained_objects"], object_id})})
