"""Tracking sequences from the simulator: a scene's load ramped up and back at its contact patch, filmed.

For a scene of the simulator (object, deformation), frame t carries the load
``fraction[t]`` times the scene's force on the same contact patch: ``up``
frames rising to the full force, then ``down`` frames back to zero (30 and 15
by default, so the last frame is the unloaded shape). Linear elasticity makes
the displacement exactly proportional to the load, so each frame's surface is
the scene's solved displacement scaled, ``rest + fraction * (loaded - rest)``:
nothing is solved again (``tests/sim/test_sequence.py`` checks it against a
fresh finite-element solve at an intermediate load). The normalisation is
affine, so the relation holds in the normalised frame too.

Each frame is observed as ``ssd_jax.data.partial`` observes a scene: a fixed
draw of ``surface_points`` points on the surface (area-uniform on the rest
mesh, carried by the deformation, so each point is one material point), the
ones seen at the ``visibility`` level (``camera``: what a depth camera sees,
by hidden point removal; ``full``; ``occluded``), then Gaussian noise of
``noise_std`` and, optionally, a share ``outlier_fraction`` of the frame's
points replaced by stray points drawn in the camera's frustum. The camera is
the scene's state-estimation camera (``partial.camera_position`` of
``partial.scene_rng``), fixed, or orbiting the long axis z by
``orbit_degrees`` per frame. Every draw is keyed by (seed, object,
deformation, frame), so a seed gives the same frames on every run.

    options = SequenceOptions(noise_std=0.01, outlier_fraction=0.05)
    sequences = simulate_sequences("paper", data_seed=0, scenes=[(0, 3), (1, 29)], options=options)
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

import numpy as np
from tqdm.auto import tqdm

from ssd_jax.data import partial
from ssd_jax.data.sequence import FrameSequence
from ssd_jax.sim.dataset import ObjectSimulation, get_preset, simulate_object
from ssd_jax.sim.sampling import triangle_areas

NOISE_LEVELS = (0.0, 0.005, 0.01)  # the noise std of the tracking experiment's sequences, normalised units
OUTLIER_DEPTH_MARGIN = 0.1  # stray points lie this much nearer or farther than the object's seen points


@dataclasses.dataclass(frozen=True)
class SequenceOptions:
    """How a sequence is made (the module docstring)."""

    up: int = 30  # frames rising to the scene's force
    down: int = 15  # frames back to zero
    noise_std: float = 0.0  # Gaussian noise of the observed points, normalised units
    outlier_fraction: float = 0.0  # share of each frame's points replaced by stray points in the frustum
    orbit_degrees: float = 0.0  # the camera's azimuth step per frame about the long axis (0: fixed)
    surface_points: int = 10_000  # points of the surface draw the camera sees and each frame is scored on
    visibility: str = "camera"  # a level of ssd_jax.data.partial: full, camera, occluded
    seed: int = 0  # the observation seed

    def __post_init__(self):
        if not (isinstance(self.up, int) and self.up >= 1 and isinstance(self.down, int) and self.down >= 0):
            raise ValueError(f"a ramp needs up >= 1 and down >= 0 frames, got {self.up} and {self.down}")
        if not self.noise_std >= 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")
        if not 0 <= self.outlier_fraction < 1:
            raise ValueError(f"outlier_fraction must be in [0, 1), got {self.outlier_fraction}")
        if not np.isfinite(self.orbit_degrees):
            raise ValueError(f"orbit_degrees must be finite, got {self.orbit_degrees}")
        if self.visibility not in partial.VISIBILITY_LEVELS:
            levels = ", ".join(partial.VISIBILITY_LEVELS)
            raise ValueError(f"unknown visibility {self.visibility!r}; choose from {levels}")
        if not (isinstance(self.surface_points, int) and self.surface_points >= 4):
            raise ValueError(f"surface_points must be an integer >= 4, got {self.surface_points}")


def load_fractions(up: int, down: int) -> np.ndarray:
    """(up + down,) float64: up steps from 1/up to 1, then down steps back to 0."""
    rising = np.arange(1, up + 1) / up
    return np.concatenate([rising, 1.0 - np.arange(1, down + 1) / max(down, 1)])


def surface_draw(vertices: np.ndarray, faces: np.ndarray, count: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(triangle (count,) int64, barycentric weights (count, 3)) of ``count`` points area-uniform on a
    mesh (V, 3), (F, 3)."""
    areas = triangle_areas(vertices, faces)
    chosen = rng.choice(len(faces), count, p=areas / areas.sum())
    root, second = np.sqrt(rng.uniform(size=count)), rng.uniform(size=count)
    return chosen.astype(np.int64), np.stack([1.0 - root, root * (1.0 - second), root * second], axis=1)


def orbit(camera: np.ndarray, degrees: float) -> np.ndarray:
    """(3,) the camera centre (3,) turned by ``degrees`` about the z axis."""
    angle = np.deg2rad(degrees)
    turn = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    return turn @ np.asarray(camera, np.float64)


def frustum_outliers(camera: np.ndarray, seen: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) stray points uniform in the camera's frustum around the seen points (N, 3): directions
    uniform in the cone from the camera that holds them all, depths uniform over their depth range
    widened by OUTLIER_DEPTH_MARGIN."""
    axis = -camera / np.linalg.norm(camera)
    relative = seen - camera
    depth = relative @ axis
    lateral = relative - depth[:, None] * axis
    half_angle = np.arctan(np.max(np.linalg.norm(lateral, axis=1) / depth))
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    first = np.cross(axis, helper)
    first /= np.linalg.norm(first)
    second = np.cross(axis, first)
    radius = np.tan(half_angle) * np.sqrt(rng.uniform(size=count))
    azimuth = rng.uniform(0.0, 2 * np.pi, count)
    rays = axis + radius[:, None] * (np.cos(azimuth)[:, None] * first + np.sin(azimuth)[:, None] * second)
    distance = rng.uniform(depth.min() - OUTLIER_DEPTH_MARGIN, depth.max() + OUTLIER_DEPTH_MARGIN, count)
    return camera + distance[:, None] * rays  # each ray's component along the axis is 1: depth = distance


def observe_frame(surface: np.ndarray, camera: np.ndarray, visibility: str, hide_tip: bool, noise_std: float,
                  outlier_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) float32 what the camera sees of a surface cloud (P, 3) at a ``partial`` visibility level
    (``occluded``: the tip or, with ``hide_tip`` False, the handle half hidden too), noise added, a
    share ``outlier_fraction`` of the points replaced by ``frustum_outliers``, in a shuffled order."""
    seen = np.asarray(surface, np.float64)
    if visibility != "full":
        seen = seen[partial.visible_mask(seen, camera)]
    if visibility == "occluded":
        middle = np.median(seen[:, 2])
        seen = seen[seen[:, 2] < middle] if hide_tip else seen[seen[:, 2] >= middle]
    if noise_std > 0:
        seen = seen + rng.normal(0.0, noise_std, seen.shape)
    strays = int(round(outlier_fraction * len(seen)))
    if strays:
        kept = seen[rng.choice(len(seen), len(seen) - strays, replace=False)]
        seen = np.concatenate([kept, frustum_outliers(camera, seen, strays, rng)])
    return seen[rng.permutation(len(seen))].astype(np.float32)


def frame_rng(seed: int, object_id: int, deform_id: int, frame: int) -> np.random.Generator:
    """The generator of one frame's noise and outliers."""
    return np.random.default_rng([int(seed), int(object_id), int(deform_id) + 1, int(frame)])


def scene_sequence(simulation: ObjectSimulation, deform_id: int, options: SequenceOptions) -> FrameSequence:
    """The sequence of one simulated scene (``deform_id`` one of the object's load cases)."""
    ids = [case.deform_id for case in simulation.load_cases]
    if deform_id not in ids:
        raise ValueError(f"object {simulation.object_id} has no deformation {deform_id}; its are {ids}")
    state = ids.index(deform_id) + 1
    rest = simulation.states[0]
    displacement = simulation.states[state] - rest
    faces = simulation.surface.faces
    draw_rng = np.random.default_rng([options.seed, simulation.object_id, deform_id + 1, 2**31])
    surface_faces, weights = surface_draw(rest, faces, options.surface_points, draw_rng)
    fraction = load_fractions(options.up, options.down)
    scene_rng = partial.scene_rng(options.seed, simulation.object_id, deform_id)
    base_camera = partial.camera_position(scene_rng)
    hide_tip = bool(scene_rng.integers(2))  # drawn as partial.observe draws it
    cameras, observed = [], []
    for frame, share in enumerate(fraction):
        vertices = rest + share * displacement
        surface = np.einsum("pk,pkd->pd", weights, vertices[faces[surface_faces]])
        camera = orbit(base_camera, frame * options.orbit_degrees)
        rng = frame_rng(options.seed, simulation.object_id, deform_id, frame)
        observed.append(observe_frame(surface, camera, options.visibility, hide_tip, options.noise_std,
                                      options.outlier_fraction, rng))
        cameras.append(camera)
    force = simulation.load_cases[state - 1].force
    return FrameSequence(
        object_id=simulation.object_id, deform_id=deform_id, fraction=fraction,
        force=(fraction[:, None] * force[None]).astype(np.float32), camera=np.stack(cameras).astype(np.float32),
        observed=tuple(observed), rest_vertices=rest.astype(np.float32),
        displacement=displacement.astype(np.float32), faces=faces, surface_faces=surface_faces,
        surface_weights=weights.astype(np.float32), noise_std=float(options.noise_std),
        outlier_fraction=float(options.outlier_fraction), seed=int(options.seed), scale=simulation.scale)


def simulate_sequences(preset: str, data_seed: int, scenes: Iterable[tuple[int, int]],
                       options: SequenceOptions = SequenceOptions(), progress: bool = True) -> list[FrameSequence]:
    """The sequences of ``scenes`` ((object id, deform id) pairs) of the simulator's preset and data seed
    (the seed its dataset was generated with), in the order given; each object is solved once."""
    scenes = list(scenes)
    config = get_preset(preset)
    objects = sorted({object_id for object_id, _ in scenes})
    unknown = [o for o in objects if not 0 <= o < len(config.utensil_names)]
    if unknown:
        raise ValueError(f"simulator preset {preset!r} has objects 0-{len(config.utensil_names) - 1}, not {unknown}")
    simulations = {}
    for object_id in tqdm(objects, desc=f"solving '{preset}' objects", unit="object", disable=not progress):
        simulations[object_id] = simulate_object(object_id, config, data_seed)
    return [scene_sequence(simulations[object_id], deform_id, options)
            for object_id, deform_id in tqdm(scenes, desc="filming sequences", unit="sequence",
                                             disable=not progress)]
