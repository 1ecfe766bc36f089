"""Chamfer distance: properties against a brute-force float64 reference and invariants.

Clouds have fixed shapes (A: 7 points, B: 9 points, batches of 4) so JAX
compiles each function once and hypothesis only varies the values.
"""

import functools

import hypothesis.extra.numpy as hnp
import hypothesis.strategies as st
import jax
import numpy as np
import pytest
from hypothesis import given, settings

from ssd_jax import chamfer

NUM_A, NUM_B, BATCH = 7, 9, 4
SETTINGS = settings(max_examples=30, deadline=None)
coordinates = st.floats(-1.0, 1.0, width=32, allow_subnormal=False)


def clouds(count: int, batch: tuple = ()):
    return hnp.arrays(np.float32, batch + (count, 3), elements=coordinates)


def brute_one_way(a, b, a_mask=None, b_mask=None) -> float:
    """Reference: float64, full distance matrix, explicit masks."""
    a = np.asarray(a, np.float64)[np.ones(len(a), bool) if a_mask is None else a_mask]
    b = np.asarray(b, np.float64)[np.ones(len(b), bool) if b_mask is None else b_mask]
    sq_dist = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return float(sq_dist.min(axis=1).mean())


def brute_chamfer(a, b) -> float:
    return 0.5 * (brute_one_way(a, b) + brute_one_way(b, a))


one_way = jax.jit(chamfer.one_way, static_argnames="chunk_size")
chamfer_distance = jax.jit(chamfer.chamfer_distance, static_argnames="chunk_size")
chamfer_gradient = jax.jit(jax.grad(chamfer.chamfer_distance, argnums=(0, 1)))
batched_chamfer = jax.jit(jax.vmap(chamfer.chamfer_distance))


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B))
def test_equals_brute_force_reference(a, b):
    np.testing.assert_allclose(float(one_way(a, b)), brute_one_way(a, b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        float(chamfer_distance(a, b)), brute_chamfer(a, b), rtol=1e-5, atol=1e-6
    )


@SETTINGS
@given(clouds(NUM_A))
def test_zero_on_identical_clouds(a):
    assert float(chamfer_distance(a, a)) <= 1e-6


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B))
def test_symmetric_and_non_negative(a, b):
    forward, backward = float(chamfer_distance(a, b)), float(chamfer_distance(b, a))
    np.testing.assert_allclose(forward, backward, rtol=1e-6)
    assert forward >= 0.0 and float(one_way(a, b)) >= 0.0 and float(one_way(b, a)) >= 0.0


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B), st.randoms(use_true_random=False))
def test_permutation_invariant(a, b, random):
    a_order, b_order = list(range(NUM_A)), list(range(NUM_B))
    random.shuffle(a_order)
    random.shuffle(b_order)
    np.testing.assert_allclose(
        float(chamfer_distance(a[a_order], b[b_order])),
        float(chamfer_distance(a, b)),
        rtol=1e-5,
        atol=1e-7,
    )


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B), hnp.arrays(np.float32, (3,), elements=coordinates))
def test_translation_invariant(a, b, shift):
    np.testing.assert_allclose(
        float(chamfer_distance(a + shift, b + shift)),
        float(chamfer_distance(a, b)),
        rtol=1e-4,
        atol=1e-5,
    )


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B), st.floats(0.1, 10.0))
def test_scales_with_square_of_scale(a, b, scale):
    scale = np.float32(scale)
    np.testing.assert_allclose(
        float(chamfer_distance(scale * a, scale * b)),
        scale**2 * float(chamfer_distance(a, b)),
        rtol=1e-4,
        atol=1e-7,
    )


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B), st.integers(-3, 3))
def test_power_of_two_scale_is_exact(a, b, exponent):
    scale = np.float32(2.0**exponent)
    assert float(one_way(scale * a, scale * b)) == scale**2 * float(one_way(a, b))


@SETTINGS
@given(clouds(NUM_B), st.randoms(use_true_random=False))
def test_subset_to_superset_is_zero(b, random):
    subset = b[random.sample(range(NUM_B), NUM_A)]
    assert float(one_way(subset, b)) <= 1e-6
    assert float(one_way(b, subset)) >= 0.0


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B))
def test_gradients_are_finite(a, b):
    grad_a, grad_b = chamfer_gradient(a, b)
    assert np.all(np.isfinite(grad_a)) and np.all(np.isfinite(grad_b))


def test_gradient_matches_analytic_nearest_neighbour_gradient():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-1, 1, (NUM_A, 3)), rng.uniform(-1, 1, (NUM_B, 3))
    nearest = ((a[:, None] - b[None]) ** 2).sum(-1).argmin(1)
    expected_a = 2.0 * (a - b[nearest]) / NUM_A
    expected_b = np.zeros_like(b)
    np.add.at(expected_b, nearest, -expected_a)
    grad_a, grad_b = jax.grad(chamfer.one_way, argnums=(0, 1))(
        a.astype(np.float32), b.astype(np.float32)
    )
    np.testing.assert_allclose(grad_a, expected_a, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(grad_b, expected_b, rtol=1e-5, atol=1e-6)


masks = hnp.arrays(bool, (NUM_B,), elements=st.booleans()).filter(np.any)


@SETTINGS
@given(clouds(NUM_B), clouds(NUM_B), masks, masks)
def test_masked_equals_reference_on_real_points(a, b, a_mask, b_mask):
    np.testing.assert_allclose(
        float(one_way(a, b, a_mask, b_mask)),
        brute_one_way(a, b, a_mask, b_mask),
        rtol=1e-5,
        atol=1e-6,
    )


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B), clouds(3), clouds(4))
def test_masked_padded_equals_unpadded(a, b, a_padding, b_padding):
    a_padded, b_padded = np.concatenate([a, 5 * a_padding]), np.concatenate([b_padding, b])
    a_mask = np.arange(NUM_A + 3) < NUM_A
    b_mask = np.arange(NUM_B + 4) >= 4
    padded = float(chamfer_distance(a_padded, b_padded, a_mask, b_mask))
    np.testing.assert_allclose(padded, float(chamfer_distance(a, b)), rtol=1e-6, atol=1e-7)


@SETTINGS
@given(clouds(NUM_A, (BATCH,)), clouds(NUM_B, (BATCH,)))
def test_vmap_over_batch_equals_loop(a, b):
    batched = batched_chamfer(a, b)
    looped = [float(chamfer_distance(a[i], b[i])) for i in range(BATCH)]
    np.testing.assert_allclose(batched, looped, rtol=1e-6, atol=1e-7)


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B))
def test_result_independent_of_chunk_size(a, b):
    reference = float(chamfer_distance(a, b, chunk_size=1024))
    for chunk_size in (1, 3, NUM_A):
        np.testing.assert_allclose(
            float(chamfer_distance(a, b, chunk_size=chunk_size)), reference, rtol=1e-6, atol=1e-7
        )


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B))
def test_jit_equals_eager(a, b):
    with jax.disable_jit():
        eager = float(chamfer.chamfer_distance(a, b))
    np.testing.assert_allclose(float(chamfer_distance(a, b)), eager, rtol=1e-6, atol=1e-7)


def test_nearest_index_matches_brute_force():
    rng = np.random.default_rng(1)
    a, b = rng.uniform(-1, 1, (50, 3)), rng.uniform(-1, 1, (40, 3))
    b_mask = rng.uniform(size=40) < 0.5
    expected = np.where(b_mask[None], ((a[:, None] - b[None]) ** 2).sum(-1), np.inf).argmin(1)
    found = chamfer.nearest_index(a.astype(np.float32), b.astype(np.float32), b_mask, chunk_size=16)
    np.testing.assert_array_equal(found, expected)


def float32_first_nearest(a: np.ndarray, b: np.ndarray, b_mask: np.ndarray) -> np.ndarray:
    """NumPy's argmin (the first of equal minima) over the float32 sums of squared differences."""
    a, b = a.astype(np.float32), b.astype(np.float32)
    dist = sum((a[:, None, k] - b[None, :, k]) ** 2 for k in range(3))
    return np.where(b_mask[None], dist, np.float32(np.inf)).argmin(1)


@pytest.mark.parametrize("num_b", [333, 7000, 33000])
def test_nearest_index_is_argmins_first_index_among_tied_points(num_b):
    """Exact ties (copies of one point in b, at indices below and above a masked copy) go to the
    first real copy; 33,000 candidates are past the two-pass search's 15-bit index and take
    ``argmin``."""
    rng = np.random.default_rng(num_b)
    b = rng.uniform(-1, 1, (num_b, 3)).astype(np.float32)
    a = rng.uniform(-1, 1, (64, 3)).astype(np.float32)
    copies = np.array([5, 9, 300, num_b - 1])
    b[copies] = b[copies[0]]
    a[:8] = b[copies[0]] + np.float32(1e-3)
    b_mask = rng.uniform(size=num_b) < 0.9
    b_mask[copies] = [False, True, True, True]
    found = chamfer.nearest_index(a, b, b_mask, chunk_size=48)
    np.testing.assert_array_equal(found, float32_first_nearest(a, b, b_mask))
    assert np.all(np.asarray(found[:8]) == 9)


@functools.cache
def grid_cloud(shape=(28, 28, 26)) -> np.ndarray:
    """(20384, 3) float32 points of a regular grid over [-1, 1]^3, spacing >= 0.074."""
    axes = [np.linspace(-1, 1, n) for n in shape]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)


def test_large_clouds_are_chunked_and_exact():
    """20k x 20k under jit: temporaries far below one full distance matrix; analytic value.

    B is A shifted by a vector much shorter than half the grid spacing, so every
    point's nearest neighbour is its shifted copy and one_way = |shift|^2.
    """
    a = grid_cloud()
    shift = np.float32([0.01, 0.005, 0.0])
    compiled = jax.jit(chamfer.one_way).lower(a, a + shift).compile()
    full_matrix_bytes = a.shape[0] ** 2 * 4
    memory = compiled.memory_analysis()
    if memory is None:
        pytest.skip("this backend gives no compiled memory analysis")
    assert memory.temp_size_in_bytes < full_matrix_bytes / 10
    np.testing.assert_allclose(float(compiled(a, a + shift)), float(shift @ shift), rtol=1e-4)


def test_the_search_tells_apart_neighbours_a_cancelling_distance_confuses():
    """Two candidates 0.01 from points near the unit box's corner, their squared distances 1e-4
    and 1e-4 (1 + 4e-4) apart: within the ~1e-7 |a|^2 cancellation error of |a|^2 + |b|^2 - 2 a.b
    (which, on a GPU, JAX's default TF32 matrix product makes far larger), and well outside the
    error of the coordinate differences the search sums. It must pick the nearer every time."""
    rng = np.random.default_rng(0)
    a = rng.uniform(0.85, 0.95, (256, 3)).astype(np.float32)
    direction = rng.normal(size=(256, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    nearer = a + (0.01 * direction).astype(np.float32)
    farther = a + (0.01 * (1 + 2e-4) * direction[:, [1, 2, 0]]).astype(np.float32)
    true_sq = lambda b: np.sum((b.astype(np.float64) - a) ** 2, axis=1)  # noqa: E731
    assert np.all(true_sq(farther) > true_sq(nearer) * (1 + 2e-4))
    candidates = np.stack([farther, nearer], axis=1)  # (256, 2, 3): each point's own two
    index = jax.vmap(chamfer.nearest_index)(a[:, None, :], candidates)[:, 0]
    np.testing.assert_array_equal(index, np.ones(len(a)))
    jaxpr = str(jax.make_jaxpr(chamfer.chamfer_distance)(grid_cloud()[:40], grid_cloud()[:30]))
    assert "dot_general" not in jaxpr  # no matrix product whose precision a GPU could lower


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B))
def test_kdtree_evaluation_equals_brute_force_reference(a, b):
    np.testing.assert_allclose(chamfer.chamfer_distance_kdtree(a, b), brute_chamfer(a, b),
                               rtol=1e-9, atol=1e-12)


def test_kdtree_evaluation_equals_dense_search_on_large_clouds():
    rng = np.random.default_rng(5)
    a = rng.uniform(-1, 1, (3000, 3)).astype(np.float32)
    b = rng.uniform(-1, 1, (5000, 3)).astype(np.float32)
    np.testing.assert_allclose(chamfer.chamfer_distance_kdtree(a, b),
                               float(chamfer_distance(a, b)), rtol=1e-5)


@pytest.mark.parametrize("shapes", [((0, 3), (4, 3)), ((4, 3), (0, 3)), ((4, 2), (4, 3))])
def test_kdtree_evaluation_refuses_empty_or_misshapen_clouds(shapes):
    with pytest.raises(ValueError, match="non-empty"):
        chamfer.chamfer_distance_kdtree(np.zeros(shapes[0]), np.zeros(shapes[1]))


near_chamfer = jax.jit(chamfer.near_chamfer_distance)
NEAR_RTOL = 2.0 ** (max(NUM_A, NUM_B - 1).bit_length() - 23)  # the documented bound for 9 points


@SETTINGS
@given(clouds(NUM_A), clouds(NUM_B))
def test_near_chamfer_is_within_its_bound_of_the_reference(a, b):
    reference = brute_chamfer(a, b)
    value = float(near_chamfer(a, b))
    float32 = 1e-6 * reference + 1e-7  # the value is summed in float32, the reference in float64
    assert reference - float32 <= value <= reference * (1 + 2 * NEAR_RTOL) + float32


def test_near_chamfer_gradient_is_the_nearest_neighbour_gradient():
    rng = np.random.default_rng(1)
    a, b = rng.uniform(-1, 1, (300, 3)), rng.uniform(-1, 1, (500, 3))
    sq_dist = ((a[:, None] - b[None]) ** 2).sum(-1)
    expected_a, expected_b = np.zeros_like(a), np.zeros_like(b)
    for src, dst, grad_src, grad_dst, dist in ((a, b, expected_a, expected_b, sq_dist),
                                                (b, a, expected_b, expected_a, sq_dist.T)):
        nearest = dist.argmin(1)
        step = (src - dst[nearest]) / len(src)  # 0.5 * 2 (x - y) / n for each one-way mean
        grad_src += step
        np.add.at(grad_dst, nearest, -step)
    grad_a, grad_b = jax.grad(chamfer.near_chamfer_distance, argnums=(0, 1))(
        a.astype(np.float32), b.astype(np.float32))
    np.testing.assert_allclose(grad_a, expected_a, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(grad_b, expected_b, rtol=1e-4, atol=1e-7)


def test_near_chamfer_handles_repeated_points_and_batches():
    rng = np.random.default_rng(2)
    b = rng.uniform(-1, 1, (4, 64, 3)).astype(np.float32)
    a = b[:, rng.integers(0, 64, 40)]  # draws with replacement: every point of a is in b, some twice
    assert np.allclose(jax.vmap(chamfer.near_chamfer_distance)(a, a), 0.0)
    batched = jax.jit(jax.vmap(chamfer.near_chamfer_distance))(a, b)
    expected = [brute_chamfer(x, y) for x, y in zip(a, b)]
    np.testing.assert_allclose(batched, expected, rtol=1e-4)


def test_near_chamfer_refuses_clouds_too_large_for_the_packed_index():
    with pytest.raises(ValueError, match="under 65536"):
        chamfer.near_chamfer_distance(np.zeros((1 << 16, 3), np.float32), np.zeros((4, 3), np.float32))


@pytest.mark.parametrize("count", [1, 5, 8, 13, 100, 513, 1000])
def test_near_index_picks_a_real_point_within_its_bound_at_any_cloud_size(count):
    rng = np.random.default_rng(count)
    a = rng.uniform(-1, 1, (200, 3)).astype(np.float32)
    b = rng.uniform(-1, 1, (count, 3)).astype(np.float32)
    index = np.asarray(jax.jit(chamfer._near_index)(a, b))
    sq_dist = ((a[:, None].astype(np.float64) - b[None]) ** 2).sum(-1)
    width = max(8, -(-count // chamfer.NEAR_SLICES))
    bits = max(1, (-(-count // width) * width - 1).bit_length())  # the padded index's width
    assert ((index >= 0) & (index < count)).all()  # never a padding copy
    picked, best = sq_dist[np.arange(len(a)), index], sq_dist.min(1)
    assert (picked <= best * (1 + 2.0 ** (bits - 23)) + 1e-7 * best + 1e-12).all()
