"""The viewer in metres (``--units metric``) on the smoke SSD run of ``tests.test_viewer``, driven from Python.

The tiny data is given offsets per object (as ``python -m ssd_jax.data import``
records them), and a metric page and a normalised page of the same run and
data are compared: every geometry the metric page shows (SSD's mesh, the
patch, the force's arrow, the ground truth, the comparison run's shape), a
saved PLY, and the press of a click given in metres against the normalised
page's, mapped by hand (metres = normalised * scale + offset). The sequence
player shows a sequence tracked in the normalised frame in metres, and a
sequence file in metres is mapped into the normalised frame before it is
tracked.
"""

import dataclasses

import numpy as np
import pytest
import trimesh
import viser

from ssd_jax.data import Dataset, load, save
from ssd_jax.data.sequence import write_sequence
from ssd_jax.data.transform import ObjectTransform, object_transform
from ssd_jax.sim import default_dataset_path
from ssd_jax.viewer.app import TRUTH_POINTS_SHOWN, evenly_spaced, serve
from ssd_jax.viewer.playback import Playback, load_sequence_session
from ssd_jax.viewer.player import SequenceViewer
from ssd_jax.viewer.session import load_session
from tests.test_viewer import pick_scene, train_viewer_runs
from tests.test_viewer_sequence import CountingTracker, answer_of, box_sequence

OFFSETS = np.array([[0.3, -0.2, 0.5], [-0.4, 0.1, 0.2]])  # metres, objects 0 and 1 of the tiny data
CLICK = (np.array([0.05, 3.0, 0.6]), np.array([0.0, -1.0, 0.0]))  # a normalised ray onto object 0's mesh


@pytest.fixture(scope="module")
def placed(tmp_path_factory):
    """(SSD run, nearest run, split, the tiny data with OFFSETS recorded)."""
    ssd_run, nearest_run, split = train_viewer_runs(tmp_path_factory.getbasetemp())
    tiny = load(default_dataset_path("tiny"))
    data = save(Dataset(tiny.scenes, tiny.object_names, OFFSETS[: len(tiny.object_ids)]),
                tmp_path_factory.mktemp("placed") / "tiny_placed.npz")
    return ssd_run, nearest_run, split, data


@pytest.fixture(scope="module")
def pages(placed, tmp_path_factory):
    """(metric viewer, normalised viewer) of the same run, data and comparison run."""
    ssd_run, nearest_run, _, data = placed
    folder = tmp_path_factory.mktemp("units_saving")
    metric = serve(load_session(ssd_run, data, [nearest_run], units="metric"), "127.0.0.1", 0, folder / "metric")
    normalised = serve(load_session(ssd_run, data, [nearest_run]), "127.0.0.1", 0, folder / "normalised")
    yield metric, normalised
    metric.stop()
    normalised.stop()


def by_hand(points, data, object_id: int) -> np.ndarray:
    """Normalised points (N, 3) in metres: times the object's scale plus its offset."""
    return np.asarray(points) * object_transform(load(data), object_id).scale + OFFSETS[object_id]


def show_both(pages, scene) -> None:
    """Picks ``scene`` on both pages and waits for their comparisons."""
    for page in pages:
        pick_scene(page, scene)
        assert page.wait_idle()


def test_the_metric_page_shows_every_geometry_in_metres(pages, placed):
    metric, normalised = pages
    _, _, split, data = placed
    for scene in (split.train.deformed(0)[0], split.train.deformed(1)[0]):  # two objects, two transforms
        show_both(pages, scene)
        object_id = scene.object_id
        for shown, reference in ((metric.mesh.vertices, normalised.mesh.vertices),
                                 (metric.patch.points, normalised.patch.points),
                                 (metric.truth.points, normalised.truth.points),
                                 (metric.arrow.points[0], normalised.arrow.points[0]),
                                 (metric.compare_nodes[0].points + metric.compare_nodes[0].position,
                                  normalised.compare_nodes[0].points + normalised.compare_nodes[0].position)):
            np.testing.assert_allclose(shown, by_hand(reference, data, object_id), rtol=0, atol=1e-5)
        np.testing.assert_allclose(metric.ssd_label.position,
                                   by_hand(np.array([normalised.ssd_label.position]), data, object_id)[0], atol=1e-9)
        np.testing.assert_allclose(metric.truth.points, by_hand(evenly_spaced(scene.surface, TRUTH_POINTS_SHOWN),
                                                                data, object_id), atol=1e-5)


def test_save_ply_writes_the_shown_mesh_in_metres(pages, placed):
    metric, normalised = pages
    _, _, split, data = placed
    show_both(pages, split.train.deformed(0)[1])
    written = metric.save("metres.ply", overwrite=False)
    saved = trimesh.load(written, process=False)
    np.testing.assert_allclose(saved.vertices, by_hand(normalised.mesh.vertices, data, 0), rtol=0, atol=1e-5)
    np.testing.assert_array_equal(saved.faces, normalised.renderer.template(0).faces)


def test_a_click_in_metres_picks_the_patch_of_the_same_click_normalised(pages, placed):
    metric, normalised = pages
    _, _, split, data = placed
    show_both(pages, split.train.deformed(0)[0])
    origin, direction = CLICK
    hit = normalised.press_at(origin, direction)
    hit_in_metres = metric.press_at(by_hand(origin[None], data, 0)[0], direction)
    assert hit is not None and hit_in_metres is not None
    np.testing.assert_allclose(hit_in_metres, by_hand(hit[None], data, 0)[0], rtol=0, atol=1e-9)
    assert metric.state.contact.shape == normalised.state.contact.shape
    np.testing.assert_allclose(metric.state.contact, normalised.state.contact, rtol=0, atol=1e-6)  # normalised
    np.testing.assert_allclose(metric.patch.points, by_hand(normalised.patch.points, data, 0), rtol=0, atol=1e-5)
    far = by_hand((origin + [5.0, 0.0, 0.0])[None], data, 0)[0]  # beside the object, in metres
    assert metric.press_at(far, direction) is None and "missed" in metric.status_text.content


def test_the_sequence_player_shows_the_frames_in_metres():
    transform = ObjectTransform(0.1, (0.3, -0.2, 0.5))
    sequence = box_sequence()
    player = SequenceViewer(Playback(sequence, CountingTracker()),
                            viser.ViserServer(host="127.0.0.1", port=0, verbose=False), "**test**",
                            transform=transform)
    try:
        def metres(points):
            return np.asarray(points) * 0.1 + np.array([0.3, -0.2, 0.5])

        for frame in (0, 3):
            player.frame_slider.value = frame
            np.testing.assert_allclose(player.mesh.vertices, metres(answer_of(frame).vertices), atol=1e-6)
            np.testing.assert_allclose(player.observed.points, metres(sequence.observed[frame]), atol=1e-6)
            np.testing.assert_allclose(player.truth.points, metres(evenly_spaced(sequence.surface(frame),
                                                                                 TRUTH_POINTS_SHOWN)), atol=1e-6)
    finally:
        player.stop()


def test_a_sequence_file_in_metres_is_tracked_in_the_normalised_frame(placed, tmp_path, capsys):
    ssd_run = placed[0]
    transform = object_transform(load(default_dataset_path("tiny")), 0)  # the run's data: no offsets
    normalised = box_sequence()
    metres = dataclasses.replace(normalised, observed=tuple(p * transform.scale for p in normalised.observed),
                                 rest_vertices=normalised.rest_vertices * transform.scale,
                                 displacement=normalised.displacement * transform.scale,
                                 camera=normalised.camera * transform.scale)
    session = load_sequence_session(ssd_run, write_sequence(metres, tmp_path / "metres.npz"), units="metric")
    assert "records no object offsets" in capsys.readouterr().err
    assert session.transform == transform
    for frame in range(len(normalised)):
        np.testing.assert_allclose(session.sequence.observed[frame], normalised.observed[frame], atol=1e-5)
        np.testing.assert_allclose(session.sequence.surface(frame), normalised.surface(frame), atol=1e-5)
