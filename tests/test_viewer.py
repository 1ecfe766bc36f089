"""The viewer (``ssd_jax.viewer``) on a smoke SSD run of the simulator's tiny data, driven from Python.

GUI handles are set from Python (which fires their ``on_update`` callbacks,
as a page does), and the server's mesh is checked against an independent
``ssd.render`` of the same object, contact and force; the Chamfer against
``scoring``; the comparison run against ``nearest.render``; the refusals of
``python -m ssd_jax view`` against their one-line messages.
"""

import socket

import numpy as np
import pytest
import trimesh

from ssd_jax import __main__ as cli
from ssd_jax import methods, scoring
from ssd_jax.data import load, splits
from ssd_jax.io import write_json
from ssd_jax.sim import default_dataset_path
from ssd_jax.ssd import configs
from ssd_jax.viewer.app import SEE_THROUGH, TRUTH_POINTS_SHOWN, evenly_spaced, serve
from ssd_jax.viewer.session import first_hit, load_session, patch_at, training_force_range

SPLIT, SPLIT_OPTIONS = "highest", {"num_withheld": 1}
# The smoke model with learning rates high enough that 30 epochs give shapes that follow the force;
# one checkpoint at the end (writing checkpoints is most of a smoke run's time).
RUN_CONFIG = configs.preset("smoke", epochs=30, lr_networks=1e-2, lr_object_codes=1e-2, lr_schedule="cosine",
                            warmup_fraction=0.05, checkpoint_every=10_000, log_every=100)


def train_viewer_runs(root):
    """An SSD run (with the ``cli.json`` that ``python -m ssd_jax train`` writes) and a nearest run in the
    harness layout (``runs/nearest``), on the tiny data's 'highest' split; reused when already in ``root``."""
    data = default_dataset_path("tiny")
    split = splits.make(SPLIT, load(data), **SPLIT_OPTIONS)
    ssd_run, nearest_run = root / "viewer_ssd", root / "runs" / "nearest"
    methods.get("ssd").fit(split.train, ssd_run, preset=RUN_CONFIG, progress=False)
    write_json({"method": "ssd", "data": str(data), "split": SPLIT, "options": SPLIT_OPTIONS}, ssd_run / cli.CLI_FILE)
    if not (nearest_run / "config.json").exists():
        methods.get("nearest").fit(split.train, nearest_run, preset="smoke", progress=False)
    return ssd_run, nearest_run, split


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return train_viewer_runs(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def viewer(runs):
    ssd_run, nearest_run, _ = runs
    shown = serve(load_session(ssd_run, compare=[nearest_run]), "127.0.0.1", 0)
    yield shown
    shown.stop()


def ssd_vertices(viewer, object_id, contact, force):
    """SSD's own rendering (``ssd.render``) of the shape, independent of the viewer's fast path."""
    return methods.get("ssd").render(viewer.session.model, object_id, contact, np.asarray(force)).vertices


def pick_scene(viewer, scene):
    """Chooses a dataset scene in the page's dropdowns."""
    object_label = next(k for k, v in viewer.object_options.items() if v == scene.object_id)
    viewer.object_dropdown.value = object_label
    options = viewer.scene_dropdown.options
    viewer.scene_dropdown.value = options[[s.key for s in viewer.session.scenes_of(scene.object_id)].index(scene.key)]


def test_force_sliders_span_the_training_range(viewer, runs):
    _, _, split = runs
    forces = np.array([np.zeros(3)] + [s.force for s in split.train.deformed()])
    for axis, slider in enumerate(viewer.force_sliders):
        assert slider.min == pytest.approx(forces[:, axis].min()) and slider.max == pytest.approx(forces[:, axis].max())
    test_keys = {s.key for s in split.test}
    for object_id in (0, 1):
        options = viewer._scene_options(object_id)
        for scene, option in zip(viewer.session.scenes_of(object_id), options):
            role = "nominal" if scene.is_nominal else "(test)" if scene.key in test_keys else "(train)"
            assert role in option


def test_moving_a_slider_renders_ssds_shape(viewer, runs):
    _, _, split = runs
    scene = split.train.deformed(1)[0]
    pick_scene(viewer, scene)
    np.testing.assert_allclose(viewer.mesh.vertices, ssd_vertices(viewer, 1, scene.contact, scene.force), atol=1e-5)
    before = np.array(viewer.mesh.vertices)
    slider = viewer.force_sliders[1]
    target = slider.min if scene.force[1] > (slider.min + slider.max) / 2 else slider.max
    slider.value = float(target)
    force = np.array([scene.force[0], target, scene.force[2]], np.float32)
    np.testing.assert_allclose(viewer.state.force, force, atol=1e-6)
    expected = ssd_vertices(viewer, 1, scene.contact, force)
    np.testing.assert_allclose(viewer.mesh.vertices, expected, atol=1e-5)
    assert np.abs(expected - before).max() > 1e-2  # the force moved the shape: the check above can fail
    assert len(viewer.update_seconds) > 0 and all(s > 0 for s in viewer.update_seconds)
    assert f"update #{viewer.updates}" in viewer.timing_text.content and " ms" in viewer.timing_text.content


def test_an_object_opens_on_its_first_deformed_scene_and_nominal_is_a_choice(viewer):
    viewer.object_dropdown.value = next(k for k, v in viewer.object_options.items() if v == 0)
    first = viewer.session.dataset.deformed(0)[0]
    assert viewer.scene_dropdown.value.startswith(f"deformation {first.deform_id} ")
    np.testing.assert_allclose(viewer.state.force, first.force)
    np.testing.assert_allclose(viewer.mesh.vertices, ssd_vertices(viewer, 0, first.contact, first.force), atol=1e-5)
    viewer.scene_dropdown.value = "nominal"
    assert all(s.value == 0.0 for s in viewer.force_sliders)
    np.testing.assert_allclose(viewer.mesh.vertices, ssd_vertices(viewer, 0, None, np.zeros(3)), atol=1e-5)


def test_a_click_presses_the_mesh_where_the_ray_meets_it(viewer):
    viewer.object_dropdown.value = next(k for k, v in viewer.object_options.items() if v == 0)
    origin, direction = np.array([0.05, 3.0, 0.6]), np.array([0.0, -1.0, 0.0])
    pressed = trimesh.Trimesh(viewer.mesh.vertices, viewer.mesh.faces, process=False)  # the shape clicked on
    hit = viewer.press_at(origin, direction)
    _, distance, _ = trimesh.proximity.closest_point(pressed, hit[None])
    crossings, _, _ = pressed.ray.intersects_location(origin[None], direction[None], multiple_hits=True)
    assert np.allclose(hit[[0, 2]], origin[[0, 2]]) and distance[0] < 1e-6  # on the ray and on the mesh
    assert len(crossings) >= 2 and hit[1] == pytest.approx(crossings[:, 1].max())  # the first crossing
    contact = viewer.state.contact
    radius, size = viewer.session.patch_radius[0], viewer.session.patch_size[0]
    assert 3 <= len(contact) <= size and np.linalg.norm(contact - hit, axis=1).max() <= radius + 1e-6
    assert np.allclose(viewer.patch.points, contact)
    force = np.array([s.value for s in viewer.force_sliders], np.float32)
    np.testing.assert_allclose(viewer.mesh.vertices, ssd_vertices(viewer, 0, contact, force), atol=1e-5)
    assert viewer.press_at(origin + [5.0, 0.0, 0.0], direction) is None and "missed" in viewer.status_text.content


def test_ground_truth_toggle_and_chamfer_of_the_reference_scene(viewer, runs):
    _, _, split = runs
    scene = split.test.deformed(0)[0]
    pick_scene(viewer, scene)
    assert viewer.wait_idle()
    assert not viewer.session.force_range.contains(scene.force)  # a withheld force: beyond the sliders
    np.testing.assert_allclose(viewer.state.force, scene.force)
    assert "outside the training range" in viewer.force_text.content
    assert len(scene.surface) <= TRUTH_POINTS_SHOWN  # the tiny data's cloud is drawn whole
    np.testing.assert_allclose(viewer.truth.points, scene.surface)
    assert viewer.truth.visible
    expected = scoring.chamfer_x1e3(methods.get("ssd").render(viewer.session.model, 0, scene.contact, scene.force),
                                    scene)
    assert viewer.chamfer["ssd"] == pytest.approx(expected, rel=1e-4)
    assert f"{expected:.4f}" in viewer.metrics_text.content
    assert viewer.mesh.opacity == SEE_THROUGH  # the points inside the mesh show through it
    viewer.truth_checkbox.value = False
    assert not viewer.truth.visible and viewer.mesh.opacity is None
    viewer.truth_checkbox.value = True
    assert viewer.truth.visible and viewer.mesh.opacity == SEE_THROUGH


def test_the_comparison_run_shows_nearests_answer(viewer, runs):
    _, nearest_run, split = runs
    scene = split.train.deformed(1)[1]
    pick_scene(viewer, scene)
    assert viewer.wait_idle()
    nearest = methods.get("nearest")
    answer = nearest.render(nearest.load(nearest_run), 1, scene.contact, scene.force)
    np.testing.assert_allclose(viewer.compare_nodes[0].points, answer.points)
    assert viewer.chamfer["nearest"] == pytest.approx(scoring.chamfer_x1e3(answer, scene), rel=1e-6)
    assert viewer.compare_bars[0].value == 100.0 and "Chamfer" in viewer.compare_texts[0].content


def test_save_writes_the_shown_mesh(viewer, tmp_path):
    path = tmp_path / "shown.ply"
    viewer.ply_path.value = str(path)
    viewer.save_button.value = True  # a click
    saved = trimesh.load(path, process=False)
    np.testing.assert_allclose(saved.vertices, viewer.mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(saved.faces, viewer.renderer.template.faces)
    assert str(path) in viewer.status_text.content
    viewer.ply_path.value = str(path / "inside_a_file.ply")
    viewer.save_button.value = True
    assert viewer.status_text.content.startswith(f"Could not write {path / 'inside_a_file.ply'}")


def test_patch_at_takes_the_samples_within_the_radius():
    samples = np.array([[0, 0, 0], [0.1, 0, 0], [0.25, 0, 0], [1, 0, 0], [0, 0.05, 0]], np.float32)
    np.testing.assert_array_equal(patch_at(samples, np.zeros(3), 0.2, 10), samples[[0, 1, 4]])
    assert len(patch_at(samples, np.zeros(3), 0.2, 2)) == 2
    np.testing.assert_array_equal(patch_at(samples, np.array([5.0, 0, 0]), 0.2, 10), samples[[1, 2, 3]])


def test_evenly_spaced_keeps_the_ends_and_the_order():
    points = np.arange(30, dtype=np.float32).reshape(10, 3)
    np.testing.assert_array_equal(evenly_spaced(points, 4), points[[0, 3, 6, 9]])
    assert evenly_spaced(points, 20) is points


def test_first_hit_is_the_nearest_crossing_of_the_ray():
    box = trimesh.creation.box(extents=(2, 2, 2))
    np.testing.assert_allclose(first_hit(box, (0, 5, 0), (0, -1, 0)), [0, 1, 0], atol=1e-9)
    assert first_hit(box, (0, 5, 0), (0, 1, 0)) is None


def test_training_force_range_includes_zero():
    scenes = [type("S", (), {"force": np.array(f, np.float32)}) for f in ([1, 2, 3], [2, -1, 4])]
    limits = training_force_range(scenes, "two scenes")
    np.testing.assert_array_equal(limits.low, [0, -1, 0])
    np.testing.assert_array_equal(limits.high, [2, 2, 4])
    assert limits.contains(np.array([1, 0, 1])) and not limits.contains(np.array([3, 0, 0]))


def refusal(arguments) -> str:
    """The one-line message ``python -m ssd_jax view`` exits with."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["view", *arguments, "--port", "0"])
    message = str(exit_info.value)
    assert "\n" not in message
    return message


def test_view_refuses_a_missing_or_unreadable_run(tmp_path, runs):
    assert f"--run {tmp_path / 'absent'}: no such directory" in refusal(["--run", str(tmp_path / "absent")])
    assert f"--run {tmp_path}: not a readable ssd run" in refusal(["--run", str(tmp_path)])
    (tmp_path / "elsewhere").mkdir()
    assert "cannot tell its method" in refusal(["--run", str(runs[0]), "--compare", str(tmp_path / "elsewhere")])
    assert "--data" in refusal(["--run", str(runs[0]), "--data", str(tmp_path / "absent.npz")])


def test_view_refuses_a_busy_port(runs):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(SystemExit, match=f"--port {port}: 127.0.0.1:{port} is already in use"):
            cli.main(["view", "--run", str(runs[0]), "--host", "127.0.0.1", "--port", str(port)])
