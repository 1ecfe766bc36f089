"""SSD's meshes (the paper, Sec. III-D): each object's template displaced by OD.

The templates (``ssd_jax.ssd.template``: the paper's shared cylinder, or an
envelope of each object's nominal surface) are kept with the model
(``extras["templates"]``). Every rendered shape keeps its template's faces, so
it is watertight whatever OD does: no marching cubes. A shape with a
non-finite vertex is a ``ReconstructionFailure``, never a mesh.

    template = template_for(model, object_id)
    vertices = render_vertices(params, template_vertices, object_ids, contacts, masks, forces)
    meshes = reconstruct(model, scenes)          # one mesh (or failure) per scene
    mesh = render(model, object_id, contact, force)
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from ssd_jax.data import Scene
from ssd_jax.data.packing import pad_contacts
from ssd_jax.methods import ReconstructionFailure, TrainedModel, finite_or_failure
from ssd_jax.ssd import model
from ssd_jax.ssd.template import pad_vertices

SHAPES_PER_CALL = 16  # shapes rendered per compiled call (bounds memory)


@jax.jit
def render_vertices(
    params: dict,
    template_vertices: jax.Array,
    object_ids: jax.Array,
    contacts: jax.Array,
    contact_masks: jax.Array,
    forces: jax.Array,
) -> jax.Array:
    """Displaced template vertices for K shapes in one call.

    Args:
      params: SSD parameters.
      template_vertices: (V, 3) float32, one template for every shape, or (K, V, 3), shape k's.
      object_ids: (K,) int32.
      contacts: (K, C, 3) float32 contact points, padded.
      contact_masks: (K, C) bool, True for real contact points.
      forces: (K, 3) float32.

    Returns:
      (K, V, 3) float32 vertices x + OD(x) of each shape.
    """

    z = model.force_code(params, contacts, contact_masks, forces)
    points = jnp.broadcast_to(template_vertices, (object_ids.shape[0], *template_vertices.shape[-2:]))
    return points + model.displace(params, object_ids, z, points)


def to_mesh(vertices: np.ndarray, template: trimesh.Trimesh) -> trimesh.Trimesh:
    """A mesh with the template's faces at the given (V, 3) vertices (watertight like the template)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.shape != template.vertices.shape:
        raise ValueError(f"vertices have shape {vertices.shape}, template has {template.vertices.shape}")
    return trimesh.Trimesh(vertices, template.faces.copy(), process=False)


def template_for(model: TrainedModel, object_id: int) -> trimesh.Trimesh:
    """The template of a trained object (``extras["templates"]``)."""
    return model.extras["templates"][object_id]


def render_shapes(
    params: dict,
    templates: dict[int, trimesh.Trimesh],
    object_ids: Sequence[int],
    contacts: Sequence[np.ndarray],
    forces: Sequence[np.ndarray],
) -> list[np.ndarray]:
    """Shape k's (V_k, 3) displaced vertices of its object's template (``templates``: object id ->
    mesh), for K shapes, rendered SHAPES_PER_CALL at a time (the templates padded to the longest)."""
    width = max(len(templates[o].vertices) for o in set(object_ids))
    rows = {o: pad_vertices(np.asarray(templates[o].vertices, np.float32), width) for o in set(object_ids)}
    padded, masks = pad_contacts(list(contacts))
    out = []
    for start in range(0, len(object_ids), SHAPES_PER_CALL):
        chunk = slice(start, start + SHAPES_PER_CALL)
        ids = np.asarray(object_ids[chunk], np.int32)
        count = len(ids)
        pad_to = SHAPES_PER_CALL if len(object_ids) > SHAPES_PER_CALL else count
        fill = lambda a: np.concatenate([a, np.repeat(a[:1], pad_to - count, 0)])  # noqa: E731
        rendered = render_vertices(
            params, fill(np.stack([rows[o] for o in ids.tolist()])), fill(ids), fill(padded[chunk]),
            fill(masks[chunk]), fill(np.asarray(forces[chunk], np.float32)),
        )
        out.extend(np.asarray(rendered)[:count])
    return [shape[: len(templates[o].vertices)] for shape, o in zip(out, object_ids)]


def nominal_contact(patches: dict[int, np.ndarray], object_id: int) -> np.ndarray:
    """The contact set of a nominal scene: the object's trivial patch (any patch if it has none:
    the force is zero)."""
    return patches[object_id] if object_id in patches else patches[min(patches)]


def subsample_contact(contact: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` evenly spaced points of a contact set (a fixed rule)."""
    if len(contact) > max_points:
        contact = contact[np.linspace(0, len(contact) - 1, max_points).round().astype(int)]
    return contact


def contact_points(scene: Scene, patches: dict[int, np.ndarray], max_points: int) -> np.ndarray:
    """The contact set the force encoder sees: the scene's, or the object's trivial patch if nominal."""
    contact = nominal_contact(patches, scene.object_id) if scene.is_nominal else scene.contact
    return subsample_contact(contact, max_points)


def _untrained(model: TrainedModel, object_id: int, deform_id: int | None) -> ReconstructionFailure:
    trained = sorted(model.extras["trained_objects"])
    return ReconstructionFailure(object_id, deform_id, f"object {object_id} has no trained code (trained "
                                 f"objects: {', '.join(map(str, trained))})")


def _shapes(model: TrainedModel, requests: list[tuple[int, np.ndarray, np.ndarray]],
            labels: list[tuple[int, int | None]]) -> list[trimesh.Trimesh | ReconstructionFailure]:
    """Meshes of (object id, contact, force) requests; ``labels`` name them in failures."""
    results: list = [None] * len(requests)
    renderable = []
    for position, ((object_id, _, force), label) in enumerate(zip(requests, labels)):
        if object_id not in model.extras["trained_objects"]:
            results[position] = _untrained(model, *label)
        elif not np.all(np.isfinite(force)):
            results[position] = ReconstructionFailure(*label, "non-finite force")
        else:
            renderable.append(position)
    if renderable:
        templates = model.extras["templates"]
        chosen = [requests[p] for p in renderable]
        vertices = render_shapes(model.params, templates, *map(list, zip(*chosen)))
        for position, shape in zip(renderable, vertices):
            template = templates[requests[position][0]]
            results[position] = finite_or_failure(to_mesh(shape, template), *labels[position])
    return results


def reconstruct(model: TrainedModel, scenes: Sequence[Scene]) -> list[trimesh.Trimesh | ReconstructionFailure]:
    """One mesh per scene from its object id, contact points and force (a nominal scene: the trivial patch)."""
    patches = model.extras["trivial_contacts"]
    max_points = model.config.max_contact_points
    requests = [(s.object_id, contact_points(s, patches, max_points), s.force) for s in scenes]
    return _shapes(model, requests, [s.key for s in scenes])


def render(model: TrainedModel, object_id: int, contact: np.ndarray | None,
           force: np.ndarray) -> trimesh.Trimesh | ReconstructionFailure:
    """One shape: ``contact`` (C, 3) (None: the object's nominal patch) under ``force`` (3,)."""
    patches = model.extras["trivial_contacts"]
    if object_id not in model.extras["trained_objects"]:
        return _untrained(model, object_id, None)
    if contact is None:
        if object_id not in patches:
            return ReconstructionFailure(object_id, None, f"object {object_id} has no nominal "
                                         "contact patch in the run; give contact points")
        contact = patches[object_id]
    contact = subsample_contact(np.asarray(contact, np.float32), model.config.max_contact_points)
    force = np.asarray(force, np.float32)
    return _shapes(model, [(object_id, contact, force)], [(object_id, None)])[0]
