"""Physics checks of the P2 elasticity solver: beam theory, equilibrium, linearity, symmetry."""

import numpy as np
import pytest

from ssd_jax.sim.fem import ElasticBody
from ssd_jax.sim.geometry import box_mesh

LENGTH, THICKNESS, WIDTH = 0.2, 0.005, 0.01  # L/h = 40
MODULUS = 1.0e9


@pytest.fixture(scope="module")
def strip():
    """A cantilever strip clamped at z = 0, 2 x 2 x 40 cells, nu = 0 (beam theory's assumption)."""
    mesh = box_mesh((WIDTH, THICKNESS, LENGTH), (2, 2, 40))
    return ElasticBody(mesh, MODULUS, 0.0, lambda x: x[2] < 1e-9)


def end_facets(body, z):
    facets = body.boundary_facets()
    return facets[np.abs(body.facet_centroids(facets)[:, 2] - z) < 1e-9]


def top_patch(body, centre_x, centre_z, radius):
    """Top-face facets (y = +h/2) whose centroid lies within radius of (x, z)."""
    facets = body.boundary_facets()
    centroid = body.facet_centroids(facets)
    on_top = np.abs(centroid[:, 1] - THICKNESS / 2) < 1e-9
    near = np.hypot(centroid[:, 0] - centre_x, centroid[:, 2] - centre_z) < radius
    return facets[on_top & near]


def test_cantilever_tip_deflection_matches_euler_bernoulli(strip):
    load = np.array([0.0, -2.0, 0.0])
    displacement = strip.solve(strip.traction_load(end_facets(strip, LENGTH), load))
    tip = np.abs(strip.tet_mesh.vertices[:, 2] - LENGTH) < 1e-9
    tip_deflection = strip.displacement_at_vertices(displacement)[tip, 1].mean()
    second_moment = WIDTH * THICKNESS**3 / 12.0
    theory = load[1] * LENGTH**3 / (3.0 * MODULUS * second_moment)
    assert abs(tip_deflection / theory - 1.0) < 0.03


def test_stiff_direction_deflection_matches_euler_bernoulli(strip):
    """Bending about the other axis (load along x, I = h b^3 / 12): the same theory holds."""
    load = np.array([1.5, 0.0, 0.0])
    displacement = strip.solve(strip.traction_load(end_facets(strip, LENGTH), load))
    tip = np.abs(strip.tet_mesh.vertices[:, 2] - LENGTH) < 1e-9
    tip_deflection = strip.displacement_at_vertices(displacement)[tip, 0].mean()
    theory = load[0] * LENGTH**3 / (3.0 * MODULUS * THICKNESS * WIDTH**3 / 12.0)
    assert abs(tip_deflection / theory - 1.0) < 0.03


def test_traction_resultant_equals_force(strip):
    force = np.array([0.3, -1.2, 0.7])
    load = strip.traction_load(top_patch(strip, 0.0, 0.15, 0.01), force)
    resultant = np.bincount(strip.dof_component, weights=load, minlength=3)
    np.testing.assert_allclose(resultant, force, rtol=1e-12, atol=1e-12)


def test_support_reaction_balances_applied_load(strip):
    force = np.array([0.4, -2.5, 1.1])
    load = strip.traction_load(top_patch(strip, 0.002, 0.16, 0.012), force)
    reaction = strip.support_reaction(strip.solve(load), load)
    assert np.linalg.norm(reaction + force) <= 1e-6 * np.linalg.norm(force)


def test_twice_the_force_gives_twice_the_displacement(strip):
    facets = top_patch(strip, 0.0, 0.12, 0.01)
    force = np.array([0.2, -1.0, 0.5])
    single = strip.solve(strip.traction_load(facets, force))
    double = strip.solve(strip.traction_load(facets, 2.0 * force))
    assert np.abs(single).max() > 1e-4
    np.testing.assert_allclose(double, 2.0 * single, rtol=1e-9, atol=1e-12 * np.abs(single).max())


def test_clamped_dofs_do_not_move(strip):
    load = strip.traction_load(end_facets(strip, LENGTH), np.array([0.0, -1.0, 0.0]))
    displacement = strip.solve(load)
    assert np.all(displacement[strip.fixed_dofs] == 0.0)
    assert np.abs(displacement[strip.free_dofs]).max() > 0.0


def mirror_index(vertices):
    """Index of each vertex's mirror image in x (raises if the mesh is not mirror-symmetric)."""
    mirrored = vertices * np.array([-1.0, 1.0, 1.0])
    distance = np.linalg.norm(mirrored[:, None, :] - vertices[None, :, :], axis=2)
    index = distance.argmin(axis=1)
    assert distance[np.arange(len(vertices)), index].max() < 1e-12
    return index


def test_mirror_symmetric_load_gives_mirror_symmetric_answer(strip):
    """A load on a patch centred at x = 0 with no x component: u_x odd in x, u_y and u_z even."""
    load = strip.traction_load(top_patch(strip, 0.0, 0.14, 0.012), np.array([0.0, -1.5, 0.6]))
    field = strip.displacement_at_vertices(strip.solve(load))
    mirror = mirror_index(strip.tet_mesh.vertices)
    scale = np.abs(field).max()
    assert scale > 1e-4
    np.testing.assert_allclose(field[mirror] * np.array([-1.0, 1.0, 1.0]), field, atol=1e-9 * scale)


def test_mirrored_load_gives_mirrored_answer(strip):
    """A load at x0 with components (Fx, Fy, Fz) against its mirror image at -x0, (-Fx, Fy, Fz)."""
    force = np.array([0.8, -1.0, 0.3])
    right = strip.traction_load(top_patch(strip, 0.0025, 0.17, 0.006), force)
    left = strip.traction_load(
        top_patch(strip, -0.0025, 0.17, 0.006), force * np.array([-1.0, 1.0, 1.0])
    )
    right_field = strip.displacement_at_vertices(strip.solve(right))
    left_field = strip.displacement_at_vertices(strip.solve(left))
    mirror = mirror_index(strip.tet_mesh.vertices)
    assert np.abs(right_field - left_field).max() > 1e-3 * np.abs(right_field).max()
    np.testing.assert_allclose(
        left_field[mirror] * np.array([-1.0, 1.0, 1.0]),
        right_field,
        atol=1e-9 * np.abs(right_field).max(),
    )


def test_stiffness_equals_scikit_fem_reference_model():
    """The exact low-order quadrature form against scikit-fem's own elasticity model at degree 4."""
    from skfem import Basis, asm
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    body = ElasticBody(box_mesh((0.01, 0.004, 0.03), (2, 1, 3)), 2.0e9, 0.3, lambda x: x[2] < 1e-9)
    reference = asm(linear_elasticity(*lame_parameters(2.0e9, 0.3)), Basis(body.mesh, body.element))
    difference = abs(body.stiffness - reference).max()
    assert difference <= 1e-12 * abs(reference).max()
