"""Tests of the nearest-training-scene baseline against a brute-force lookup written here."""

import dataclasses
import json

import numpy as np
import pytest

from ssd_jax import methods, retrieval, scoring
from ssd_jax.data import Dataset, splits
from ssd_jax.data.kept_surface import NOMINAL
from ssd_jax.methods import ReconstructionFailure, SurfacePoints
from ssd_jax.nearest import NearestConfig, configs
from tests.helpers import make_dataset


def brute_force_answer(train: Dataset, scene, config: NearestConfig) -> tuple[int, int | None]:
    """The (object, deform) key the lookup must pick: raw (force, contact centroid) distance with the
    config's contact weight among the object's deformed training scenes (the default rule)."""
    assert not config.standardised and not config.nominal_in_pool
    candidates = [s for s in train.deformed() if s.object_id == scene.object_id]
    if scene.is_nominal or not candidates:
        return (scene.object_id, None)
    best = min(candidates, key=lambda s: np.sum((s.force - scene.force) ** 2)
               + config.contact_weight**2 * np.sum((s.contact.mean(axis=0) - scene.contact.mean(axis=0)) ** 2))
    return best.key


@pytest.fixture(scope="module")
def split_and_model(tmp_path_factory):
    dataset = make_dataset(num_objects=3, num_deformations=6)
    split = splits.make("random", dataset, num_withheld=2, seed=0)
    model = methods.get("nearest").fit(split.train, tmp_path_factory.mktemp("nearest"), preset="smoke")
    return dataset, split, model


def test_each_test_scene_gets_the_brute_force_nearest_training_scene(split_and_model):
    dataset, split, model = split_and_model
    records = model.extras
    results = methods.get("nearest").reconstruct(model, split.test.scenes)
    for scene, result in zip(split.test.scenes, results):
        assert isinstance(result, SurfacePoints)
        object_id, deform_id = brute_force_answer(split.train, scene, model.config)
        row = np.flatnonzero((records.object_id == object_id)
                             & (records.deform_id == (NOMINAL if deform_id is None else deform_id)))
        np.testing.assert_array_equal(result.points, records.surface[row[0]])
        # The kept points lie on that training scene's GT surface cloud.
        source = dataset.scene(object_id, deform_id).surface
        assert np.isin(result.points, source).all()


def test_the_lookup_follows_the_rule_of_its_config(split_and_model, tmp_path):
    _, split, model = split_and_model
    rule = retrieval.FeatureRule(0.5, True, True)
    other = methods.get("nearest").fit(split.train, tmp_path, preset=configs.preset(
        "smoke", contact_weight=0.5, standardised=True, nominal_in_pool=True))
    assert other.config.rule == rule
    for scene, result in zip(split.test.scenes, methods.get("nearest").reconstruct(other, split.test.scenes)):
        row = retrieval.nearest_by_features(other.extras, scene.object_id, scene.force, scene.contact, rule)
        np.testing.assert_array_equal(result.points, other.extras.surface[row])


def test_it_has_no_parameters_and_reloads_the_same_records_and_rule(split_and_model, tmp_path):
    _, split, model = split_and_model
    assert model.num_params == 0 and model.epochs == 0
    again = methods.get("nearest").load(model.out_dir)
    assert again.config == model.config
    for name in retrieval.FIELDS:
        np.testing.assert_array_equal(getattr(again.extras, name), getattr(model.extras, name))
    saved = json.loads((tmp_path.parent / model.out_dir / "config.json").read_text())["nearest"]
    assert saved == dataclasses.asdict(model.config)


def test_a_training_scene_is_answered_with_itself_at_the_metric_floor(split_and_model):
    dataset, split, model = split_and_model
    scene = split.train.deformed()[0]
    (result,) = methods.get("nearest").reconstruct(model, [scene])
    assert brute_force_answer(split.train, scene, model.config) == scene.key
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


@pytest.mark.parametrize("fields, message", [({"contact_weight": -1.0}, "contact_weight"),
                                             ({"fit_tolerance": -0.1}, "fit_tolerance"),
                                             ({"surface_points": 0}, "surface_points")])
def test_config_refuses_bad_settings(fields, message):
    with pytest.raises(ValueError, match=message):
        NearestConfig(**fields)
