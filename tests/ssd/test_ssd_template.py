"""SSD's per-object envelope templates: the offset surface of a sphere cloud against the analytic
offset sphere, refusals, the run file, and a run trained, reloaded and adapted with them."""

import shutil

import numpy as np
import pytest

from ssd_jax import ssd
from ssd_jax.data import DataError
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import train as ssd_train
from ssd_jax.ssd.adapt import AdaptConfig
from ssd_jax.ssd.template import (TEMPLATES_FILE, envelope_template, load_templates, save_templates,
                                  stacked_rows)
from tests.helpers import make_dataset, make_sphere_scene, sphere_points

# the smoke preset with envelopes (the analytic spheres' 128 surface points leave gaps of ~0.16) and L_tv
ENVELOPE_SMOKE = ssd_config.preset("smoke", template="envelope", template_offset=0.25, template_vec_weight=1.0)


def test_the_envelope_of_a_sphere_cloud_is_the_offset_sphere():
    radius, offset = 0.5, 0.1
    cloud = radius * sphere_points(np.random.default_rng(0), 20_000)
    mesh = envelope_template(cloud, offset, num_vertices=3000)
    distances = np.linalg.norm(mesh.vertices, axis=1)
    assert mesh.is_watertight and mesh.volume > 0  # closed, normals outward
    assert np.abs(distances - (radius + offset)).max() < 0.01
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * (radius + offset) ** 3, rel=0.03)
    assert 0.75 * 3000 < len(mesh.vertices) < 1.25 * 3000


def test_an_envelope_that_leaves_part_of_the_cloud_out_is_refused():
    rng = np.random.default_rng(0)
    blob = 0.1 * sphere_points(rng, 2000)
    two_blobs = np.concatenate([blob - [0.5, 0, 0], blob[:500] + [0.5, 0, 0]])
    with pytest.raises(ValueError, match="gaps wider than twice the offset"):
        envelope_template(two_blobs, 0.05, num_vertices=2000)


@pytest.mark.parametrize("surface, offset, message", [
    (np.zeros((10, 2)), 0.1, r"\(S, 3\) surface points"),
    (np.zeros((10, 3)), 0.0, "offset > 0"),
])
def test_envelope_refuses_bad_input(surface, offset, message):
    with pytest.raises(ValueError, match=message):
        envelope_template(surface, offset, num_vertices=100)


def test_stacked_rows_pad_each_template_and_count_its_vertices():
    small = envelope_template(0.3 * sphere_points(np.random.default_rng(1), 5000), 0.1, 300)
    large = envelope_template(0.5 * sphere_points(np.random.default_rng(2), 5000), 0.1, 900)
    rows = stacked_rows({0: small, 2: large}, num_rows=3)
    width = len(large.vertices)
    assert rows["vertices"].shape == (3, width, 3)
    assert rows["counts"].tolist() == [len(small.vertices), len(small.vertices), width]
    count = len(small.vertices)
    np.testing.assert_array_equal(rows["vertices"][0, :count], small.vertices)
    np.testing.assert_array_equal(rows["vertices"][0, count:], np.repeat(small.vertices[:1], width - count, 0))
    np.testing.assert_array_equal(rows["vertices"][2], large.vertices)


def test_templates_file_round_trip_and_a_face_past_the_vertices_is_refused(tmp_path):
    templates = {0: envelope_template(0.4 * sphere_points(np.random.default_rng(0), 4000), 0.1, 400),
                 3: envelope_template(0.6 * sphere_points(np.random.default_rng(1), 4000), 0.1, 700)}
    save_templates(templates, tmp_path / TEMPLATES_FILE)
    loaded = load_templates(tmp_path / TEMPLATES_FILE)
    assert sorted(loaded) == [0, 3]
    for object_id, mesh in templates.items():
        np.testing.assert_array_equal(loaded[object_id].vertices, mesh.vertices)
        np.testing.assert_array_equal(loaded[object_id].faces, mesh.faces)
    arrays = dict(np.load(tmp_path / TEMPLATES_FILE))
    arrays["faces"][0, 0] = len(templates[0].vertices)  # object 0's first face points at object 3's rows
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(DataError, match="bad.npz: field 'faces' of object 0 indexes vertex"):
        load_templates(tmp_path / "bad.npz")


@pytest.fixture(scope="module")
def envelope_run(tmp_path_factory):
    """(dataset, run folder, model) of a smoke run with envelopes on 3 analytic objects."""
    dataset = make_dataset(num_objects=3, num_deformations=4)
    folder = tmp_path_factory.mktemp("envelope_run")
    return dataset, folder, ssd.fit(dataset, folder, preset=ENVELOPE_SMOKE, progress=False)


def test_a_run_with_envelopes_renders_each_object_on_its_own_template(envelope_run):
    dataset, folder, model = envelope_run
    templates = model.extras["templates"]
    # the spheres' radii grow with the object id: so do their envelopes
    sizes = [np.linalg.norm(templates[o].vertices, axis=1).mean() for o in (0, 1, 2)]
    assert sizes[0] < sizes[1] < sizes[2]
    scenes = [dataset.nominal(0), dataset.deformed(1)[0], dataset.deformed(2)[1]]
    for scene, mesh in zip(scenes, ssd.reconstruct(model, scenes)):
        assert mesh.is_watertight
        np.testing.assert_array_equal(mesh.faces, templates[scene.object_id].faces)
    reloaded = ssd.load(folder)
    for object_id in (0, 1, 2):
        np.testing.assert_array_equal(reloaded.extras["templates"][object_id].vertices, templates[object_id].vertices)
    new_object = make_sphere_scene(5, None, np.zeros(3), np.random.default_rng(3))
    adapted = ssd.adapt(reloaded, new_object, config=AdaptConfig(code_steps=2))
    new_template = adapted.extras["templates"][5]
    # object 5's sphere (radius 0.9) gets its own, larger envelope, and renders on it
    assert np.linalg.norm(new_template.vertices, axis=1).mean() > sizes[2]
    mesh = ssd.render(adapted, 5, None, np.zeros(3))
    assert mesh.is_watertight and len(mesh.faces) == len(new_template.faces)


def test_template_closest_is_the_nearest_surface_point_by_brute_force():
    scene = make_sphere_scene(1, 0, np.array([1.0, 0.0, 0.0]), np.random.default_rng(0))
    template = envelope_template(scene.surface, 0.25, 200)
    closest = ssd_train.template_closest(scene, template, len(template.vertices) + 3)
    distances = np.linalg.norm(template.vertices[:, None] - scene.surface[None], axis=-1)
    np.testing.assert_allclose(closest[: len(template.vertices)], scene.surface[np.argmin(distances, axis=1)])
    np.testing.assert_array_equal(closest[len(template.vertices):], np.repeat(closest[:1], 3, 0))


def test_a_run_with_envelopes_without_its_templates_file_is_refused(envelope_run, tmp_path):
    _, folder, _ = envelope_run
    copy = shutil.copytree(folder, tmp_path / "run")
    (copy / TEMPLATES_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="templates.npz: missing"):
        ssd.load(copy)
