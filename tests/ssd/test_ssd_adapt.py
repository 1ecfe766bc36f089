"""SSD's adapt: a new object's code fitted with the networks frozen, on ``plane_ssd`` with the plane's
height read from the object code (tests/ssd/test_ssd_estimate.py): a new object whose scenes are the plane
z = h gets alpha_0 = h, and nothing else changes; its scenes join the run's records."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from ssd_jax import methods
from ssd_jax.ssd.adapt import AdaptConfig, adapt
from tests.helpers import plane_points, plane_scene
from tests.ssd.test_ssd_estimate import plane_records, plane_ssd, ssd_estimate, with_records


def test_adapt_fits_the_code_of_a_new_object_with_the_networks_frozen():
    model = plane_ssd(height_from="object code")
    adapted = adapt(model, plane_scene(1, None, 0.25), [plane_scene(1, 7, 0.25)])
    assert float(adapted.params["alpha"][1, 0]) == pytest.approx(0.25, abs=0.01)
    frozen = jax.tree_util.tree_map(np.array_equal, {k: model.params[k] for k in ("force", "hyper", "od")},
                                    {k: adapted.params[k] for k in ("force", "hyper", "od")})
    assert all(jax.tree_util.tree_leaves(frozen))
    np.testing.assert_array_equal(adapted.params["alpha"][0], model.params["alpha"][0])
    assert adapted.extras["trained_objects"] == {0, 1} and 1 in adapted.extras["trivial_contacts"]
    mesh = methods.get("ssd").render(adapted, 1, None, np.zeros(3))
    np.testing.assert_allclose(mesh.vertices[:, 2], 0.25, atol=0.01)


def test_adapted_object_joins_the_records_and_is_estimated_from_its_scenes():
    model = plane_ssd(height_from="object code")
    contact = np.random.default_rng(5).uniform(-0.3, 0.3, (12, 3)).astype(np.float32)
    model = with_records(model, plane_records([contact], [0.0]))
    adapted = adapt(model, plane_scene(1, None, 0.25), [plane_scene(1, 7, 0.25)])
    records = adapted.extras["scene_memory"]
    assert records.object_id.tolist() == [0, 1, 1] and records.deform_id.tolist() == [0, -1, 7]
    np.testing.assert_array_equal(records.surface[0], model.extras["scene_memory"].surface[0])
    answer = ssd_estimate.estimate(adapted, 1, np.array([1.0, 0.0, 0.0]), plane_points(0.25))
    assert isinstance(answer, methods.SurfacePoints)  # the new object's own scenes anchor it
    np.testing.assert_allclose(answer.points[:, 2], 0.25, atol=0.01)  # the plane its code gives


def test_adapt_fine_tunes_only_the_parts_it_names():
    model = plane_ssd(height_from="object code")
    config = AdaptConfig(code_steps=20, finetune_steps=5, finetune_lr=1e-3, finetune_parts=("alpha", "hyper", "od"))
    adapted = adapt(model, plane_scene(1, None, 0.25), [plane_scene(1, 7, 0.25)], config)
    unchanged = lambda part: all(jax.tree_util.tree_leaves(  # noqa: E731
        jax.tree_util.tree_map(np.array_equal, model.params[part], adapted.params[part])))
    assert unchanged("force") and not unchanged("hyper") and not unchanged("od")


def test_adapt_fits_code_and_networks_in_one_loop():
    model = plane_ssd(height_from="object code")
    config = AdaptConfig(code_steps=0, finetune_steps=300, finetune_lr=1e-6, finetune_code_lr=1e-2)
    adapted = adapt(model, plane_scene(1, None, 0.25), [plane_scene(1, 7, 0.25)], config)
    assert float(adapted.params["alpha"][1, 0]) == pytest.approx(0.25, abs=0.01)  # the code at its own rate
    moved = jax.tree_util.tree_map(lambda a, b: float(np.max(np.abs(a - b))), model.params["od"], adapted.params["od"])
    # the networks at theirs: an Adam step moves a weight at most (1 - b1) / sqrt(1 - b2) = 3.2 rates
    assert 0 < max(jax.tree_util.tree_leaves(moved)) < 300 * 1e-6 * 3.2
    mesh = methods.get("ssd").render(adapted, 1, None, np.zeros(3))
    np.testing.assert_allclose(mesh.vertices[:, 2], 0.25, atol=0.01)


@pytest.mark.parametrize("fields, message", [
    ({"finetune_code_lr": 0.0}, "finetune_code_lr"),
    ({"finetune_steps": 5, "finetune_code_lr": 1e-2, "finetune_parts": ("hyper", "od")}, "must hold 'alpha'"),
    ({"code_steps": 0}, "nothing fits"),
    ({"code_steps": 0, "finetune_steps": 5, "finetune_parts": ("od",)}, "nothing fits"),
])
def test_adapt_config_refuses_a_fit_without_the_code_or_a_bad_code_rate(fields, message):
    with pytest.raises(ValueError, match=message):
        AdaptConfig(**fields)


@pytest.mark.parametrize("parts", [(), ("alpha", "alpha"), ("alpha", "decoder"), ["alpha"]])
def test_adapt_config_refuses_unknown_or_repeated_parts(parts):
    with pytest.raises(ValueError, match="finetune_parts"):
        AdaptConfig(finetune_parts=parts)
