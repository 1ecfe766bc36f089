"""Partial observations: the surface points a virtual depth camera sees, for state estimation.

A robot sees part of the tool it holds. ``observe(scene, level, seed)`` gives
the points of a scene's ground-truth surface visible at one of three levels:

    full      every surface point
    camera    the points one depth camera sees (about half the surface)
    occluded  what that camera sees with the tip or the handle also hidden
              (the half of the visible points on one side of their median
              along the long axis z: about a quarter of the surface)

The camera is a point at ``CAMERA_DISTANCE`` from the origin of the
normalised frame; its azimuth is uniform and its elevation within
+-``MAX_ELEVATION_DEG``, drawn from the scene's seed. Visibility is hidden
point removal (Katz, Tal and Basri, "Direct visibility of point sets", 2007):
the cloud, centred at the camera, is flipped through a sphere of radius
10^``HPR_LOG_RADIUS`` times its largest distance, and the points on the
convex hull of the flipped cloud and the camera are the visible ones. Against
an exact ray cast on a torus (tests/data/test_partial.py) it keeps about 96 %
of the points nothing hides and about 0.1 % of those hidden behind the
surface. Gaussian noise of ``noise_std`` may be added after visibility.
Everything is deterministic given (seed, object id, deform id).

``checked_observation(force, observed)`` is the check every method's
``estimate`` makes of its input.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull

from ssd_jax.data.scene import DataError, Scene

VISIBILITY_LEVELS = ("full", "camera", "occluded")
CAMERA_DISTANCE = 4.0  # camera centre's distance from the origin, frame units
MAX_ELEVATION_DEG = 30.0  # camera elevation above / below the xy-plane at most this
HPR_LOG_RADIUS = 3.0  # hidden point removal's flipping radius, log10 of multiples of the cloud's extent


def scene_rng(seed: int, object_id: int, deform_id: int | None) -> np.random.Generator:
    """The generator of one scene's observation: the same (seed, object, deformation), the same draw."""
    return np.random.default_rng([int(seed), int(object_id), 0 if deform_id is None else int(deform_id) + 1])


def camera_position(rng: np.random.Generator) -> np.ndarray:
    """(3,) camera centre: uniform azimuth, elevation within +-MAX_ELEVATION_DEG, at CAMERA_DISTANCE."""
    azimuth = rng.uniform(0.0, 2 * np.pi)
    elevation = np.deg2rad(rng.uniform(-MAX_ELEVATION_DEG, MAX_ELEVATION_DEG))
    direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                          np.sin(elevation)])
    return CAMERA_DISTANCE * direction


def visible_mask(points: np.ndarray, camera: np.ndarray, log_radius: float = HPR_LOG_RADIUS) -> np.ndarray:
    """(N,) bool: the points of a surface cloud seen from ``camera`` (hidden point removal).

    Args:
      points: (N, 3) surface points, N >= 4, none at the camera.
      camera: (3,) camera centre.
      log_radius: the flipping sphere's radius, log10 of multiples of the largest
        camera-point distance; larger keeps more points (and lets more hidden ones through).
    """
    points = np.asarray(points, np.float64)
    camera = np.asarray(camera, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
        raise ValueError(f"visible_mask needs an (N, 3) cloud of at least 4 points, got shape {points.shape}")
    relative = points - camera
    distance = np.linalg.norm(relative, axis=1, keepdims=True)
    if np.any(distance == 0):
        raise ValueError("visible_mask: a point lies at the camera centre")
    radius = distance.max() * 10.0**log_radius
    flipped = relative + 2.0 * (radius - distance) * relative / distance
    hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    seen = np.zeros(len(points), bool)
    seen[hull.vertices[hull.vertices < len(points)]] = True
    return seen


def observe(scene: Scene, level: str, seed: int = 0, noise_std: float = 0.0) -> np.ndarray:
    """(M, 3) float32 observed surface points of ``scene`` at visibility ``level`` (module docstring)."""
    if level not in VISIBILITY_LEVELS:
        raise ValueError(f"unknown visibility level {level!r}; choose from {', '.join(VISIBILITY_LEVELS)}")
    if not noise_std >= 0:
        raise ValueError(f"noise_std must be >= 0, got {noise_std}")
    rng = scene_rng(seed, scene.object_id, scene.deform_id)
    points = np.asarray(scene.surface, np.float64)
    camera = camera_position(rng)
    hide_tip = bool(rng.integers(2))
    if level != "full":
        points = points[visible_mask(points, camera)]
    if level == "occluded":
        middle = np.median(points[:, 2])
        points = points[points[:, 2] < middle] if hide_tip else points[points[:, 2] >= middle]
    if len(points) == 0:
        raise DataError(f"{scene.label}: no surface point is visible at level {level!r}")
    if noise_std > 0:
        points = points + rng.normal(0.0, noise_std, points.shape)
    return points.astype(np.float32)


def checked_observation(force, observed) -> tuple[np.ndarray, np.ndarray]:
    """(3,) force and (N, 3) observed points as float32; ValueError naming what is wrong."""
    force = np.asarray(force, np.float32)
    observed = np.asarray(observed, np.float32)
    if force.shape != (3,) or not np.all(np.isfinite(force)):
        raise ValueError(f"the measured force must be 3 finite numbers, got {force.tolist()!r}")
    if observed.ndim != 2 or observed.shape[1] != 3 or len(observed) == 0:
        raise ValueError(f"observed points must be a non-empty (N, 3) array, got shape {observed.shape}")
    if not np.all(np.isfinite(observed)):
        bad = int(np.sum(~np.all(np.isfinite(observed), axis=1)))
        raise ValueError(f"observed points: {bad} of {len(observed)} have a non-finite coordinate")
    return force, observed
