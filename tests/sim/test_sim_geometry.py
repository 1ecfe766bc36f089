"""Utensil solids and meshes: valid tetrahedra, closed outward surfaces, frame and symmetry."""

import numpy as np
import pytest

from ssd_jax.sim.fem import ElasticBody
from ssd_jax.sim.geometry import box_mesh, utensil_mesh, utensils
from ssd_jax.sim.sampling import triangle_areas


def tet_volumes(mesh):
    a, b, c, d = (mesh.vertices[mesh.tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def enclosed_volume(vertices, faces):
    """Divergence theorem: positive for a closed mesh with outward faces."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


def test_box_mesh_volume_and_orientation():
    mesh = box_mesh((0.02, 0.004, 0.1), (4, 2, 10))
    volumes = tet_volumes(mesh)
    assert np.all(volumes > 0)
    assert volumes.sum() == pytest.approx(0.02 * 0.004 * 0.1, rel=1e-12)
    assert len(mesh.tets) == 4 * 2 * 10 * 6


def test_six_distinct_utensils_in_the_frame():
    solids = utensils()
    assert len(solids) == 6 and len({u.name for u in solids}) == 6
    names = " ".join(u.name for u in solids)
    assert "spoon" in names and "spatula" in names
    assert any(u.bowl_depth > 0.005 for u in solids)  # one spoon with a curved bowl
    widths, thicknesses = set(), set()
    for utensil in solids:
        mesh = utensil_mesh(utensil, 3, 24, 1)
        extent = np.ptp(mesh.vertices, axis=0)
        assert extent[2] > extent[0] > extent[1]  # long axis z, thickness y
        assert 0.15 < utensil.length < 0.35 and extent[2] == pytest.approx(utensil.length)
        widths.add(round(float(extent[0]), 3))
        blade_z = 0.5 * (utensil.blade_start + utensil.length)
        thicknesses.add(round(float(utensil.thickness_at(np.array([blade_z]))[0]), 4))
    assert len(widths) == 6 and len(thicknesses) >= 4


@pytest.mark.parametrize("utensil", utensils(), ids=lambda u: u.name)
def test_utensil_surface_is_closed_outward_and_mirror_symmetric(utensil):
    mesh = utensil_mesh(utensil, 2, 16, 1)
    assert np.all(tet_volumes(mesh) > 0)
    body = ElasticBody(mesh, 1e9, utensil.poisson_ratio, lambda x: x[2] < utensil.grip_length)
    surface = body.surface()
    faces = surface.faces
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    assert np.all(uses == 2)  # watertight, no through-holes or cracks
    assert enclosed_volume(surface.rest_vertices, faces) == pytest.approx(
        tet_volumes(mesh).sum(), rel=1e-9
    )
    assert np.all(triangle_areas(surface.rest_vertices, faces) > 0)
    mirrored = mesh.vertices * np.array([-1.0, 1.0, 1.0])
    gap = np.linalg.norm(mirrored[:, None] - mesh.vertices[None], axis=2).min(axis=1)
    assert gap.max() < 1e-12


def test_bowl_dips_below_the_rim():
    spoon = next(u for u in utensils() if u.bowl_depth > 0.005)
    mesh = utensil_mesh(spoon, 4, 32, 1)
    top = mesh.layer == mesh.num_layers
    assert mesh.vertices[top, 1].min() < -0.5 * spoon.bowl_depth
    handle = mesh.vertices[:, 2] < spoon.grip_length
    assert np.abs(mesh.vertices[handle & top, 1]).max() == pytest.approx(
        0.5 * spoon.thickness_at(np.array([0.0]))[0], rel=0.2
    )
