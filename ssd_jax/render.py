"""Explicit shape rendering (the paper, Sec. III-D): displace a closed cylinder template by OD.

The template is a closed cylinder along z (the data's long axis), centred at
the origin of the normalised [-1, 1]^3 frame: rings of vertices along the side
and concentric rings on the caps, spaced about evenly, with as many sections
as give about the requested number of vertices (a ``trimesh.Trimesh``). Every rendered shape keeps the template's faces, so it is watertight
whatever OD does: no marching cubes.

    template = cylinder_template(10_000, radius=0.5, height=2.0)
    vertices = render_vertices(params, template.vertices, object_ids, contacts, masks, forces)
    meshes = [to_mesh(v, template) for v in vertices]; export_ply(meshes[0], "shape.ply")
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from ssd_jax.ssd import model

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

    def one(object_id, contact, mask, force):
        z = model.force_code(params, contact, mask, force)
        return template_vertices + model.displace(params, object_id, z, template_vertices)

    return jax.vmap(one)(object_ids, contacts, contact_masks, forces)


def to_mesh(vertices: np.ndarray, template: trimesh.Trimesh) -> trimesh.Trimesh:
    """A mesh with the template's faces at the given (V, 3) vertices (watertight like the template)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.shape != template.vertices.shape:
        raise ValueError(f"vertices have shape {vertices.shape}, template has {template.vertices.shape}")
    return trimesh.Trimesh(vertices, template.faces.copy(), process=False)


def export_ply(mesh: trimesh.Trimesh, path: str | os.PathLike) -> Path:
    """Writes a mesh as binary PLY, creating parent folders; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path, file_type="ply")
    return path


def pad_contacts(contacts: list[np.ndarray], size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pads contact sets into (K, C, 3) float32 and a (K, C) bool mask.

    ``size`` defaults to the largest set rounded up to a power of two (so few
    distinct shapes are ever compiled). Every set needs at least one point.
    """
    for position, contact in enumerate(contacts):
        if len(contact) == 0:
            raise ValueError(f"contact set {position} is empty; a shape needs contact points")
    largest = max(len(c) for c in contacts)
    size = size if size is not None else 1 << max(0, int(np.ceil(np.log2(largest))))
    if size < largest:
        raise ValueError(f"pad size {size} is smaller than the largest contact set ({largest})")
    padded = np.zeros((len(contacts), size, 3), np.float32)
    mask = np.zeros((len(contacts), size), bool)
    for k, contact in enumerate(contacts):
        padded[k, : len(contact)] = contact
        mask[k, : len(contact)] = True
    return padded, mask
