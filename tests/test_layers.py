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
