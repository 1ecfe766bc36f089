"""Tests of the SSD networks against a NumPy reference and their invariants."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import model

SMOKE = ssd_config.preset("smoke")


def numpy_force_code(params, contact, force):
    """Reference F on the real contact points only, written out with NumPy loops over layers."""
    p = jax.tree_util.tree_map(np.asarray, params["force"])
    relu = lambda x: np.maximum(x, 0.0)  # noqa: E731
    h = contact.astype(np.float64)
    for layer in p["stn_points"]:
        h = relu(h @ layer["kernel"] + layer["bias"])
    h = h.max(axis=0)
    for layer in p["stn_head"][:-1]:
        h = relu(h @ layer["kernel"] + layer["bias"])
    last = p["stn_head"][-1]
    transform = (h @ last["kernel"] + last["bias"]).reshape(3, 3) + np.eye(3)
    h = contact @ transform
    for layer in p["pointnet"][:-1]:
        h = relu(h @ layer["kernel"] + layer["bias"])
    last = p["pointnet"][-1]
    h = (h @ last["kernel"] + last["bias"]).mean(axis=0)
    code = relu(h @ p["contact_code"]["kernel"] + p["contact_code"]["bias"])
    joined = np.concatenate([code, force])
    return joined @ p["force_code"]["kernel"] + p["force_code"]["bias"]


def numpy_displace(params, object_id, z, points):
    """Reference Psi + FiLM-modulated OD with NumPy."""
    p = jax.tree_util.tree_map(np.asarray, params)
    relu = lambda x: np.maximum(x, 0.0)  # noqa: E731
    h = np.concatenate([p["alpha"][object_id], z])
    for layer in p["hyper"][:-1]:
        h = relu(h @ layer["kernel"] + layer["bias"])
    theta = h @ p["hyper"][-1]["kernel"] + p["hyper"][-1]["bias"]
    width = p["od"]["output"]["kernel"].shape[0]
    theta = theta.reshape(-1, 2, width)  # (depth, gamma/beta, width)
    x = points.astype(np.float64)
    bands = (p["od"]["hidden"][0]["kernel"].shape[0] - 3) // 6
    if bands:  # x, then sin(2^k pi x_i) and cos(2^k pi x_i), k-major, axis-minor
        angles = np.concatenate([np.pi * 2.0**k * x for k in range(bands)], axis=1)
        x = np.concatenate([x, np.sin(angles), np.cos(angles)], axis=1)
    for depth, layer in enumerate(p["od"]["hidden"]):
        x = relu((x @ layer["kernel"] + layer["bias"]) * (1 + theta[depth, 0]) + theta[depth, 1])
    return x @ p["od"]["output"]["kernel"] + p["od"]["output"]["bias"]


@pytest.fixture(scope="module")
def smoke_params():
    params = model.init(jax.random.PRNGKey(0), SMOKE, num_objects=3)
    # Larger OD output and FiLM weights than at init, so that the tests see real displacements.
    params["od"]["output"]["kernel"] = params["od"]["output"]["kernel"] * 1e3
    params["hyper"][-1]["kernel"] = params["hyper"][-1]["kernel"] * 10
    return params


def test_paper_model_has_about_a_million_parameters():
    params = model.init(jax.random.PRNGKey(0), ssd_config.preset("paper"), num_objects=6)
    counts = model.count_params(params)
    assert counts["alpha"] == 36
    assert counts["total"] == sum(counts[k] for k in ("alpha", "force", "hyper", "od"))
    assert 0.9e6 <= counts["total"] <= 1.1e6
    assert params["alpha"].std() == pytest.approx(0.1, rel=0.5)


def test_force_code_and_displace_match_numpy_reference(smoke_params):
    rng = np.random.default_rng(1)
    contact = rng.uniform(-1, 1, (7, 3)).astype(np.float32)
    force = np.array([0.5, -2.0, 1.0], np.float32)
    z = model.force_code(smoke_params, contact, np.ones(7, bool), force)
    np.testing.assert_allclose(z, numpy_force_code(smoke_params, contact, force), rtol=1e-4, atol=1e-5)
    points = rng.uniform(-1, 1, (50, 3)).astype(np.float32)
    d = model.displace(smoke_params, 2, z, points)
    np.testing.assert_allclose(d, numpy_displace(smoke_params, 2, np.asarray(z), points), rtol=1e-4, atol=1e-5)


def test_frequency_bands_widen_ods_input_and_match_numpy_reference():
    config = ssd_config.preset("smoke", od_frequency_bands=2)
    params = model.init(jax.random.PRNGKey(5), config, num_objects=2)
    assert params["od"]["hidden"][0]["kernel"].shape == (3 + 6 * 2, config.od_width)
    params["od"]["output"]["kernel"] = params["od"]["output"]["kernel"] * 1e3
    encoded = model.positional_encoding(jnp.array([[0.5, 0.25, -1.0]]), 2)[0]
    expected = [0.5, 0.25, -1.0, 1.0, np.sqrt(0.5), 0.0, 0.0, 1.0, 0.0,
                0.0, np.sqrt(0.5), -1.0, -1.0, 0.0, 1.0]  # sin pi x, sin 2 pi x, cos pi x, cos 2 pi x
    np.testing.assert_allclose(encoded, expected, atol=1e-6)
    rng = np.random.default_rng(6)
    points = rng.uniform(-1, 1, (40, 3)).astype(np.float32)
    z = rng.normal(size=config.force_code_size).astype(np.float32)
    d = model.displace(params, 1, z, points)
    np.testing.assert_allclose(d, numpy_displace(params, 1, z, points), rtol=1e-4, atol=1e-5)
    assert float(jnp.max(jnp.abs(d))) > 1e-3
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="od_frequency_bands"):
            ssd_config.preset("smoke", od_frequency_bands=bad)


def test_padded_contacts_give_the_unpadded_code(smoke_params):
    rng = np.random.default_rng(2)
    contact = rng.uniform(-1, 1, (5, 3)).astype(np.float32)
    force = np.array([1.0, 0.0, -1.0], np.float32)
    unpadded = model.force_code(smoke_params, contact, np.ones(5, bool), force)
    padded = np.concatenate([contact, rng.uniform(-50, 50, (11, 3)).astype(np.float32)])
    mask = np.arange(16) < 5
    np.testing.assert_allclose(
        model.force_code(smoke_params, padded, mask, force), unpadded, rtol=1e-5, atol=1e-6
    )
    shuffled = rng.permutation(16)
    np.testing.assert_allclose(
        model.force_code(smoke_params, padded[shuffled], mask[shuffled], force), unpadded,
        rtol=1e-5, atol=1e-6,
    )


def test_displace_jit_equals_eager_and_vmap_equals_loop(smoke_params):
    rng = np.random.default_rng(3)
    points = jnp.asarray(rng.uniform(-1, 1, (4, 30, 3)), jnp.float32)
    codes = jnp.asarray(rng.normal(size=(4, SMOKE.force_code_size)), jnp.float32)
    ids = jnp.array([0, 1, 2, 1])
    eager = model.displace(smoke_params, ids[0], codes[0], points[0])
    jitted = jax.jit(model.displace)(smoke_params, ids[0], codes[0], points[0])
    np.testing.assert_allclose(jitted, eager, rtol=1e-5, atol=1e-6)
    batched = jax.vmap(model.displace, in_axes=(None, 0, 0, 0))(smoke_params, ids, codes, points)
    looped = np.stack([model.displace(smoke_params, ids[k], codes[k], points[k]) for k in range(4)])
    np.testing.assert_allclose(batched, looped, rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(eager))) > 1e-3  # a real displacement, not a trivially zero one


@pytest.mark.parametrize("bands", [0, 2])
def test_feature_major_od_is_the_same_function_with_the_same_gradients(bands):
    """Training's OD (feature-major activations, hand-written matrix-product gradients) against the
    NumPy reference for values and against autodiff of the row-major ``apply_od`` for gradients."""
    config = ssd_config.preset("smoke", od_frequency_bands=bands)
    params = model.init(jax.random.PRNGKey(7), config, num_objects=3)
    params["od"]["output"]["kernel"] = params["od"]["output"]["kernel"] * 1e3
    params["hyper"][-1]["kernel"] = params["hyper"][-1]["kernel"] * 10
    rng = np.random.default_rng(8)
    points = jnp.asarray(rng.uniform(-1, 1, (3, 20, 3)), jnp.float32)
    codes = jnp.asarray(rng.normal(size=(3, config.force_code_size)), jnp.float32)
    ids = jnp.array([2, 0, 2])
    theta = model.modulation(params, ids, codes)
    batched = model.apply_od_feature_major(params, theta, points)
    for k in range(3):
        reference = numpy_displace(params, int(ids[k]), np.asarray(codes[k]), np.asarray(points[k]))
        np.testing.assert_allclose(batched[k], reference, rtol=1e-4, atol=1e-5)
    weights = jnp.asarray(rng.normal(size=(3, 20, 3)), jnp.float32)

    def objective(apply, od, theta):
        return jnp.sum(weights * apply({"od": od}, theta, points) ** 2)

    grads = jax.jit(jax.grad(functools.partial(objective, model.apply_od_feature_major), argnums=(0, 1)))(
        params["od"], theta)
    reference = jax.grad(functools.partial(objective, model.apply_od), argnums=(0, 1))(params["od"], theta)
    for got, want in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(reference)):
        scale = float(jnp.max(jnp.abs(want)))
        assert scale > 0
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * scale)


def test_displacement_is_about_zero_at_init():
    params = model.init(jax.random.PRNGKey(4), ssd_config.preset("paper"), num_objects=6)
    rng = np.random.default_rng(4)
    points = rng.uniform(-1, 1, (500, 3)).astype(np.float32)
    contact = rng.uniform(-1, 1, (20, 3)).astype(np.float32)
    for object_id, force in [(0, np.zeros(3)), (5, np.array([3.0, -4.0, 1.0]))]:
        z = model.force_code(params, contact, np.ones(20, bool), force.astype(np.float32))
        d = model.displace(params, object_id, z, points)
        assert float(jnp.max(jnp.linalg.norm(d, axis=-1))) < 0.02


def test_init_refuses_no_objects():
    with pytest.raises(ValueError, match="num_objects"):
        model.init(jax.random.PRNGKey(0), SMOKE, num_objects=0)
