"""VIRDO networks: parameter counts, hyper-network output layout, initialisation, force encoder."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssd_jax.virdo import config as configs
from ssd_jax.virdo.model import ReluMLP, VirdoNetworks, main_net_shapes, parameter_counts


def _hyper_count(code_size: int, hidden: int, layer_widths: list[int]) -> int:
    """Closed form: one head Linear(code -> hidden) + Linear(hidden -> numel) per main-net tensor."""
    total = 0
    for fan_in, fan_out in zip(layer_widths[:-1], layer_widths[1:]):
        for numel in (fan_in * fan_out, fan_out):
            total += (code_size + 1) * hidden + (hidden + 1) * numel
    return total


def _force_count() -> int:
    """Closed form of VIRDO's PointNet force encoder (STN3d, 3-64-128-64, 64->4, 7->12)."""
    def dense(i, o):
        return (i + 1) * o
    stn = dense(3, 64) + dense(64, 128) + dense(128, 1024) + dense(1024, 512) + dense(512, 256) + dense(256, 9)
    feat = dense(3, 64) + dense(64, 128) + dense(128, 64)
    return stn + feat + dense(64, 4) + dense(7, 12)


def test_parameter_count_matches_closed_form_and_paper():
    counts = parameter_counts(configs.paper(), num_objects=6)
    assert counts["object_codes"] == 36
    assert counts["object_net"] == _hyper_count(6, 256, [3, 256, 256, 256, 1])
    assert counts["deform_net"] == _hyper_count(18, 256, [3, 256, 256, 3])
    assert counts["force_net"] == _force_count()
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert abs(counts["total"] - 52.6e6) <= 0.05 * 52.6e6  # the paper's Table IV: 52.6M


def test_hyper_output_is_the_main_net_pytree_and_runs_it():
    config = configs.smoke()
    networks = VirdoNetworks(config)
    params = networks.init(0, num_objects=2)
    weights = networks.object_weights(params, params["object_codes"][1])
    reference = ReluMLP(networks.sdf_features).init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))["params"]
    assert jax.tree_util.tree_structure(weights) == jax.tree_util.tree_structure(reference)
    shapes = jax.tree_util.tree_map(lambda a: a.shape, weights)
    assert shapes == jax.tree_util.tree_map(lambda a: a.shape, reference)
    assert shapes == main_net_shapes(3, networks.sdf_features)

    points = np.random.default_rng(0).uniform(-1, 1, (7, 3)).astype(np.float32)
    h = points.astype(np.float64)
    layers = [weights[f"Dense_{i}"] for i in range(len(weights))]
    for i, layer in enumerate(layers):  # plain numpy forward pass as the reference
        h = h @ np.asarray(layer["kernel"], np.float64) + np.asarray(layer["bias"], np.float64)
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    np.testing.assert_allclose(np.asarray(networks.sdf(weights, jnp.asarray(points))), h[:, 0], rtol=1e-4, atol=1e-6)


def test_initialisation_follows_virdo():
    config = configs.paper()
    networks = VirdoNetworks(config)
    params = networks.init(3, num_objects=6)
    assert float(jnp.std(params["object_codes"])) == pytest.approx(0.1, rel=0.5)
    head = params["object_net"]["Dense_1_kernel"]
    # last layer: Kaiming normal on fan-in 256, divided by 100
    assert float(jnp.std(head["output"]["kernel"])) == pytest.approx(math.sqrt(2 / 256) / 100, rel=0.02)
    # its bias: U(+-1/fan_in of the generated layer's input, 256)
    assert float(jnp.max(jnp.abs(head["output"]["bias"]))) <= 1 / 256
    assert float(jnp.std(head["hidden"]["kernel"])) == pytest.approx(math.sqrt(2 / 6), rel=0.1)
    first = params["object_net"]["Dense_0_kernel"]["output"]["bias"]
    assert 0.9 / 3 < float(jnp.max(jnp.abs(first))) <= 1 / 3


def test_force_encoder_is_permutation_invariant_and_ignores_padding():
    networks = VirdoNetworks(configs.smoke())
    params = networks.init(0, num_objects=1)
    rng = np.random.default_rng(1)
    contact = rng.uniform(-1, 1, (9, 3)).astype(np.float32)
    force = np.array([0.3, -1.0, 2.0], np.float32)
    code, contact_code = networks.force_code(params, contact, np.ones(9, bool), force)
    assert code.shape == (12,) and contact_code.shape == (4,)
    permuted, _ = networks.force_code(params, contact[::-1], np.ones(9, bool), force)
    padded_contact = np.concatenate([contact, rng.uniform(-1, 1, (5, 3)).astype(np.float32)])
    padded, _ = networks.force_code(params, padded_contact, np.arange(14) < 9, force)
    np.testing.assert_allclose(permuted, code, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(padded, code, rtol=1e-5, atol=1e-6)
    other, _ = networks.force_code(params, contact, np.ones(9, bool), -force)
    assert not np.allclose(other, code)


def test_deformed_sdf_is_the_object_sdf_at_the_displaced_point():
    networks = VirdoNetworks(configs.smoke())
    params = networks.init(0, num_objects=1)
    object_weights = networks.object_weights(params, params["object_codes"][0])
    deform_weights = networks.deform_weights(params, jnp.ones(12), params["object_codes"][0])
    points = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (11, 3)), jnp.float32)
    sdf, displacement = networks.deformed_sdf(object_weights, deform_weights, points)
    assert displacement.shape == (11, 3)
    np.testing.assert_allclose(sdf, networks.sdf(object_weights, points + displacement), rtol=1e-6)
