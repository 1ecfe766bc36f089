"""The Shape-Space Deformer: ``fit`` and ``reconstruct`` as every method package exports them.

    model = fit(train, out_dir, preset="cpu", seed=0)     # resumes a run in out_dir
    meshes = reconstruct(model, test.scenes)              # one watertight mesh per scene

See ``ssd_jax.methods`` for the contract, ``model`` for the networks,
``loss`` for the objective, ``train`` for the run on disk and
``ssd_jax.render`` for the template.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import jax.numpy as jnp
import numpy as np
import trimesh

from ssd_jax import render
from ssd_jax.data import Dataset, Scene
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from ssd_jax.ssd import model as ssd_model
from ssd_jax.ssd.config import SSDConfig, preset as make_preset
from ssd_jax.ssd.train import Run, contact_points, load_trivial_contacts, train_ssd

METHOD = "ssd"
SHAPES_PER_CALL = 16  # shapes rendered per compiled call (bounds memory)


def _trained_model(run: Run) -> TrainedModel:
    return TrainedModel(
        method=METHOD,
        params=run.params,
        config=run.config,
        num_params=ssd_model.count_params(run.params)["total"],
        train_seconds=run.train_seconds,
        epochs=int(round(run.epochs)),
        out_dir=str(run.run_dir),
    )


def fit(
    train_set: Dataset,
    out_dir: str | Path,
    preset: str = "cpu",
    seed: int = 0,
    fresh: bool = False,
    progress: bool = True,
) -> TrainedModel:
    """Trains SSD on ``train_set`` (a preset of ``ssd_jax.ssd.config``) into ``out_dir``.

    A finished run in ``out_dir`` with the same config and data is reused, an
    unfinished one resumed; ``fresh`` starts over.
    """
    config = make_preset(preset, seed=seed)
    return _trained_model(train_ssd(train_set, out_dir, config, fresh=fresh, progress=progress))


def render_shapes(
    params: dict,
    config: SSDConfig,
    object_ids: Sequence[int],
    contacts: Sequence[np.ndarray],
    forces: Sequence[np.ndarray],
) -> np.ndarray:
    """(K, V, 3) displaced template vertices of K shapes, rendered SHAPES_PER_CALL at a time."""
    template = render.cylinder_template(
        config.template_vertices, config.template_radius, config.template_height
    )
    vertices = jnp.asarray(template.vertices, jnp.float32)
    padded, masks = render.pad_contacts(list(contacts))
    out = []
    for start in range(0, len(object_ids), SHAPES_PER_CALL):
        chunk = slice(start, start + SHAPES_PER_CALL)
        ids = np.asarray(object_ids[chunk], np.int32)
        count = len(ids)
        pad_to = SHAPES_PER_CALL if len(object_ids) > SHAPES_PER_CALL else count
        fill = lambda a: np.concatenate([a, np.repeat(a[:1], pad_to - count, 0)])  # noqa: E731
        rendered = render.render_vertices(
            params, vertices, fill(ids), fill(padded[chunk]), fill(masks[chunk]),
            fill(np.asarray(forces[chunk], np.float32)),
        )
        out.append(np.asarray(rendered)[:count])
    return np.concatenate(out)


def reconstruct(model: TrainedModel, scenes: Sequence[Scene]) -> list[trimesh.Trimesh | ReconstructionFailure]:
    """One mesh per scene from its object id, contact points and force (a nominal scene: the trivial patch)."""
    patches = load_trivial_contacts(model.out_dir)
    num_objects = int(model.params["alpha"].shape[0])
    config: SSDConfig = model.config
    template = render.cylinder_template(
        config.template_vertices, config.template_radius, config.template_height
    )
    results: list[trimesh.Trimesh | ReconstructionFailure | None] = [None] * len(scenes)
    renderable = []
    for position, scene in enumerate(scenes):
        if scene.object_id >= num_objects:
            results[position] = ReconstructionFailure(
                scene.object_id, scene.deform_id,
                f"object {scene.object_id} has no code (trained on {num_objects} objects)",
            )
        else:
            renderable.append(position)
    if renderable:
        chosen = [scenes[p] for p in renderable]
        vertices = render_shapes(
            model.params, config, [s.object_id for s in chosen],
            [contact_points(s, patches, config.max_contact_points) for s in chosen],
            [s.force for s in chosen],
        )
        for position, scene, shape in zip(renderable, chosen, vertices):
            if np.all(np.isfinite(shape)):
                results[position] = render.to_mesh(shape, template)
            else:
                results[position] = ReconstructionFailure(
                    scene.object_id, scene.deform_id, "non-finite vertices"
                )
    return results


__all__ = ["fit", "reconstruct", "render_shapes", "SSDConfig"]
