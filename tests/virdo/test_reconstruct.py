"""VIRDO's marching-cubes rendering on analytic SDFs: sphere, a box cut by the grid, failures.

Every reference is an exact solid (sphere radius, box volume and faces), never
the renderer's own output.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssd_jax.methods import ReconstructionFailure
from ssd_jax.virdo.marching import evaluate_narrow_band, evaluate_on_grid, render

RESOLUTION = 48
SPACING = 2.0 / (RESOLUTION - 1)
CHUNK = 4096
RADIUS = 0.5


@jax.jit
def sphere_sdf(points):
    """Exact SDF of the sphere of radius RADIUS at the origin: (N, 3) -> (N,)."""
    return jnp.linalg.norm(points, axis=-1) - RADIUS


BOX_CENTRE = jnp.array([0.0, 0.0, -0.75])
BOX_HALF = jnp.array([0.3, 0.3, 1.25])  # z from -2 to 0.5: the grid's boundary z = -1 cuts it


@jax.jit
def box_sdf(points):
    """Exact SDF of an axis-aligned box (centre BOX_CENTRE, half-sizes BOX_HALF): (N, 3) -> (N,)."""
    q = jnp.abs(points - BOX_CENTRE) - BOX_HALF
    outside = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1)
    inside = jnp.minimum(jnp.max(q, axis=-1), 0.0)
    return outside + inside


def test_sphere_meshes_watertight_with_every_vertex_on_the_sphere():
    mesh = render(sphere_sdf, 0, None, RESOLUTION, CHUNK)
    assert not isinstance(mesh, ReconstructionFailure), mesh
    assert mesh.is_watertight
    radii = np.linalg.norm(mesh.vertices, axis=1)
    # Linear interpolation of an exact SDF along a grid edge errs by far less than a spacing.
    assert np.max(np.abs(radii - RADIUS)) < 0.1 * SPACING
    assert mesh.volume == pytest.approx(4.0 / 3.0 * np.pi * RADIUS**3, rel=0.02)


def test_narrow_band_gives_the_dense_mesh_of_a_true_sdf():
    dense = evaluate_on_grid(sphere_sdf, RESOLUTION, CHUNK)
    band = evaluate_narrow_band(sphere_sdf, RESOLUTION, CHUNK)
    assert np.array_equal(np.sign(dense), np.sign(band))
    near = np.abs(dense) < 2 * SPACING
    np.testing.assert_array_equal(band[near], dense[near])
    mesh_dense = render(sphere_sdf, 0, None, RESOLUTION, CHUNK)
    mesh_band = render(sphere_sdf, 0, None, RESOLUTION, CHUNK, narrow_band=True)
    np.testing.assert_allclose(
        np.sort(mesh_band.vertices, 0), np.sort(mesh_dense.vertices, 0), atol=1e-6
    )


def test_a_solid_cut_by_the_grid_boundary_is_capped_on_it():
    mesh = render(box_sdf, 0, None, RESOLUTION, CHUNK)
    assert not isinstance(mesh, ReconstructionFailure), mesh
    assert mesh.is_watertight
    assert np.all(np.abs(mesh.vertices) <= 1.0)
    # The part of the box inside the grid: 0.6 x 0.6 x 1.5 (z from -1 to 0.5).
    assert mesh.volume == pytest.approx(0.6 * 0.6 * 1.5, rel=0.03)
    cap = mesh.vertices[:, 2] < -1.0 + 1e-6
    assert cap.sum() > 0
    assert np.all(np.abs(mesh.vertices[cap, :2]) <= 0.3 + SPACING)


def test_an_sdf_without_a_sign_change_is_a_failure_with_the_reason():
    failure = render(jax.jit(lambda p: sphere_sdf(p) + 2.0), 3, 7, RESOLUTION, CHUNK)
    assert isinstance(failure, ReconstructionFailure)
    assert (failure.object_id, failure.deform_id) == (3, 7)
    assert "does not change sign" in failure.reason


def test_a_non_finite_sdf_is_a_failure_with_the_reason():
    failure = render(jax.jit(lambda p: jnp.where(p[:, 0] > 0.5, jnp.nan, sphere_sdf(p))), 1, None,
                     RESOLUTION, CHUNK)
    assert isinstance(failure, ReconstructionFailure)
    assert "non-finite" in failure.reason
