"""Tests of SSD's cylinder template and template rendering (``ssd_jax.ssd.reconstruct``)."""

import jax
import numpy as np
import pytest
import trimesh

from ssd_jax.data.packing import pad_contacts
from ssd_jax.io import export_mesh
from ssd_jax.ssd.reconstruct import render_vertices, to_mesh
from ssd_jax.ssd.template import cylinder_template
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import model


@pytest.mark.parametrize("num_vertices", [2_500, 10_000, 40_000])
def test_template_is_a_closed_cylinder_with_about_the_requested_vertices(num_vertices):
    radius, height = 0.5, 2.0
    template = cylinder_template(num_vertices, radius, height)
    assert abs(len(template.vertices) - num_vertices) <= 0.1 * num_vertices
    assert template.is_watertight and template.is_winding_consistent
    assert template.euler_number == 2  # a sphere's topology: no holes, one piece
    # Inscribed polygonal cylinder: volume and area approach the analytic ones from below.
    assert template.volume == pytest.approx(np.pi * radius**2 * height, rel=0.03)
    assert template.area == pytest.approx(2 * np.pi * radius * (radius + height), rel=0.03)
    np.testing.assert_allclose(template.bounds[:, 2], [-height / 2, height / 2], atol=1e-6)
    assert np.max(np.linalg.norm(template.vertices[:, :2], axis=1)) == pytest.approx(radius, rel=1e-5)


def test_rendered_meshes_keep_the_template_faces_and_match_one_by_one():
    config = ssd_config.preset("smoke")
    params = model.init(jax.random.PRNGKey(0), config, num_objects=2)
    params["od"]["output"]["kernel"] = params["od"]["output"]["kernel"] * 100  # visible displacement
    template = cylinder_template(config.template_vertices)
    rng = np.random.default_rng(0)
    contacts = [rng.uniform(-1, 1, (n, 3)).astype(np.float32) for n in (3, 9)]
    padded, masks = pad_contacts(contacts)
    assert padded.shape == (2, 16, 3) and masks.sum(axis=1).tolist() == [3, 9]
    forces = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 0.5]], np.float32)
    ids = np.array([0, 1], np.int32)
    both = np.asarray(render_vertices(params, template.vertices, ids, padded, masks, forces))
    for k in range(2):
        alone = render_vertices(
            params, template.vertices, ids[k : k + 1], contacts[k][None], np.ones((1, len(contacts[k])), bool),
            forces[k : k + 1],
        )
        np.testing.assert_allclose(both[k], alone[0], rtol=1e-5, atol=1e-6)
        mesh = to_mesh(both[k], template)
        assert mesh.is_watertight
        assert len(mesh.faces) == len(template.faces)
        np.testing.assert_array_equal(mesh.faces, template.faces)
    assert np.max(np.abs(both[1] - template.vertices)) > 1e-3


def test_ply_export_round_trips(tmp_path):
    template = cylinder_template(500)
    path = export_mesh(template, tmp_path / "nested" / "shape.ply")
    loaded = trimesh.load(path, process=False)
    assert len(loaded.faces) == len(template.faces)
    np.testing.assert_allclose(loaded.vertices, template.vertices, atol=1e-6)


def test_empty_contact_sets_are_refused():
    with pytest.raises(ValueError, match="contact set 1 is empty"):
        pad_contacts([np.zeros((2, 3)), np.zeros((0, 3))])
