"""Tests of the evaluation metric against analytic Chamfer distances."""

import numpy as np
import pytest
import trimesh

from ssd_jax import evaluate
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from tests.helpers import make_sphere_scene, sphere_points


def sphere_scene(radius: float, count: int = 4000):
    rng = np.random.default_rng(0)
    scene = make_sphere_scene(0, None, np.zeros(3), rng)
    return scene.replace(surface=radius * sphere_points(rng, count))


def test_chamfer_of_concentric_spheres_is_the_squared_gap():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    gap = 0.1
    count = 4000
    cd = evaluate.chamfer_x1e3(mesh, sphere_scene(1.0 + gap), num_points=count)
    # Each one-way distance is gap^2 (radial) plus the tangential squared distance
    # to the nearest of `count` uniform points on the other sphere, whose mean is
    # area / (pi * count) for a Poisson point set.
    slack = (4 * np.pi * (1.0 + gap) ** 2 + 4 * np.pi * 1.0**2) / (2 * np.pi * count)
    assert cd == pytest.approx(1e3 * (gap**2 + slack), rel=0.03)
    same = evaluate.chamfer_x1e3(mesh, sphere_scene(1.0), num_points=count)
    # Same radius: only the nearest-neighbour slack of two unit spheres is left.
    assert same == pytest.approx(1e3 * 4 * np.pi / (np.pi * count), rel=0.05)
    assert evaluate.chamfer_x1e3(mesh, sphere_scene(1.0), num_points=count, seed=0) == same


def test_summarize_is_mean_and_population_std():
    assert evaluate.summarize([1.0, 3.0]) == (2.0, 1.0)
    mean, std = evaluate.summarize([])
    assert np.isnan(mean) and np.isnan(std)


def test_evaluate_run_reports_groups_and_failures():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    nominal = sphere_scene(1.0)
    deformed = make_sphere_scene(0, 3, np.array([1.0, 0.0, 0.0]), np.random.default_rng(1))
    lost = make_sphere_scene(0, 4, np.array([0.0, 1.0, 0.0]), np.random.default_rng(2))
    model = TrainedModel("stub", None, None, num_params=7, train_seconds=1.5, epochs=2, out_dir=".")

    def reconstruct(model, scenes):
        return [mesh, mesh, ReconstructionFailure(0, 4, "no surface")]

    metrics = evaluate.evaluate_run(model, reconstruct, [nominal, deformed, lost], num_points=2000)
    assert metrics["nominal"]["count"] == 1 and metrics["deformed"]["count"] == 1
    assert metrics["failures"] == [{"object_id": 0, "deform_id": 4, "reason": "no surface"}]
    assert [e["deform_id"] for e in metrics["per_scene"]] == [None, 3]
    assert metrics["cd_mean"] == pytest.approx(np.mean([e["cd"] for e in metrics["per_scene"]]))
    assert metrics["params"] == 7 and metrics["eval_points"] == 2000


def test_nominal_shape_score_of_a_grown_sphere_is_the_squared_gap():
    from ssd_jax.data import Dataset

    count, gap = 4000, 0.1
    nominal = sphere_scene(1.0, count)
    grown = make_sphere_scene(0, 0, np.array([0.0, 1e-9, 0.0]), np.random.default_rng(3))
    grown = grown.replace(surface=(1.0 + gap) * sphere_points(np.random.default_rng(4), count))
    scores = evaluate.nominal_shape_x1e3(Dataset((nominal, grown), ("sphere",)), num_points=count)
    assert list(scores) == [(0, 0)]
    slack = (4 * np.pi * (1.0 + gap) ** 2 + 4 * np.pi) / (2 * np.pi * count)  # as above
    assert scores[(0, 0)] == pytest.approx(1e3 * (gap**2 + slack), rel=0.03)
