"""Partial observations: hidden point removal against a brute-force ray-cast reference, levels, determinism."""

import numpy as np
import pytest
import trimesh

from ssd_jax.data import partial
from tests.helpers import make_sphere_scene


def first_hit_distances(mesh: trimesh.Trimesh, origin: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Reference: distance along the ray origin -> target to the mesh's nearest triangle (Moller-Trumbore,
    every ray against every triangle)."""
    directions = targets - origin
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    v0, v1, v2 = (mesh.triangles[:, k] for k in range(3))
    edge1, edge2 = v1 - v0, v2 - v0
    nearest = np.full(len(targets), np.inf)
    for start in range(0, len(targets), 256):
        d = directions[start:start + 256, None, :]  # (R, 1, 3)
        p = np.cross(d, edge2[None])
        det = np.sum(edge1[None] * p, axis=-1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = origin - v0  # (F, 3)
        u = np.sum(s[None] * p, axis=-1) * inv
        q = np.cross(s, edge1)  # (F, 3)
        v = np.sum(d * q[None], axis=-1) * inv
        t = np.sum(edge2 * q, axis=-1)[None] * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        nearest[start:start + 256] = np.where(hit, t, np.inf).min(axis=1)
    return nearest


@pytest.fixture(scope="module")
def torus_view():
    """A torus seen from the side: it hides part of itself (its far side and its inner ring)."""
    mesh = trimesh.creation.torus(major_radius=0.6, minor_radius=0.2, major_sections=48, minor_sections=24)
    points, _ = trimesh.sample.sample_surface_even(mesh, 12000, seed=0)
    camera = np.array([3.0, 1.0, 0.8])
    seen = partial.visible_mask(points, camera)
    hit = first_hit_distances(mesh, camera, points)
    return points, camera, seen, hit


def test_visibility_hides_the_points_the_ray_cast_finds_behind_the_surface(torus_view):
    points, camera, seen, hit = torus_view
    to_point = np.linalg.norm(points - camera, axis=1)
    clearly_hidden = hit < to_point - 0.05  # the ray meets the surface well before the point
    assert clearly_hidden.sum() > 3000
    assert np.mean(seen[clearly_hidden]) < 0.005


def test_visibility_keeps_the_points_the_ray_cast_reaches_first(torus_view):
    points, camera, seen, hit = torus_view
    to_point = np.linalg.norm(points - camera, axis=1)
    clearly_visible = hit >= to_point - 1e-3  # nothing in front of the point
    assert clearly_visible.sum() > 3000
    assert np.mean(seen[clearly_visible]) > 0.95
    assert np.mean(seen == clearly_visible) > 0.96  # the rest are grazing points at the silhouette


def test_convex_shape_shows_the_half_facing_the_camera():
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(20000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    camera = np.array([0.0, 4.0, 0.0])
    seen = partial.visible_mask(sphere, camera)
    facing = (sphere * (camera - sphere)).sum(1) > 0  # the outward normal sees the camera
    grazing = np.abs((sphere * (camera - sphere)).sum(1)) / np.linalg.norm(camera - sphere, axis=1) < 0.15
    assert np.all(seen[facing & ~grazing]) and not np.any(seen[~facing & ~grazing])


@pytest.fixture(scope="module")
def scene():
    """A deformed sphere scene with a dense surface (6,000 points), as dense as the paper's data."""
    return make_sphere_scene(0, 1, np.array([1.0, 0.5, 0.0]), np.random.default_rng(0), num_surface=3000)


def test_levels_see_all_then_about_half_then_about_a_quarter(scene):
    counts = {level: len(partial.observe(scene, level)) for level in partial.VISIBILITY_LEVELS}
    assert counts["full"] == len(scene.surface)
    assert 0.45 < counts["camera"] / counts["full"] < 0.55
    assert counts["occluded"] == pytest.approx(counts["camera"] / 2, abs=1)


def test_observed_points_are_surface_points_and_deterministic(scene):
    camera = partial.observe(scene, "camera", seed=3)
    surface = {tuple(p) for p in scene.surface}
    assert all(tuple(p) in surface for p in camera)
    np.testing.assert_array_equal(camera, partial.observe(scene, "camera", seed=3))
    assert not np.array_equal(camera, partial.observe(scene, "camera", seed=4))


def test_noise_moves_points_by_its_standard_deviation(scene):
    clean = partial.observe(scene, "occluded", seed=1)
    noisy = partial.observe(scene, "occluded", seed=1, noise_std=0.01)
    assert np.std(noisy - clean) == pytest.approx(0.01, rel=0.1)


@pytest.mark.parametrize("level, noise, message", [("partly", 0.0, "unknown visibility level"),
                                                    ("camera", -1.0, "noise_std"),
                                                    ("camera", float("nan"), "noise_std")])
def test_bad_options_are_refused(scene, level, noise, message):
    with pytest.raises(ValueError, match=message):
        partial.observe(scene, level, noise_std=noise)
