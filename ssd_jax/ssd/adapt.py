"""A new object without retraining: fit only its object code alpha, the networks frozen.

    adapted = adapt(model, nominal_scene, deformed_scenes=())   # a TrainedModel that knows the object

The trained SSD's force encoder, hyper-network and OD stay as they are; the
new object gets its template (the config's: an envelope is built from its
nominal scene, ``ssd_jax.ssd.template``) and a code row (started at the mean of the trained codes) and
only that row is fitted by Adam on the SSD loss over its scenes (the nominal
one and any deformed ones, every scene in every step, fresh point draws each
step). ``AdaptConfig.finetune_steps`` optionally follows with steps on the
parts named by ``finetune_parts`` (default every parameter: alpha, the force
encoder, Psi and OD) over the same scenes, at a small rate (alpha's own rate
``finetune_code_lr`` where set: with ``code_steps`` 0, code and networks are
fitted together in one loop, one compilation instead of two). The nominal scene's contact
patch follows training's rule (``train.trivial_contacts``) at the trained
patches' size. The adapted model renders the new object like any trained
one, and where the run keeps scene records (``ssd_jax.retrieval``) the new
object's scenes join it, so that ``estimate`` starts from them too; its
``train_seconds`` is the adaptation's wall time.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Sequence

import jax
import jax.numpy as jnp

from ssd_jax import retrieval, training
from ssd_jax.data import Dataset, Scene
from ssd_jax.methods import TrainedModel, check_new_object
from ssd_jax.ssd import model as ssd_model
from ssd_jax.ssd.config import SSDConfig
from ssd_jax.ssd.template import object_template, stacked_rows
from ssd_jax.ssd.train import batch_loss, check_training_set, scene_arrays, scene_records, trivial_contacts


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
    """Settings of the adaptation."""

    code_steps: int = 300  # Adam steps on the new object's code
    code_lr: float = 1e-2  # their rate
    finetune_steps: int = 0  # then Adam steps on the ``finetune_parts`` (0: none)
    finetune_lr: float = 1e-5  # their rate
    finetune_parts: tuple[str, ...] = ssd_model.PARTS  # the parameters they fit (``model.PARTS``)
    finetune_code_lr: float | None = None  # alpha's rate in them (None: ``finetune_lr``)
    seed: int = 0  # the point draws

    def __post_init__(self):
        for name in ("code_steps", "finetune_steps"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"AdaptConfig.{name} must be an integer >= 0, got {getattr(self, name)!r}")
        if not (self.code_lr > 0 and self.finetune_lr > 0):
            raise ValueError("AdaptConfig: code_lr and finetune_lr must be > 0")
        if self.finetune_code_lr is not None and not self.finetune_code_lr > 0:
            raise ValueError(f"AdaptConfig.finetune_code_lr must be > 0 or None, got {self.finetune_code_lr!r}")
        parts = self.finetune_parts
        if (not isinstance(parts, tuple) or not parts or len(set(parts)) != len(parts)
                or not set(parts) <= set(ssd_model.PARTS)):
            raise ValueError(f"AdaptConfig.finetune_parts must be distinct names of {ssd_model.PARTS}, "
                             f"got {parts!r}")
        if self.finetune_code_lr is not None and "alpha" not in parts:
            raise ValueError("AdaptConfig.finetune_code_lr is alpha's rate: finetune_parts must hold 'alpha'")
        if not (self.code_steps or (self.finetune_steps and "alpha" in parts)):
            raise ValueError("AdaptConfig: nothing fits the new object's code (code_steps 0 and no fine-tuning "
                             "of 'alpha')")

    def finetune_rates(self) -> tuple[float, ...]:
        """The fine-tuning's learning rate of each of ``finetune_parts``, in their order."""
        code_lr = self.finetune_lr if self.finetune_code_lr is None else self.finetune_code_lr
        return tuple(code_lr if part == "alpha" else self.finetune_lr for part in self.finetune_parts)


def adaptation_set(model: TrainedModel, nominal_scene: Scene, deformed_scenes: Sequence[Scene]) -> Dataset:
    """The new object's scenes as a Dataset, refused (DataError) unless they fit an adaptation."""
    check_new_object(model.extras["trained_objects"], nominal_scene, deformed_scenes)
    dataset = Dataset((nominal_scene, *deformed_scenes))
    check_training_set(dataset)
    return dataset


def with_code_row(params: dict, object_id: int, trained_objects) -> dict:
    """``params`` with an ``alpha`` row for ``object_id`` (``training.with_new_code_row``)."""
    return {**params, "alpha": training.with_new_code_row(params["alpha"], object_id, trained_objects)}


@functools.partial(jax.jit, static_argnames=("config", "steps", "learning_rate", "parts"))
def _fit(params: dict, batch: dict, key: jax.Array, object_id: jax.Array, config: SSDConfig, steps: int,
         learning_rate: float | tuple[float, ...], parts: tuple[str, ...] | None) -> tuple[dict, jax.Array]:
    """``steps`` Adam steps on the batch's SSD loss: on alpha[object_id] alone (``parts`` None), or on
    the named parts of the parameters (``model.PARTS``), the others frozen, each part at its own
    ``learning_rate`` (one per part, in their order)."""
    def full(trainable):
        if parts is None:
            return {**params, "alpha": params["alpha"].at[object_id].set(trainable)}
        return {**params, **trainable}

    def loss(trainable, step_key):
        return batch_loss(config, full(trainable), batch, step_key)[0]

    if parts is None:
        start, rates = params["alpha"][object_id], learning_rate
    else:
        start, rates = {part: params[part] for part in parts}, dict(zip(parts, learning_rate, strict=True))
    trained, losses = training.adam_scan(loss, start, key, steps, rates)
    return full(trained), losses


def adapt(model: TrainedModel, nominal_scene: Scene, deformed_scenes: Sequence[Scene] = (),
          config: AdaptConfig = AdaptConfig()) -> TrainedModel:
    """A model that also knows ``nominal_scene``'s object, from its scenes, without retraining."""
    if model.method != "ssd":
        raise ValueError(f"adapt is SSD's; got a {model.method!r} model")
    started = time.perf_counter()
    dataset = adaptation_set(model, nominal_scene, deformed_scenes)
    object_id = nominal_scene.object_id
    trained_patches = model.extras["trivial_contacts"]
    patch_size = len(next(iter(trained_patches.values()))) if trained_patches else 0
    patch_rule = dataclasses.replace(model.config, trivial_contact_points=patch_size)
    patches = {**trained_patches, object_id: trivial_contacts(dataset, patch_rule)[object_id]}
    templates = {**model.extras["templates"], object_id: object_template(nominal_scene, model.config)}
    params = with_code_row(model.params, object_id, model.extras["trained_objects"])
    batch = {"scenes": scene_arrays(dataset, patches, model.config, templates),
             "template": jax.device_put(stacked_rows(templates, params["alpha"].shape[0])),
             "index": jnp.arange(len(dataset), dtype=jnp.int32)}
    key = jax.random.PRNGKey(config.seed)
    if config.code_steps:
        params, _ = _fit(params, batch, key, jnp.int32(object_id), model.config, config.code_steps,
                         config.code_lr, None)
    if config.finetune_steps:
        params, _ = _fit(params, batch, jax.random.fold_in(key, 1), jnp.int32(object_id), model.config,
                         config.finetune_steps, config.finetune_rates(), config.finetune_parts)
    jax.block_until_ready(params)
    memory = model.extras.get("scene_memory")
    if memory is not None:
        memory = retrieval.joined(memory, scene_records(dataset, patches, model.config))
    return dataclasses.replace(
        model, params=params, num_params=ssd_model.count_params(params)["total"],
        train_seconds=time.perf_counter() - started, epochs=0,
        extras={**model.extras, "trivial_contacts": patches, "templates": templates, "scene_memory": memory,
                "trained_objects": frozenset({*model.extras["trained_objects"], object_id})})

