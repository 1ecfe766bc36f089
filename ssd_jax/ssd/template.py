"""SSD's templates: the closed meshes whose vertices OD displaces (the paper, Sec. III-D).

Two kinds (``SSDConfig.template``):

  cylinder  the paper's: one closed cylinder along z (the data's long axis), centred at the
            origin of the normalised frame, shared by every object: rings of vertices along
            the side and concentric rings on the caps, spaced about evenly.
  envelope  one template per object, shaped by its nominal surface: the level set at distance
            ``template_offset`` of the nominal scene's surface cloud (marching cubes of the
            unsigned distance on a grid, its largest component). It covers the object at a
            margin, so the vertices spread over the object by its area, the ends and bowls
            included, and OD moves each by a short distance. Built once when training starts
            (or when a new object is adapted) and kept in the run (``TEMPLATES_FILE``).

Every template is a watertight ``trimesh.Trimesh`` with outward normals, and a rendered shape
keeps its faces, so it is watertight whatever OD does.

    mesh = cylinder_template(10_000, radius=0.5, height=2.0)
    mesh = envelope_template(nominal_scene.surface, offset=0.1, num_vertices=10_000)
    templates = object_templates(dataset, config)       # object id -> mesh
    rows = stacked_rows(templates, num_rows)            # the loss's {"vertices", "counts"} arrays
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import skimage.measure
import trimesh
from scipy.spatial import cKDTree

from ssd_jax.data import DataError, Dataset, Scene
from ssd_jax.data.checked_npz import INTEGER, REAL, ArraySpec, read_arrays
from ssd_jax.io import write_atomically
from ssd_jax.ssd.config import SSDConfig

TEMPLATES_FILE = "templates.npz"
ENVELOPE_FIRST_SPACING = 0.03  # grid spacing of the envelope's first pass, normalised units
ENVELOPE_MARGIN = 0.05  # grid cells beyond the level set on every side, normalised units
ENVELOPE_MAX_CELLS = 40_000_000  # the largest distance grid an envelope may need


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


def _level_set_mesh(tree: cKDTree, low: np.ndarray, high: np.ndarray, offset: float,
                    spacing: float) -> trimesh.Trimesh:
    """The largest component of the marching-cubes surface at distance ``offset`` from the
    tree's points, on a grid of ``spacing`` over the box [low, high]."""
    axes = [np.arange(a, b + spacing, spacing) for a, b in zip(low, high)]
    cells = int(np.prod([len(axis) for axis in axes]))
    if cells > ENVELOPE_MAX_CELLS:
        raise ValueError(f"envelope template: a grid of {cells:,} cells at spacing {spacing:.4g} is more than "
                         f"{ENVELOPE_MAX_CELLS:,}; ask for fewer vertices or a smaller offset")
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    distance, _ = tree.query(grid)
    volume = distance.reshape([len(axis) for axis in axes])
    vertices, faces, _, _ = skimage.measure.marching_cubes(volume, offset, spacing=(spacing,) * 3)
    mesh = trimesh.Trimesh(vertices + low, faces, process=True)
    return max(mesh.split(only_watertight=False), key=lambda part: part.area)


def envelope_template(surface: np.ndarray, offset: float, num_vertices: int) -> trimesh.Trimesh:
    """The closed surface at distance ``offset`` of a surface cloud, with about ``num_vertices``
    vertices: watertight, outward normals.

    Args:
      surface: (S, 3) points on the object's surface (its nominal scene's ``surface``).
      offset: the distance of the level set from the points, normalised units; it must exceed
        the cloud's largest gap, or the level set has holes (refused).
      num_vertices: the vertex count to aim for: the grid spacing is set from a first, coarse
        pass (marching cubes' vertex count goes as 1 / spacing^2).

    Raises:
      ValueError: a non-positive offset or count, too few points, or a level set that is not
        one closed surface.
    """
    surface = np.asarray(surface, np.float64)
    if not offset > 0 or num_vertices < 1:
        raise ValueError(f"envelope template needs offset > 0 and num_vertices >= 1; got {offset}, {num_vertices}")
    if surface.ndim != 2 or surface.shape[1] != 3 or len(surface) < 4:
        raise ValueError(f"envelope template needs (S, 3) surface points, S >= 4; got shape {surface.shape}")
    tree = cKDTree(surface)
    low, high = surface.min(0) - offset - ENVELOPE_MARGIN, surface.max(0) + offset + ENVELOPE_MARGIN
    first = _level_set_mesh(tree, low, high, offset, ENVELOPE_FIRST_SPACING)
    spacing = ENVELOPE_FIRST_SPACING * np.sqrt(len(first.vertices) / num_vertices)
    spacing = min(spacing, offset / 2)
    mesh = _level_set_mesh(tree, low, high, offset, spacing)
    if not mesh.is_watertight:
        raise ValueError(f"envelope template at offset {offset}: the level set is not closed")
    reach, _ = cKDTree(mesh.vertices).query(surface)
    if reach.max() > offset + 2 * spacing:
        raise ValueError(f"envelope template at offset {offset}: its largest closed part leaves surface points "
                         f"{reach.max():.3g} from it (the cloud has gaps wider than twice the offset)")
    trimesh.repair.fix_normals(mesh)
    if mesh.volume <= 0:
        mesh.invert()
    return trimesh.Trimesh(mesh.vertices.astype(np.float32), mesh.faces.astype(np.int64), process=False)


def template_source(dataset: Dataset, object_id: int) -> Scene:
    """The scene an object's envelope is built from: its nominal scene, else its first one."""
    scenes = [s for s in dataset if s.object_id == object_id]
    if not scenes:
        raise DataError(f"object {object_id} has no scene to build its template from")
    return next((s for s in scenes if s.is_nominal), scenes[0])


def object_template(scene: Scene, config: SSDConfig) -> trimesh.Trimesh:
    """The config's template of the object of ``scene`` (its envelope, or the shared cylinder)."""
    if config.template == "cylinder":
        return cylinder_template(config.template_vertices, config.template_radius, config.template_height)
    return envelope_template(scene.surface, config.template_offset, config.template_vertices)


def object_templates(dataset: Dataset, config: SSDConfig) -> dict[int, trimesh.Trimesh]:
    """Object id -> template, for every object of ``dataset``."""
    return {o: object_template(template_source(dataset, o), config) for o in dataset.object_ids}


def stacked_rows(templates: dict[int, trimesh.Trimesh], num_rows: int) -> dict[str, np.ndarray]:
    """The templates as the loss reads them, one row per object code.

    Returns:
      {"vertices": (num_rows, V, 3) float32, row o the vertices of object o's template padded to
       the largest V by repeating its first vertex, "counts": (num_rows,) int32 real vertices per
       row}. A row without a template (an object not trained) repeats the first template's; no
       scene draws from it.
    """
    if not templates or min(templates) < 0 or max(templates) >= num_rows:
        raise ValueError(f"templates of objects {sorted(templates)} do not fit {num_rows} rows")
    first = templates[min(templates)]
    meshes = [templates.get(row, first) for row in range(num_rows)]
    width = max(len(mesh.vertices) for mesh in meshes)
    vertices = np.stack([pad_vertices(np.asarray(mesh.vertices, np.float32), width) for mesh in meshes])
    return {"vertices": vertices, "counts": np.array([len(mesh.vertices) for mesh in meshes], np.int32)}


def pad_vertices(vertices: np.ndarray, count: int) -> np.ndarray:
    """(count, 3): ``vertices`` (V, 3) followed by copies of its first row."""
    return np.concatenate([vertices, np.repeat(vertices[:1], count - len(vertices), 0)])


def save_templates(templates: dict[int, trimesh.Trimesh], path: Path) -> None:
    """Writes per-object templates as one ``.npz`` (ids, counts, the vertices and faces joined), atomically."""
    ids = sorted(templates)
    arrays = {
        "object_ids": np.array(ids, np.int64),
        "vertex_counts": np.array([len(templates[o].vertices) for o in ids], np.int64),
        "face_counts": np.array([len(templates[o].faces) for o in ids], np.int64),
        "vertices": np.concatenate([np.asarray(templates[o].vertices, np.float32) for o in ids]),
        "faces": np.concatenate([np.asarray(templates[o].faces, np.int64) for o in ids]),
    }

    def write(stream) -> None:
        np.savez(stream, **arrays)

    write_atomically(path, write)


def load_templates(path: Path) -> dict[int, trimesh.Trimesh]:
    """The templates ``save_templates`` wrote; a DataError naming the file and field where they are
    not such templates (``ssd_jax.data.checked_npz``)."""
    fields = {"object_ids": ArraySpec(INTEGER, ("n",), minimum=0),
              "vertex_counts": ArraySpec(INTEGER, ("n",), minimum=3),
              "face_counts": ArraySpec(INTEGER, ("n",), minimum=1),
              "vertices": ArraySpec(REAL, (None, 3)), "faces": ArraySpec(INTEGER, (None, 3), minimum=0)}
    arrays = read_arrays(path, fields, kind="file of templates")
    vertex_counts, face_counts = arrays["vertex_counts"], arrays["face_counts"]
    if vertex_counts.sum() != len(arrays["vertices"]) or face_counts.sum() != len(arrays["faces"]):
        raise DataError(f"{path}: field 'vertex_counts' or 'face_counts' does not add up to the rows of "
                        "'vertices' or 'faces'")
    if len(set(arrays["object_ids"].tolist())) != len(arrays["object_ids"]):
        raise DataError(f"{path}: field 'object_ids' repeats an id")
    vertex_starts = np.concatenate([[0], np.cumsum(vertex_counts)])
    face_starts = np.concatenate([[0], np.cumsum(face_counts)])
    templates = {}
    for k, object_id in enumerate(arrays["object_ids"].tolist()):
        vertices = arrays["vertices"][vertex_starts[k]:vertex_starts[k + 1]].astype(np.float32)
        faces = arrays["faces"][face_starts[k]:face_starts[k + 1]].astype(np.int64)
        if faces.max() >= len(vertices):
            raise DataError(f"{path}: field 'faces' of object {object_id} indexes vertex {int(faces.max())} "
                            f"of {len(vertices)}")
        templates[object_id] = trimesh.Trimesh(vertices, faces, process=False)
    return templates
