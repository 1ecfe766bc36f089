"""Tests of the nearest-training-scene baseline against a brute-force lookup written here."""

import numpy as np
import pytest

from ssd_jax import methods, scoring
from ssd_jax.data import Dataset, splits
from ssd_jax.methods import ReconstructionFailure, SurfacePoints
from ssd_jax.data.kept_surface import NOMINAL
from tests.helpers import make_dataset


def brute_force_answer(train: Dataset, scene) -> tuple[int, int | None]:
    """The (object, deform) key the lookup must pick: standardised (force, centroid) distance."""
    deformed = [s for s in train.deformed()]
    rows = np.array([np.concatenate([s.force, s.contact.mean(axis=0)]) for s in deformed], np.float64)
    std = rows.std(axis=0)
    mean, scale = rows.mean(axis=0), np.where(std > 0, std, 1.0)
    candidates = [s for s in deformed if s.object_id == scene.object_id]
    if scene.is_nominal or not candidates:
        return (scene.object_id, None)
    query = (np.concatenate([scene.force, scene.contact.mean(axis=0)]) - mean) / scale
    best = min(candidates, key=lambda s: np.linalg.norm(
        (np.concatenate([s.force, s.contact.mean(axis=0)]) - mean) / scale - query))
    return best.key


@pytest.fixture(scope="module")
def split_and_model(tmp_path_factory):
    dataset = make_dataset(num_objects=3, num_deformations=6)
    split = splits.make("random", dataset, num_withheld=2, seed=0)
    model = methods.get("nearest").fit(split.train, tmp_path_factory.mktemp("nearest"), preset="smoke")
    return dataset, split, model


def test_each_test_scene_gets_the_brute_force_nearest_training_scene(split_and_model):
    dataset, split, model = split_and_model
    library = model.extras
    results = methods.get("nearest").reconstruct(model, split.test.scenes)
    for scene, result in zip(split.test.scenes, results):
        assert isinstance(result, SurfacePoints)
        object_id, deform_id = brute_force_answer(split.train, scene)
        row = np.flatnonzero((library.object_id == object_id)
                             & (library.deform_id == (NOMINAL if deform_id is None else deform_id)))
        np.testing.assert_array_equal(result.points, library.surface[row[0]])
        # The kept points lie on that training scene's GT surface cloud.
        source = dataset.scene(object_id, deform_id).surface
        assert np.isin(result.points, source).all()


def test_it_has_no_parameters_and_reloads_the_same_library(split_and_model, tmp_path):
    _, split, model = split_and_model
    assert model.num_params == 0 and model.epochs == 0
    again = methods.get("nearest").load(model.out_dir)
    np.testing.assert_array_equal(again.extras.surface, model.extras.surface)
    np.testing.assert_array_equal(again.extras.standardiser.scale, model.extras.standardiser.scale)


def test_a_training_scene_is_answered_with_itself_at_the_metric_floor(split_and_model):
    dataset, split, model = split_and_model
    scene = split.train.deformed()[0]
    (result,) = methods.get("nearest").reconstruct(model, [scene])
    assert brute_force_answer(split.train, scene) == scene.key
    metrics = scoring.score(result, scene, num_points=500)
    # Its own surface points: every sample has an exact partner (distance 0) one way.
    forward_only = scoring.score(SurfacePoints(scene.surface, scene.surface), scene, num_points=500)["cd"]
    assert metrics["cd"] == pytest.approx(forward_only, rel=0.5)
    assert metrics["normal_consistency"] > 0.9


def test_nominal_scenes_and_objects_without_deformations_get_the_nominal_shape(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=3)
    split = splits.make("no_deformed", dataset, target=1)
    nearest = methods.get("nearest")
    model = nearest.fit(split.train, tmp_path, preset="smoke")
    results = nearest.reconstruct(model, list(split.test.scenes) + [dataset.nominal(0)])
    nominal_rows = {o: np.flatnonzero((model.extras.object_id == o) & (model.extras.deform_id == NOMINAL))[0]
                    for o in (0, 1)}
    for result in results[:-1]:  # target 1 has no deformed training scene
        np.testing.assert_array_equal(result.points, model.extras.surface[nominal_rows[1]])
    np.testing.assert_array_equal(results[-1].points, model.extras.surface[nominal_rows[0]])
    unknown = nearest.render(model, 7, np.zeros((1, 3)), np.ones(3))
    assert isinstance(unknown, ReconstructionFailure) and "object 7" in unknown.reason
