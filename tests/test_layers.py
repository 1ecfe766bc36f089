"""Tests of the shared layers (``ssd_jax.layers``) against numpy written out by hand."""

import jax
import numpy as np
import pytest

from ssd_jax import layers


def test_initialisers_draw_pytorch_and_kaiming_distributions():
    layer = layers.torch_linear(jax.random.PRNGKey(0), 400, 300, scale=0.5)
    bound = 0.5 / np.sqrt(400)
    kernel = np.asarray(layer["kernel"])
    assert kernel.shape == (400, 300) and np.abs(kernel).max() <= bound
    assert kernel.std() == pytest.approx(bound / np.sqrt(3), rel=0.02)  # U(-b, b) has std b / sqrt(3)
    he = layers.he_normal(jax.random.PRNGKey(1), 400, 300)
    assert np.asarray(he["kernel"]).std() == pytest.approx(np.sqrt(2 / 400), rel=0.02)
    assert not np.any(np.asarray(he["bias"]))


def test_force_encoder_matches_a_numpy_forward_pass():
    widths = layers.ForceEncoderWidths((4, 6), (5,), (3, 4), contact_code=2, force_code=3)
    params = layers.force_encoder_init(jax.random.split(jax.random.PRNGKey(2), 5), widths)
    rng = np.random.default_rng(1)
    contact = rng.normal(size=(6, 3)).astype(np.float32)
    mask = np.array([True] * 4 + [False] * 2)
    force = np.array([1.0, -2.0, 0.5], np.float32)
    code, contact_code = layers.force_encoder(params, contact, mask, force)

    def dense(layer, x):
        return x @ np.asarray(layer["kernel"]) + np.asarray(layer["bias"])

    real = contact[mask]
    h = real
    for layer in params["stn_points"]:
        h = np.maximum(dense(layer, h), 0)
    h = h.max(axis=0)
    h = np.maximum(dense(params["stn_head"][0], h), 0)
    transform = dense(params["stn_head"][1], h).reshape(3, 3) + np.eye(3)
    h = np.maximum(dense(params["pointnet"][0], real @ transform), 0)
    h = dense(params["pointnet"][1], h).mean(axis=0)
    expected_contact = np.maximum(dense(params["contact_code"], h), 0)
    expected = dense(params["force_code"], np.concatenate([expected_contact, force]))
    np.testing.assert_allclose(contact_code, expected_contact, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(code, expected, rtol=1e-5, atol=1e-6)
    # A batch: each set's code as alone, whatever its padding (garbage in the padded rows).
    other = rng.normal(size=(6, 3)).astype(np.float32)
    other_mask = np.array([True, True] + [False] * 4)
    other[~other_mask] = 50.0
    batch_codes, _ = layers.force_encoder(params, np.stack([contact, other]), np.stack([mask, other_mask]),
                                          np.stack([force, -force]))
    alone, _ = layers.force_encoder(params, other[:2], other_mask[:2], -force)
    np.testing.assert_allclose(batch_codes[0], code, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batch_codes[1], alone, rtol=1e-5, atol=1e-6)


def pooled_numpy(kernel, bias, x, mask):
    """max over the real points of relu(x @ kernel + bias), float64: (B, C, K) -> (B, F)."""
    h = np.maximum(x @ kernel + bias, 0.0)
    return np.where(mask[:, :, None], h, -np.inf).max(axis=1)


def test_max_pooled_layer_gradient_is_the_max_pools():
    """Its hand-written backward against autodiff of the plain ``jnp.max`` form and against central
    differences in float64; padded points (set to large values) and a feature that no real point
    turns on get no gradient."""
    rng = np.random.default_rng(3)
    b, c, k, f = 3, 7, 5, 6
    layer = {"kernel": rng.normal(size=(k, f)).astype(np.float32), "bias": rng.normal(size=f).astype(np.float32)}
    layer["bias"][0] = -100.0  # feature 0: off at every real point
    x = rng.normal(size=(b, c, k)).astype(np.float32)
    mask = np.ones((b, c), bool)
    mask[0, 4:] = mask[2, 1:] = False
    x[~mask] = 30.0  # padded points would win every maximum
    cotangent = rng.normal(size=(b, f)).astype(np.float32)

    def plain(layer, x):
        h = jax.nn.relu(x @ layer["kernel"] + layer["bias"])
        return jax.numpy.max(jax.numpy.where(mask[:, :, None], h, -jax.numpy.inf), axis=1)

    pooled = layers.max_pooled_relu_dense(layer, x, mask)
    np.testing.assert_allclose(pooled, pooled_numpy(layer["kernel"], layer["bias"], x, mask), rtol=1e-5)
    grads = jax.grad(lambda lay, x: jax.numpy.sum(cotangent * layers.max_pooled_relu_dense(lay, x, mask)),
                     argnums=(0, 1))(layer, x)
    reference = jax.grad(lambda lay, x: jax.numpy.sum(cotangent * plain(lay, x)), argnums=(0, 1))(layer, x)
    for got, want in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(reference)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert not np.any(np.asarray(grads[1])[~mask]) and not np.any(np.asarray(grads[0]["kernel"])[:, 0])

    def objective(kernel, bias, points):
        return float(np.sum(cotangent * pooled_numpy(kernel, bias, points, mask)))

    kernel, bias, points, step = (layer["kernel"].astype(np.float64), layer["bias"].astype(np.float64),
                                  x.astype(np.float64), 1e-6)
    for row, col in ((0, 1), (3, 4), (4, 5)):
        bumped = [kernel.copy(), kernel.copy()]
        bumped[0][row, col] += step
        bumped[1][row, col] -= step
        difference = (objective(bumped[0], bias, points) - objective(bumped[1], bias, points)) / (2 * step)
        assert float(grads[0]["kernel"][row, col]) == pytest.approx(difference, rel=1e-4, abs=1e-5)
    for index in ((0, 2, 1), (1, 6, 0), (2, 0, 3)):
        bumped = [points.copy(), points.copy()]
        bumped[0][index] += step
        bumped[1][index] -= step
        difference = (objective(kernel, bias, bumped[0]) - objective(kernel, bias, bumped[1])) / (2 * step)
        assert float(grads[1][index]) == pytest.approx(difference, rel=1e-4, abs=1e-5)


def test_materialized_transpose_is_the_transpose():
    matrix = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(layers.materialized_transpose(matrix), matrix.T)
    np.testing.assert_array_equal(jax.jit(layers.materialized_transpose)(matrix[:, :1]), matrix[:, :1].T)


def test_feature_major_dense_and_its_gradients_match_a_dense_layer():
    """Value and gradients against numpy written out by hand (float64): y = W^T x + b on (K, N)
    columns, so for the objective sum(c * y): dW = x c^T, db = sum_n c, dx = W c."""
    rng = np.random.default_rng(4)
    k, f, n = 5, 7, 11
    layer = {"kernel": rng.normal(size=(k, f)).astype(np.float32), "bias": rng.normal(size=f).astype(np.float32)}
    features = rng.normal(size=(k, n)).astype(np.float32)
    cotangent = rng.normal(size=(f, n)).astype(np.float32)
    kernel, bias, x, c = (a.astype(np.float64) for a in (layer["kernel"], layer["bias"], features, cotangent))
    np.testing.assert_allclose(layers.feature_major_dense(layer, features), kernel.T @ x + bias[:, None],
                               rtol=1e-5, atol=1e-5)
    grads = jax.jit(jax.grad(lambda lay, x: jax.numpy.sum(cotangent * layers.feature_major_dense(lay, x)),
                             argnums=(0, 1)))(layer, features)
    np.testing.assert_allclose(grads[0]["kernel"], x @ c.T, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(grads[0]["bias"], c.sum(axis=1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(grads[1], kernel @ c, rtol=1e-5, atol=1e-5)
