"""SSD's meshes (the paper, Sec. III-D): a closed cylinder template displaced by OD.

The template is a closed cylinder along z (the data's long axis), centred at
the origin of the normalised [-1, 1]^3 frame: rings of vertices along the side
and concentric rings on the caps, spaced about evenly, with as many sections
as give about the requested number of vertices (a ``trimesh.Trimesh``). Every
rendered shape keeps the template's faces, so it is watertight whatever OD
does: no marching cubes. A shape with a non-finite vertex is a
``ReconstructionFailure``, never a mesh.

    template = cylinder_template(10_000, radius=0.5, height=2.0)
    vertices = render_vertices(params, template.vertices, object_ids, contacts, masks, forces)
    meshes = reconstruct(model, scenes)          # one mesh (or failure) per scene
    mesh = render(model, object_id, contact, force)
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from ssd_jax.data import Scene
from ssd_jax.data.packing import pad_contacts
from ssd_jax.methods import ReconstructionFailure, TrainedModel, finite_or_failure
from ssd_jax.ssd import model
from ssd_jax.ssd.config import SSDConfig

SHAPES_PER_CALL = 16  # shapes rendered per compiled call (bounds memory)


def _ring_band(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Triangles joining two rings of vertex indices of equal length, quads split in two."""
    a, b = lower, np.roll(lower, -1)
    c, d = upper, np.roll(upper, -1)
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


@functools.lru_cache(maxsize=8)
def _cylinder_arrays(num_vertices: int, radius: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float32 and faces (F, 3) int64 of a structured closed cylinder.

    ``sections`` vertices per ring; side rings spaced along z and cap rings
    spaced radially at about the ring's edge length, so triangles are close
    to isotropic on the side. V = sections * (side rings + 2 cap rings) + 2.
    """
    # V ~ sections^2 (height / (2 pi r) + 1 / pi) with square side cells.
    per_section_sq = height / (2 * np.pi * radius) + 1 / np.pi
    sections = max(8, int(round(np.sqrt(num_vertices / per_section_sq))))
    edge = 2 * np.pi * radius / sections
    side_rings = max(2, int(round(height / edge)) + 1)
    cap_rings = max(1, int(round(radius / edge)))  # rings of a cap, the rim included
    angles = 2 * np.pi * np.arange(sections) / sections
    circle = np.stack([np.cos(angles), np.sin(angles)], 1)
    vertices, rings = [], []

    def add_ring(ring_radius: float, z: float) -> np.ndarray:
        start = sum(len(v) for v in vertices)
        vertices.append(np.column_stack([ring_radius * circle, np.full(sections, z)]))
        return np.arange(start, start + sections)

    bottom, top = -height / 2, height / 2
    for z in np.linspace(bottom, top, side_rings):
        rings.append(add_ring(radius, z))
    faces = [_ring_band(lower, upper) for lower, upper in zip(rings[:-1], rings[1:])]
    for z, rim, outward in ((bottom, rings[0], False), (top, rings[-1], True)):
        previous = rim
        for j in range(cap_rings - 1, 0, -1):
            ring = add_ring(radius * j / cap_rings, z)
            band = _ring_band(previous, ring)
            faces.append(band if outward else band[:, ::-1])
            previous = ring
        centre = sum(len(v) for v in vertices)
        vertices.append(np.array([[0.0, 0.0, z]]))
        fan = np.stack([previous, np.roll(previous, -1), np.full(sections, centre)], 1)
        faces.append(fan if outward else fan[:, ::-1])
    return np.concatenate(vertices).astype(np.float32), np.concatenate(faces).astype(np.int64)


def cylinder_template(num_vertices: int = 10_000, radius: float = 0.5, height: float = 2.0) -> trimesh.Trimesh:
    """A watertight closed cylinder along z with about ``num_vertices`` vertices, outward normals."""
    if num_vertices < 1 or radius <= 0 or height <= 0:
        raise ValueError(
            f"cylinder template needs num_vertices >= 1, radius > 0, height > 0; got "
            f"{num_vertices}, {radius}, {height}"
        )
    vertices, faces = _cylinder_arrays(int(num_vertices), float(radius), float(height))
    return trimesh.Trimesh(vertices.copy(), faces.copy(), process=False)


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
      template_vertices: (V, 3) float32.
      object_ids: (K,) int32.
      contacts: (K, C, 3) float32 contact points, padded.
      contact_masks: (K, C) bool, True for real contact points.
      forces: (K, 3) float32.

    Returns:
      (K, V, 3) float32 vertices x + OD(x) of each shape.
    """

    z = model.force_code(params, contacts, contact_masks, forces)
    points = jnp.broadcast_to(template_vertices, (object_ids.shape[0], *template_vertices.shape))
    return points + model.displace(params, object_ids, z, points)


def to_mesh(vertices: np.ndarray, template: trimesh.Trimesh) -> trimesh.Trimesh:
    """A mesh with the template's faces at the given (V, 3) vertices (watertight like the template)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.shape != template.vertices.shape:
        raise ValueError(f"vertices have shape {vertices.shape}, template has {template.vertices.shape}")
    return trimesh.Trimesh(vertices, template.faces.copy(), process=False)


def template_of(config: SSDConfig) -> trimesh.Trimesh:
    """The config's cylinder template."""
    return cylinder_template(config.template_vertices, config.template_radius, config.template_height)


def render_shapes(
    params: dict,
    config: SSDConfig,
    object_ids: Sequence[int],
    contacts: Sequence[np.ndarray],
    forces: Sequence[np.ndarray],
) -> np.ndarray:
    """(K, V, 3) displaced template vertices of K shapes, rendered SHAPES_PER_CALL at a time."""
    vertices = jnp.asarray(template_of(config).vertices, jnp.float32)
    padded, masks = pad_contacts(list(contacts))
    out = []
    for start in range(0, len(object_ids), SHAPES_PER_CALL):
        chunk = slice(start, start + SHAPES_PER_CALL)
        ids = np.asarray(object_ids[chunk], np.int32)
        count = len(ids)
        pad_to = SHAPES_PER_CALL if len(object_ids) > SHAPES_PER_CALL else count
        fill = lambda a: np.concatenate([a, np.repeat(a[:1], pad_to - count, 0)])  # noqa: E731
        rendered = render_vertices(
            params, vertices, fill(ids), fill(padded[chunk]), fill(masks[chunk]),
            fill(np.asarray(forces[chunk], np.float32)),
        )
        out.append(np.asarray(rendered)[:count])
    return np.concatenate(out)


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
        template = template_of(model.config)
        chosen = [requests[p] for p in renderable]
        vertices = render_shapes(model.params, model.config, *map(list, zip(*chosen)))
        for position, shape in zip(renderable, vertices):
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
