"""VIRDO's adapt: a new object's code fitted with every network frozen.

The reference is a hand-set VIRDO (``tests/virdo/handmade.py``) whose object
SDF is the plane z = relu(code[0]) and whose deformation is zero: the first
layer's bias head reads the offset from the object code. A new object whose
scenes show the plane z = 0.25 must end with code[0] = 0.25, while every
network and the trained object's code stay as they were. (Scenes that are not
a new object are refused as SSD's are: tests/experiments/test_adaptation.py.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssd_jax.methods import TrainedModel
from ssd_jax.virdo import model as virdo_model
from ssd_jax.virdo.adapt import AdaptConfig, adapt
from tests.helpers import plane_points, plane_scene
from tests.virdo.handmade import CONFIG, affine_layers, handmade_params, plane_sdf_layers


def plane_virdo() -> TrainedModel:
    """Object 0 trained at height 0.1; object 1's row untrained. The SDF is z - relu(code[0])."""
    codes = np.zeros((2, 6))
    codes[0, 0] = 0.1
    params = handmade_params(codes, plane_sdf_layers(np.array([0.0, 0.0, 1.0]), 0.0),
                             affine_layers(np.zeros((3, 3)), np.zeros(3)), np.ones(4), np.zeros((7, 12)),
                             np.zeros(12))
    head = params["object_net"][0]["bias"]  # the first layer's bias [-c, c, 0, ...], c = relu(code[0])
    head["hidden"] = {"kernel": jnp.zeros_like(head["hidden"]["kernel"]).at[0, 0].set(1.0),
                      "bias": jnp.zeros_like(head["hidden"]["bias"])}
    head["output"] = {"kernel": jnp.zeros_like(head["output"]["kernel"]).at[0, 0].set(-1.0).at[0, 1].set(1.0),
                      "bias": head["output"]["bias"]}
    return TrainedModel(method="virdo", params=params, config=CONFIG, num_params=0, train_seconds=0.0, epochs=0,
                        out_dir="", extras={"trained_objects": frozenset({0})})


def sdf_at(params: dict, object_id: int, points: np.ndarray) -> np.ndarray:
    layers = virdo_model.object_weights(params, params["object_codes"][object_id])
    return np.asarray(virdo_model.sdf(layers, jnp.asarray(points)))


def test_the_hand_set_sdf_is_the_plane_of_the_code():
    model = plane_virdo()
    points = np.random.default_rng(0).uniform(-1, 1, (50, 3)).astype(np.float32)
    np.testing.assert_allclose(sdf_at(model.params, 0, points), points[:, 2] - 0.1, atol=1e-6)


@pytest.mark.parametrize("deformations", [0, 2])
def test_adapt_fits_the_new_objects_code_and_nothing_else(deformations):
    model = plane_virdo()
    deformed = [plane_scene(1, 7 + j, 0.25) for j in range(deformations)]
    adapted = adapt(model, plane_scene(1, None, 0.25), deformed, AdaptConfig(code_steps=300))
    assert float(adapted.params["object_codes"][1, 0]) == pytest.approx(0.25, abs=0.01)
    np.testing.assert_allclose(sdf_at(adapted.params, 1, plane_points(0.25)), 0.0, atol=0.01)
    np.testing.assert_array_equal(adapted.params["object_codes"][0], model.params["object_codes"][0])
    frozen = jax.tree_util.tree_map(np.array_equal, {k: model.params[k] for k in ("object_net", "deform_net",
                                                                                  "force_net")},
                                    {k: adapted.params[k] for k in ("object_net", "deform_net", "force_net")})
    assert all(jax.tree_util.tree_leaves(frozen))
    assert adapted.extras["trained_objects"] == {0, 1} and adapted.epochs == 0


def test_adapt_refuses_another_methods_model_and_bad_settings():
    with pytest.raises(ValueError, match="VIRDO's"):
        adapt(TrainedModel("ssd", {}, None, 0, 0.0, 0, ""), plane_scene(1, None, 0.1))
    with pytest.raises(ValueError, match="code_lr"):
        AdaptConfig(code_lr=0.0)
