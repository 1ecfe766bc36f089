"""Tests of the run figures: the files written, the scenes picked and the distance colouring.

The colouring is checked against an analytic value: every vertex of a sphere
of radius r + d lies exactly d from the GT points placed at the vertices of
the same sphere of radius r (its nearest one is its radial twin), so its value
is d^2 x 1e3.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from experiments import figures
from ssd_jax.methods import SurfacePoints
from tests.helpers import make_sphere_scene


def _entry(object_id, deform_id, cd):
    return {"object_id": object_id, "deform_id": deform_id, "cd": cd,
            "fscore": {"0.01": 0.5, "0.02": 0.8}, "normal_consistency": 0.9}


def _metrics(cds: dict, failed: tuple = ()) -> dict:
    """method → metrics entry from {method: {scene key: cd}}; ``failed`` keys fail for every method."""
    return {method: {"per_scene": [_entry(*key, cd) for key, cd in by_key.items()],
                     "failures": [{"object_id": k[0], "deform_id": k[1], "reason": "no surface"} for k in failed]}
            for method, by_key in cds.items()}


@pytest.mark.parametrize("d", [0.003, 0.02, 0.1])
def test_vertex_errors_of_an_offset_sphere_are_d_squared_x1e3(d):
    radius = 0.5
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    grown = trimesh.Trimesh(sphere.vertices * (radius + d) / radius, sphere.faces, process=False)
    errors = figures.vertex_errors(grown.vertices, sphere.vertices)
    np.testing.assert_allclose(errors, 1e3 * d**2, rtol=1e-9)
    np.testing.assert_array_equal(errors, figures.vertex_errors(grown.vertices, cKDTree(sphere.vertices)))


def test_pick_figure_scenes_is_best_median_worst_by_ssd():
    keys = [(0, None), (0, 1), (0, 2), (1, None), (1, 3)]
    ssd = {(0, None): 0.3, (0, 1): 0.9, (0, 2): 0.1, (1, None): 0.5, (1, 3): 2.0}
    virdo = {key: 1.0 / cd for key, cd in ssd.items()}  # the opposite ranking, listed first
    metrics = _metrics({"virdo": virdo, "ssd": ssd})
    assert figures.pick_figure_scenes(keys, metrics, 3) == [(0, 2), (1, None), (1, 3)]
    assert figures.pick_figure_scenes(keys, metrics, 1) == [(0, 2)]
    assert figures.pick_figure_scenes(keys, metrics, 9) == [(0, 2), (0, None), (1, None), (0, 1), (1, 3)]
    assert figures.pick_figure_scenes(keys, metrics, 0) == []
    without_ssd = _metrics({"virdo": virdo, "nearest": ssd})  # first method (in order) with scenes
    assert figures.pick_figure_scenes(keys, without_ssd, 3) == [(1, 3), (1, None), (0, 2)]
    ssd_failed_all = {**_metrics({"nearest": ssd}), "ssd": {"per_scene": [], "failures": []}}
    assert figures.pick_figure_scenes(keys, ssd_failed_all, 3) == [(0, 2), (1, None), (1, 3)]
    assert figures.pick_figure_scenes(keys, _metrics({"ssd": {}}), 2) == [(0, None), (1, 3)]


def test_methods_are_ordered_ssd_virdo_nearest_then_others():
    assert figures.ordered_methods(["other", "nearest", "virdo", "ssd"]) == ["ssd", "virdo", "nearest", "other"]


def test_a_thin_object_fills_its_views_and_its_side_view_is_stretched():
    rng = np.random.default_rng(0)
    blade = rng.uniform([-0.2, -0.01, -0.9], [0.2, 0.01, 0.9], size=(500, 3))  # long in z, thin in y
    far = np.array([[0.0, 5.0, 0.0]])  # a stray reconstruction point far off
    frames = {frame["name"]: frame for frame in figures.view_frames(blade, [far])}
    side, front = frames["side (y-z)"], frames["front (x-z)"]
    assert side["stretch"] == figures.MAX_STRETCH and front["stretch"] == 1.0
    for frame in frames.values():
        width = frame["xlim"][1] - frame["xlim"][0]
        height = frame["ylim"][1] - frame["ylim"][0]
        assert width / height == pytest.approx(figures.PANEL_SIZE[0] / figures.PANEL_SIZE[1])
    assert front["xlim"][1] - front["xlim"][0] < 1.8 * 1.3  # the length fills the panel's width
    assert side["ylim"][1] < 1.0  # the stray point (at 5 x 10 when stretched) widens the frame only so far


def test_run_figures_with_a_mesh_a_point_cloud_and_a_failure(tmp_path):
    rng = np.random.default_rng(0)
    scenes = [make_sphere_scene(0, None, np.zeros(3), rng, num_surface=200),
              make_sphere_scene(0, 1, np.array([0.0, 1.0, 0.0]), rng, num_surface=200)]
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.42)
    points = np.asarray(sphere.vertices * 0.4 / 0.42, np.float32)
    meshes = {"ssd": {s.key: sphere for s in scenes},
              "nearest": {s.key: SurfacePoints(points, points / 0.4) for s in scenes},
              "virdo": {scenes[0].key: sphere}}
    metrics = _metrics({"ssd": {(0, None): 0.4, (0, 1): 0.6}, "nearest": {(0, None): 0.1, (0, 1): 0.2},
                        "virdo": {(0, None): 0.8}})
    metrics["virdo"]["failures"] = [{"object_id": 0, "deform_id": 1, "reason": "marching cubes found no surface"}]
    paths = figures.write_run_figures(tmp_path, scenes, meshes, metrics, 3)
    assert [p.name for p in paths] == ["cd_per_scene.png", "views_obj0_nominal.png", "views_obj0_def1.png"]
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_views_of_a_mesh_read_back_without_faces_draw_its_points(tmp_path):
    scene = make_sphere_scene(0, None, np.zeros(3), np.random.default_rng(1), num_surface=100)
    cloud = trimesh.Trimesh(trimesh.creation.icosphere(subdivisions=2, radius=0.4).vertices, process=False)
    path = figures.scene_views(scene, {"nearest": cloud, "ssd": "no surface"}, {"nearest": 0.3}, tmp_path / "v.png")
    assert path.stat().st_size > 10_000
