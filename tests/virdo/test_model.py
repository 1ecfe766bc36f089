"""VIRDO networks: parameter counts, hyper-network output layout, initialisation, force encoder."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssd_jax.virdo import config as configs
from ssd_jax.virdo import model

SMOKE = configs.preset("smoke")


def _hyper_count(code_size: int, hidden: int, layer_widths: list[int]) -> int:
    """Closed form: a head Linear(code -> hidden) + Linear(hidden -> numel) per main-net tensor."""
    total = 0
    for fan_in, fan_out in zip(layer_widths[:-1], layer_widths[1:]):
        for numel in (fan_in * fan_out, fan_out):
            total += (code_size + 1) * hidden + (hidden + 1) * numel
    return total


def _force_count() -> int:
    """Closed form of VIRDO's PointNet force encoder (STN3d, 3-64-128-64, 64->4, 7->12)."""
    def dense(i, o):
        return (i + 1) * o
    stn = (dense(3, 64) + dense(64, 128) + dense(128, 1024) + dense(1024, 512) + dense(512, 256)
           + dense(256, 9))
    feat = dense(3, 64) + dense(64, 128) + dense(128, 64)
    return stn + feat + dense(64, 4) + dense(7, 12)


def test_parameter_count_matches_closed_form_and_paper():
    counts = model.parameter_counts(configs.preset("paper"), num_objects=6)
    assert counts["object_codes"] == 36
    assert counts["object_net"] == _hyper_count(6, 256, [3, 256, 256, 256, 1])
    assert counts["deform_net"] == _hyper_count(18, 256, [3, 256, 256, 3])
    assert counts["force_net"] == _force_count()
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert counts["total"] == 52_376_021
    assert abs(counts["total"] - 52.6e6) <= 0.05 * 52.6e6  # the paper's Table IV: 52.6M


def test_hyper_output_is_the_main_net_and_runs_it():
    params = model.fresh_params(SMOKE, num_objects=2)
    weights = model.object_weights(params, params["object_codes"][1])
    shapes = [{name: tuple(a.shape) for name, a in layer.items()} for layer in weights]
    assert shapes == [{"kernel": (3, 32), "bias": (32,)}, {"kernel": (32, 32), "bias": (32,)},
                      {"kernel": (32, 32), "bias": (32,)}, {"kernel": (32, 1), "bias": (1,)}]

    points = np.random.default_rng(0).uniform(-1, 1, (7, 3)).astype(np.float32)
    h = points.astype(np.float64)
    for i, layer in enumerate(weights):  # plain numpy forward pass as the reference
        h = h @ np.asarray(layer["kernel"], np.float64) + np.asarray(layer["bias"], np.float64)
        if i < len(weights) - 1:
            h = np.maximum(h, 0.0)
    np.testing.assert_allclose(np.asarray(model.sdf(weights, jnp.asarray(points))), h[:, 0],
                               rtol=1e-4, atol=1e-6)


def test_a_head_is_a_two_layer_relu_net_of_the_code():
    params = model.fresh_params(SMOKE, num_objects=1)
    code = np.random.default_rng(4).normal(size=6).astype(np.float32)
    head = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64),
                                  params["object_net"][1]["kernel"])
    hidden = np.maximum(code @ head["hidden"]["kernel"] + head["hidden"]["bias"], 0.0)
    expected = (hidden @ head["output"]["kernel"] + head["output"]["bias"]).reshape(32, 32)
    generated = model.object_weights(params, jnp.asarray(code))[1]["kernel"]
    np.testing.assert_allclose(np.asarray(generated), expected, rtol=1e-4, atol=1e-7)


def test_initialisation_follows_virdo():
    params = model.fresh_params(configs.preset("paper", seed=3), num_objects=6)
    assert float(jnp.std(params["object_codes"])) == pytest.approx(0.1, rel=0.5)
    head = params["object_net"][1]["kernel"]
    # last layer: Kaiming normal on fan-in 256, divided by 100
    expected_std = math.sqrt(2 / 256) / 100
    assert float(jnp.std(head["output"]["kernel"])) == pytest.approx(expected_std, rel=0.02)
    # its bias: U(+-1/fan_in of the generated layer's input, 256)
    assert float(jnp.max(jnp.abs(head["output"]["bias"]))) <= 1 / 256
    assert float(jnp.std(head["hidden"]["kernel"])) == pytest.approx(math.sqrt(2 / 6), rel=0.1)
    assert float(jnp.max(jnp.abs(head["hidden"]["bias"]))) <= 1 / math.sqrt(6)
    first = params["object_net"][0]["kernel"]["output"]["bias"]
    assert 0.9 / 3 < float(jnp.max(jnp.abs(first))) <= 1 / 3
    bias_head = params["object_net"][0]["bias"]["output"]["bias"]  # a generated bias: U(+-1/256)
    assert 0.9 / 256 < float(jnp.max(jnp.abs(bias_head))) <= 1 / 256


def test_initial_values_follow_the_seed_and_the_object_nets_ignore_main_stage_settings():
    params = model.fresh_params(SMOKE, num_objects=2)
    same = model.fresh_params(SMOKE, num_objects=2)
    other_seed = model.fresh_params(dataclasses.replace(SMOKE, seed=1), num_objects=2)
    wider_main = model.fresh_params(configs.preset("smoke", main={"deform_hidden": 8}), 2)
    for part in model.PARTS:
        assert jax.tree_util.tree_all(
            jax.tree_util.tree_map(np.array_equal, params[part], same[part])
        ), part
    assert not np.array_equal(params["object_codes"], other_seed["object_codes"])
    for part in ("object_codes", "object_net"):
        assert jax.tree_util.tree_all(
            jax.tree_util.tree_map(np.array_equal, params[part], wider_main[part])
        ), part


def test_force_encoder_is_permutation_invariant_and_ignores_padding():
    params = model.fresh_params(SMOKE, num_objects=1)
    rng = np.random.default_rng(1)
    contact = rng.uniform(-1, 1, (9, 3)).astype(np.float32)
    force = np.array([0.3, -1.0, 2.0], np.float32)
    code, contact_code = model.force_code(params, contact, np.ones(9, bool), force)
    assert code.shape == (12,) and contact_code.shape == (4,)
    permuted, _ = model.force_code(params, contact[::-1], np.ones(9, bool), force)
    padded_contact = np.concatenate([contact, rng.uniform(-1, 1, (5, 3)).astype(np.float32)])
    padded, _ = model.force_code(params, padded_contact, np.arange(14) < 9, force)
    np.testing.assert_allclose(permuted, code, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(padded, code, rtol=1e-5, atol=1e-6)
    other, _ = model.force_code(params, contact, np.ones(9, bool), -force)
    assert not np.allclose(other, code)


def test_deformed_sdf_is_the_object_sdf_at_the_displaced_point():
    params = model.fresh_params(SMOKE, num_objects=1)
    object_weights = model.object_weights(params, params["object_codes"][0])
    deform_weights = model.deform_weights(params, jnp.ones(12), params["object_codes"][0])
    points = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (11, 3)), jnp.float32)
    sdf, displacement = model.deformed_sdf(object_weights, deform_weights, points)
    assert displacement.shape == (11, 3)
    np.testing.assert_allclose(sdf, model.sdf(object_weights, points + displacement), rtol=1e-6)
