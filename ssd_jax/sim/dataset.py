"""The simulated dataset: presets, the per-object simulation, Scenes, and the on-disk cache.

For every object of a preset:

1. mesh the utensil (``geometry``) and build its clamped P2 elastic body
   (``fem``), the handle's grasped region fixed; factorise the stiffness once;
2. make its load cases (``loads``) and solve them all at once at a reference
   Young's modulus; the object's modulus is then set so that its largest
   deflection over all load cases is ``target_deflection`` of its length
   (linear elasticity: displacement scales with 1/E), so every utensil bends
   visibly under its largest force and measurably under its smallest;
3. normalise once per object, over the nominal and every deformed surface,
   into [-1, 1]^3 with a margin (metres = normalised * scale, about the
   centre of the object's bounding box);
4. sample every state (``sampling``) and build validated ``Scene`` objects.

Random streams are keyed by (seed, object, scene), so a preset and seed give
identical arrays on every run.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ssd_jax.data import Dataset, Scene, save
from ssd_jax.sim.fem import ElasticBody, SurfaceMesh
from ssd_jax.sim.geometry import Utensil, utensil_mesh, utensils
from ssd_jax.sim.loads import LoadCase, make_load_cases
from ssd_jax.sim.sampling import sample_query_points, sample_surface

# Bump when the generated data changes, so stale caches are not reused.
GENERATOR_VERSION = 3
REFERENCE_MODULUS = 1.0e9  # Pa, the modulus the load cases are first solved at
NORMALISED_EXTENT = 0.9  # the largest half-extent of an object maps to this (margin to 1)
MIN_PATCH_FACETS = 3
STREAM_LOADS = 1_000_003  # random-stream key of the load cases (scene streams use 0..n)


@dataclasses.dataclass(frozen=True)
class Preset:
    """Sizes of one dataset; every field is a count or a length in metres.

    Fields:
      name: the preset's name.
      utensil_names: which utensils, in object-id order.
      num_deformations: load cases per object (even).
      cells: (half-width, length, thickness) hexahedra of each utensil's grid.
      num_on_surface, num_near, num_uniform: query points per scene of each kind.
      num_surface: points of the dense evaluation cloud ``surface``.
      near_sigmas: noise scales of near-surface points, normalised units.
      patch_radius: radius of the contact disc, metres.
      min_contact: fewest contact points per deformed scene (topped up on the patch).
      force_range: (smallest, largest) force magnitude, newtons.
      target_deflection: the largest displacement over an object's load cases,
        as a fraction of its length.
    """

    name: str
    utensil_names: tuple[str, ...]
    num_deformations: int
    cells: tuple[int, int, int]
    num_on_surface: int
    num_near: int
    num_uniform: int
    num_surface: int
    near_sigmas: tuple[float, ...] = (0.005, 0.02, 0.08)
    patch_radius: float = 0.008
    min_contact: int = 32
    force_range: tuple[float, float] = (2.0, 5.0)
    target_deflection: float = 0.15


ALL_UTENSILS = tuple(u.name for u in utensils())

PRESETS = {
    "paper": Preset(
        name="paper",
        utensil_names=ALL_UTENSILS,
        num_deformations=24,
        cells=(6, 64, 2),
        num_on_surface=7000,
        num_near=8000,
        num_uniform=6000,
        num_surface=25000,
    ),
    "small": Preset(
        name="small",
        utensil_names=("turner", "palette_knife", "deep_spoon"),
        num_deformations=8,
        cells=(4, 32, 2),
        num_on_surface=3000,
        num_near=3000,
        num_uniform=3000,
        num_surface=8000,
    ),
    "tiny": Preset(
        name="tiny",
        utensil_names=("turner", "deep_spoon"),
        num_deformations=4,
        cells=(2, 12, 1),
        num_on_surface=500,
        num_near=500,
        num_uniform=300,
        num_surface=1000,
        patch_radius=0.012,
        min_contact=16,
    ),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; ValueError listing the known ones otherwise."""
    if name not in PRESETS:
        raise ValueError(f"unknown simulator preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]


@dataclasses.dataclass(frozen=True)
class ObjectSimulation:
    """One object's finite-element results, kept for previews and summaries.

    Fields:
      object_id, utensil: which object.
      youngs_modulus: the calibrated E, Pa.
      load_cases: its load cases.
      surface: the boundary mesh (metres).
      states: (1 + k, Vs, 3) float64 surface vertices, nominal first, normalised.
      centre, scale: normalised = (metres - centre) / scale.
      patch_faces: per load case, (n,) int64 indices of the surface triangles of its patch.
      max_displacement: (k,) float64, the largest vertex displacement of each load case, metres.
    """

    object_id: int
    utensil: Utensil
    youngs_modulus: float
    load_cases: tuple[LoadCase, ...]
    surface: SurfaceMesh
    states: np.ndarray
    centre: np.ndarray
    scale: float
    patch_faces: tuple[np.ndarray, ...]
    max_displacement: np.ndarray


def _rng(seed: int, object_id: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, object_id, stream])


def object_load_cases(preset: Preset, object_id: int, seed: int) -> tuple[LoadCase, ...]:
    """The load cases of object ``object_id`` of a preset; made without solving anything."""
    utensil = {u.name: u for u in utensils()}[preset.utensil_names[object_id]]
    return make_load_cases(
        object_id,
        preset.num_deformations,
        preset.force_range,
        utensil.blade_t_range(),
        _rng(seed, object_id, STREAM_LOADS),
    )


def patch_facets(body: ElasticBody, utensil: Utensil, case: LoadCase, radius: float) -> np.ndarray:
    """Mesh facets of the contact disc: boundary facets of the pressed face within ``radius``.

    The pressed face is the bottom face (layer 0) for a force with u_y > 0,
    else the top face. Distances are measured in the x-z plane; at least the
    ``MIN_PATCH_FACETS`` nearest facets are taken on coarse meshes.
    """
    mesh = body.tet_mesh
    facets = body.boundary_facets()
    face_layer = 0 if case.pushes_bottom_face else mesh.num_layers
    on_face = np.all(mesh.layer[body.mesh.facets[:, facets]] == face_layer, axis=0)
    facets = facets[on_face]
    centre_x, centre_z = utensil.planform(np.array(case.centre_st[0]), np.array(case.centre_st[1]))
    centroid = body.facet_centroids(facets)
    distance = np.hypot(centroid[:, 0] - centre_x, centroid[:, 2] - centre_z)
    inside = distance <= radius
    if inside.sum() < MIN_PATCH_FACETS:
        inside = np.isin(np.arange(len(facets)), np.argsort(distance)[:MIN_PATCH_FACETS])
    return facets[inside]


def simulate_object(object_id: int, preset: Preset, seed: int) -> ObjectSimulation:
    """Meshes, solves and normalises object ``object_id`` of a preset (steps 1-3 above)."""
    utensil = {u.name: u for u in utensils()}[preset.utensil_names[object_id]]
    mesh = utensil_mesh(utensil, *preset.cells)
    grip = utensil.grip_length
    body = ElasticBody(mesh, REFERENCE_MODULUS, utensil.poisson_ratio, lambda x: x[2] < grip)
    cases = object_load_cases(preset, object_id, seed)
    patches = [patch_facets(body, utensil, case, preset.patch_radius) for case in cases]
    loads = np.stack([body.traction_load(p, c.force) for p, c in zip(patches, cases)], axis=1)
    reference = body.solve(loads)  # (N, k)
    surface = body.surface()
    reference_max = np.array(
        [
            np.linalg.norm(reference[surface.vertex_dofs, i], axis=-1).max()
            for i in range(len(cases))
        ]
    )
    youngs_modulus = (
        REFERENCE_MODULUS * reference_max.max() / (preset.target_deflection * utensil.length)
    )
    displacement = reference * (REFERENCE_MODULUS / youngs_modulus)
    states_m = np.stack(
        [surface.rest_vertices]
        + [surface.deformed_vertices(displacement[:, i]) for i in range(len(cases))]
    )
    low, high = states_m.reshape(-1, 3).min(axis=0), states_m.reshape(-1, 3).max(axis=0)
    centre = 0.5 * (low + high)
    scale = float(0.5 * (high - low).max() / NORMALISED_EXTENT)
    patch_faces = tuple(np.flatnonzero(np.isin(surface.parent_facet, p)) for p in patches)
    return ObjectSimulation(
        object_id=object_id,
        utensil=utensil,
        youngs_modulus=float(youngs_modulus),
        load_cases=cases,
        surface=surface,
        states=(states_m - centre) / scale,
        centre=centre,
        scale=scale,
        patch_faces=patch_faces,
        max_displacement=reference_max * (REFERENCE_MODULUS / youngs_modulus),
    )


def scene_of_state(simulation: ObjectSimulation, state: int, preset: Preset, seed: int) -> Scene:
    """The Scene of state 0 (nominal) or 1..k (load case state-1) of a simulated object."""
    vertices = simulation.states[state]
    faces = simulation.surface.faces
    rng = _rng(seed, simulation.object_id, state)
    query = sample_query_points(
        vertices,
        faces,
        preset.num_on_surface,
        preset.num_near,
        preset.num_uniform,
        preset.near_sigmas,
        rng,
    )
    dense, _ = sample_surface(vertices, faces, preset.num_surface, rng)
    if state == 0:
        return Scene(
            object_id=simulation.object_id,
            deform_id=None,
            points=query.points,
            sdf=query.sdf,
            normals=query.normals,
            closest=query.closest,
            surface=dense,
            contact=np.zeros((0, 3)),
            force=np.zeros(3),
            scale=simulation.scale,
        )
    case = simulation.load_cases[state - 1]
    patch = simulation.patch_faces[state - 1]
    on_patch = (query.sdf == 0) & np.isin(query.face, patch)
    contact = query.points[on_patch]
    if len(contact) < preset.min_contact:
        extra, _ = sample_surface(vertices, faces, preset.min_contact - len(contact), rng, patch)
        contact = np.concatenate([contact, extra])
    return Scene(
        object_id=simulation.object_id,
        deform_id=case.deform_id,
        points=query.points,
        sdf=query.sdf,
        normals=query.normals,
        closest=query.closest,
        surface=dense,
        contact=contact,
        force=case.force,
        scale=simulation.scale,
    )


def simulate(
    preset: str = "paper", seed: int = 0, progress: bool = True
) -> tuple[Dataset, tuple[ObjectSimulation, ...]]:
    """The dataset of a preset and seed, with each object's finite-element results."""
    config = get_preset(preset)
    total = len(config.utensil_names) * (config.num_deformations + 2)
    scenes, simulations = [], []
    with tqdm(total=total, desc=f"simulating '{preset}'", unit="step", disable=not progress) as bar:
        for object_id, name in enumerate(config.utensil_names):
            bar.set_postfix_str(f"{name}: finite elements")
            simulation = simulate_object(object_id, config, seed)
            simulations.append(simulation)
            bar.update(1)
            bar.set_postfix_str(f"{name}: sampling")
            for state in range(config.num_deformations + 1):
                scenes.append(scene_of_state(simulation, state, config, seed))
                bar.update(1)
    return Dataset(tuple(scenes), config.utensil_names), tuple(simulations)


def generate(preset: str = "paper", seed: int = 0, progress: bool = True) -> Dataset:
    """The simulated dataset of a preset ('paper', 'small' or 'tiny') and seed; deterministic."""
    return simulate(preset, seed, progress)[0]


def cache_directory() -> Path:
    """Where generated datasets are cached: $SSD_JAX_CACHE, else ~/.cache/ssd_jax."""
    return Path(os.environ.get("SSD_JAX_CACHE") or Path.home() / ".cache" / "ssd_jax")


def cache_file_name(preset: str, seed: int) -> str:
    """File name of a cached dataset: preset, seed and generator version."""
    return f"sim_{preset}_seed{seed}_v{GENERATOR_VERSION}.npz"


CACHE_PREFIX = "$SSD_JAX_CACHE/"  # how results name a dataset of the cache


def portable_data_path(path: str | os.PathLike) -> str:
    """How results name a dataset, without this machine's paths: ``$SSD_JAX_CACHE/<file>`` for
    a file of the cache, a path relative to the working directory for a file below it, else
    the absolute path."""
    path = Path(path).resolve()
    for root, prefix in ((cache_directory().resolve(), CACHE_PREFIX), (Path.cwd().resolve(), "")):
        if path.is_relative_to(root):
            return prefix + path.relative_to(root).as_posix()
    return str(path)


def resolve_data_path(name: str) -> Path:
    """The file a ``portable_data_path`` name (or any path) stands for on this machine."""
    if name.startswith(CACHE_PREFIX):
        return cache_directory() / name[len(CACHE_PREFIX):]
    return Path(name).resolve()


def default_dataset_path(preset: str = "paper", seed: int = 0) -> Path:
    """The cached ``.npz`` of a preset and seed, generated (and written atomically) on first use."""
    get_preset(preset)
    path = cache_directory() / cache_file_name(preset, seed)
    if path.exists():
        print(f"simulated dataset (cached): {path}")
        return path
    print(f"simulated dataset: generating preset '{preset}', seed {seed} into {path}")
    save(generate(preset, seed), path)
    print(f"simulated dataset written: {path}")
    return path
