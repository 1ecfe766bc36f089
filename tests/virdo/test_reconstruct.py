"""VIRDO's meshes: marching cubes of analytic SDFs (sphere, a box cut by the grid, failures),
and the method contract's render / reconstruct on hand-set networks.

Every reference is an exact solid (sphere radius, box volume and faces, octahedron
surface and volume), never the renderer's own output.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssd_jax.methods import ReconstructionFailure, TrainedModel
from ssd_jax.virdo import reconstruct, render
from ssd_jax.virdo.config import RenderConfig
from ssd_jax.virdo.reconstruct import evaluate_narrow_band, evaluate_on_grid, mesh_sdf
from tests.helpers import make_sphere_scene
from tests.virdo.handmade import CONFIG, affine_layers, handmade_params, octahedron_sdf_layers

RESOLUTION = 48
SPACING = 2.0 / (RESOLUTION - 1)
CHUNK = 4096
RADIUS = 0.5
DENSE = RenderConfig(resolution=RESOLUTION, chunk=CHUNK)
BAND = RenderConfig(resolution=RESOLUTION, chunk=CHUNK, narrow_band=True)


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
    mesh = mesh_sdf(sphere_sdf, 0, None, DENSE)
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
    mesh_dense = mesh_sdf(sphere_sdf, 0, None, DENSE)
    mesh_band = mesh_sdf(sphere_sdf, 0, None, BAND)
    np.testing.assert_allclose(
        np.sort(mesh_band.vertices, 0), np.sort(mesh_dense.vertices, 0), atol=1e-6
    )


def test_a_solid_cut_by_the_grid_boundary_is_capped_on_it():
    mesh = mesh_sdf(box_sdf, 0, None, DENSE)
    assert not isinstance(mesh, ReconstructionFailure), mesh
    assert mesh.is_watertight
    assert np.all(np.abs(mesh.vertices) <= 1.0)
    # The part of the box inside the grid: 0.6 x 0.6 x 1.5 (z from -1 to 0.5).
    assert mesh.volume == pytest.approx(0.6 * 0.6 * 1.5, rel=0.03)
    cap = mesh.vertices[:, 2] < -1.0 + 1e-6
    assert cap.sum() > 0
    assert np.all(np.abs(mesh.vertices[cap, :2]) <= 0.3 + SPACING)


def test_an_sdf_without_a_sign_change_is_a_failure_with_the_reason():
    failure = mesh_sdf(jax.jit(lambda p: sphere_sdf(p) + 2.0), 3, 7, DENSE)
    assert isinstance(failure, ReconstructionFailure)
    assert (failure.object_id, failure.deform_id) == (3, 7)
    assert "does not change sign" in failure.reason


def test_a_non_finite_sdf_is_a_failure_with_the_reason():
    failure = mesh_sdf(jax.jit(lambda p: jnp.where(p[:, 0] > 0.5, jnp.nan, sphere_sdf(p))), 1, None,
                       DENSE)
    assert isinstance(failure, ReconstructionFailure)
    assert "non-finite" in failure.reason


# --- the method contract's render / reconstruct, on networks set by hand (tests.virdo.handmade):
# object SDF |x|_1 - R (a solid octahedron) and displacement d = SHIFT, so the deformed SDF is
# |x + SHIFT|_1 - R. On a 25^3 grid (0 and -SHIFT are grid points) every grid edge stays within
# one octant of each, where the SDF is linear, so every vertex lies exactly on the surface.
R = 0.6
SHIFT = np.array([0.0, 0.0, 2.0 / 12.0])  # two grid spacings


def octahedron_model():
    params = handmade_params(np.zeros((2, 6)), octahedron_sdf_layers(R),
                             affine_layers(np.zeros((3, 3)), SHIFT), np.ones(4),
                             np.zeros((7, 12)), np.zeros(12))
    config = dataclasses.replace(CONFIG, render=RenderConfig(resolution=25))
    return TrainedModel(method="virdo", params=params, config=config, num_params=0,
                        train_seconds=0.0, epochs=0, out_dir="",
                        extras={"trained_objects": frozenset({1})})


def assert_octahedron(mesh, centre: np.ndarray) -> None:
    assert not isinstance(mesh, ReconstructionFailure), mesh
    assert mesh.is_watertight
    np.testing.assert_allclose(np.abs(mesh.vertices - centre).sum(1), R, atol=1e-5)
    assert mesh.volume == pytest.approx(4.0 / 3.0 * R**3, rel=0.05)  # facets cut its edges


def test_render_gives_the_nominal_and_the_deformed_shape():
    model = octahedron_model()
    contact = np.array([[0.0, 0.0, 0.6], [0.1, 0.0, 0.5]])
    force = np.array([0.0, 0.0, -1.0])
    nominal = render(model, 1, None, np.zeros(3))
    assert_octahedron(nominal, np.zeros(3))
    assert_octahedron(render(model, 1, contact, force), -SHIFT)

    rng = np.random.default_rng(0)
    scenes = [make_sphere_scene(1, None, np.zeros(3), rng), make_sphere_scene(1, 4, force, rng)]
    from_scenes = reconstruct(model, scenes)
    np.testing.assert_array_equal(from_scenes[0].vertices, nominal.vertices)
    assert_octahedron(from_scenes[1], -SHIFT)


@pytest.mark.parametrize("object_id, contact, force, reason", [
    (0, None, np.zeros(3), "no trained object code"),
    (1, None, np.array([0.0, 1.0, 0.0]), "needs contact points"),
    (1, np.zeros((0, 3)), np.ones(3), "no contact points"),
    (1, np.zeros((2, 3)), np.array([np.nan, 0.0, 0.0]), "non-finite"),
])
def test_render_refuses_what_it_cannot_render_with_the_reason(object_id, contact, force, reason):
    failure = render(octahedron_model(), object_id, contact, force)
    assert isinstance(failure, ReconstructionFailure)
    assert reason in failure.reason
