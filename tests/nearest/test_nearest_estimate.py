"""The lookup's state estimate: the training scene whose surface the observations lie on (spheres whose
centre is 0.05 x force), the measured force breaking a tie of identical surfaces, and bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ssd_jax import methods
from ssd_jax.data import Dataset, partial
from ssd_jax.nearest import configs
from tests.helpers import make_forces, make_sphere_scene, plane_points
from tests.ssd.test_ssd_estimate import BAD_OBSERVATIONS

nearest = methods.get("nearest")


def sphere_dataset() -> Dataset:
    rng = np.random.default_rng(0)
    scenes = [make_sphere_scene(0, None, np.zeros(3), rng, num_surface=800)]
    scenes += [make_sphere_scene(0, j, force, rng, num_surface=800)
               for j, force in enumerate(make_forces(5, rng))]
    return Dataset(tuple(scenes))


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return nearest.fit(sphere_dataset(), tmp_path_factory.mktemp("nearest"), preset="smoke")


def test_estimate_picks_the_scene_the_observations_lie_on(model):
    for scene in sphere_dataset().scenes:
        answer = nearest.estimate(model, 0, scene.force, partial.observe(scene, "occluded"))
        assert np.allclose(np.linalg.norm(answer.points - 0.05 * scene.force, axis=1), 0.4, atol=1e-4)


def test_the_measured_force_picks_among_scenes_that_fit_alike(tmp_path):
    # two training scenes of the same sphere (the same surface, so densely kept that both keep nearly every
    # point) under different forces: the observations fit both alike, and the scene of the force nearest the
    # measured one answers
    dataset = sphere_dataset()
    twin = dataclasses.replace(dataset.scenes[1], deform_id=99, force=-dataset.scenes[1].force)
    dense = configs.preset("smoke", surface_points=20_000)
    model = nearest.fit(Dataset((*dataset.scenes, twin)), tmp_path, preset=dense)
    observed = partial.observe(dataset.scenes[1], "camera")
    rows = {int(d): r for r, d in enumerate(model.extras.deform_id)}
    for force, deform_id in ((dataset.scenes[1].force, 0), (twin.force, 99)):
        answer = nearest.estimate(model, 0, force, observed)
        np.testing.assert_array_equal(answer.points, model.extras.surface[rows[deform_id]])


def test_estimate_fails_for_an_object_without_scenes(model):
    result = nearest.estimate(model, 7, np.zeros(3), plane_points(0.0))
    assert isinstance(result, methods.ReconstructionFailure) and "object 7" in result.reason


@pytest.mark.parametrize("force, observed, message", BAD_OBSERVATIONS)
def test_a_bad_observation_is_refused(model, force, observed, message):
    with pytest.raises(ValueError, match=message):
        nearest.estimate(model, 0, force, observed)


def test_an_unknown_strategy_is_refused(model):
    assert list(nearest.ESTIMATE_STRATEGIES) == ["best_fit"]
    with pytest.raises(ValueError, match="unknown nearest estimate strategy 'anchored'"):
        nearest.estimate(model, 0, np.zeros(3), plane_points(0.0), "anchored")
