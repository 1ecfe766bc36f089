"""Chamfer distance between point clouds, the metric of every table.

Definitions (the paper, Eq. CDdef, and DESIGN.md "Metric"):

    one_way(A, B)          = mean_{a in A} min_{b in B} ||a - b||^2
    chamfer_distance(A, B) = (one_way(A, B) + one_way(B, A)) / 2

Both are jit-able, vmap-able over a leading batch axis and differentiable in
both clouds. They are memory-bounded: nearest neighbours are searched in
chunks of ``chunk_size`` rows of A, so a (20k, 3) x (20k, 3) pair never holds
more than ``chunk_size x len(B)`` distances at once (the exact search,
``_first_nearest``, folds B's columns by integer minima and gives ``argmin``'s
index, the first among equal minima). The nearest-neighbour
index is found without gradient and the squared distance to that neighbour is
then recomputed exactly, which gives the gradient of the min almost
everywhere without storing any distance matrix for the backward pass.

Padded clouds carry boolean masks (True = a real point). A masked-out point of
A does not enter the mean, a masked-out point of B is never a nearest
neighbour. Every cloud must have at least one real point.

``near_chamfer_distance(a, b)`` is the training loss's fast form for clouds of
up to a few thousand points: the whole distance grid in one fused pass over
column slices, each point's neighbour found by one float-ordered integer
minimum (the neighbour's index packed into the distances' lowest mantissa
bits, since XLA:CPU runs ``argmin`` about ten times slower than ``min``), and
the squared distance to that neighbour recomputed exactly. The neighbour it
picks may be any point within a relative 2^(bits - 23) of the nearest
distance (bits = the width of the largest index once b is padded to whole
slices of ``_near_index``; 9 for 512 points: 6e-5), so its value is at most
that much above the exact one, and its gradient is the nearest-neighbour
gradient of the point it picked.

``chamfer_distance_kdtree(a, b)`` is the same distance for evaluation, on the
host: exact nearest neighbours from a k-d tree (SciPy) in float64, no
gradient, about a hundred times faster than the dense search for the
metric's 10k x 25k clouds on a CPU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

DEFAULT_CHUNK_SIZE = 1024
NEAR_SLICES = 64  # column slices ``_near_index`` folds at most
EXACT_SLICES = 16  # column slices ``_first_nearest`` folds at most


def _pairwise_sq_dist(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared distances, (n, 3) x (m, 3) -> (n, m), as sums of squared coordinate differences.

    Not ``|a|^2 + |b|^2 - 2 a.b``: that form loses the small distances of near
    neighbours to cancellation (an absolute error of ~1e-7 |a|^2, about 1e-3 of
    a squared distance of 1e-4 in the unit box, enough to pick a farther
    neighbour), and its matrix product is held in memory, where XLA fuses these
    differences, the minimum and its index into one pass.
    """
    return sum((a[:, None, k] - b[None, :, k]) ** 2 for k in range(a.shape[1]))


def nearest_index(
    a: jax.Array,
    b: jax.Array,
    b_mask: jax.Array | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> jax.Array:
    """Index into ``b`` of the nearest real point of ``b`` for every point of ``a``.

    Args:
      a: (n, 3) float query points.
      b: (m, 3) float candidate points.
      b_mask: optional (m,) bool, True where ``b`` holds a real point.
      chunk_size: rows of ``a`` searched at once; bounds memory at
        ``chunk_size * m`` distances.

    Returns:
      (n,) int32 indices. No gradient flows through them.
    """
    a = jax.lax.stop_gradient(a)
    b = jax.lax.stop_gradient(b)
    n = a.shape[0]
    chunk = max(1, min(chunk_size, n))
    num_chunks = -(-n // chunk)
    padded = jnp.zeros((num_chunks * chunk, a.shape[1]), a.dtype).at[:n].set(a)
    penalty = jnp.zeros(b.shape[0], a.dtype) if b_mask is None else jnp.where(b_mask, 0.0, jnp.inf).astype(a.dtype)
    indices = jax.lax.map(lambda a_chunk: _first_nearest(a_chunk, b, penalty),
                          padded.reshape(num_chunks, chunk, a.shape[1]))
    return indices.reshape(-1)[:n]


def _first_nearest(a: jax.Array, b: jax.Array, penalty: jax.Array) -> jax.Array:
    """(n,) int32 ``argmin`` over ``b`` of ``||a_i - b_j||^2 + penalty_j`` for every point of ``a``:
    the first index among equal minima, exactly as ``jnp.argmin``, in two passes of integer minima.

    Squared distances are non-negative floats, whose bit patterns order like the floats. With
    ``bits`` the width of the largest column index, pass 1 takes the minimum of (the pattern with
    its lowest ``bits`` bits replaced by the index) over the columns: the row's minimum lies in
    that key's bucket (the patterns that agree with it above those bits). Pass 2 takes, over the
    columns in that bucket only, the minimum of (those low bits, then the index): the smallest
    distance and, among equal ones, the first index. Each pass folds ``b``'s columns in at most
    ``EXACT_SLICES`` slices by elementwise minima, which XLA:CPU fuses into one pass over the
    distances (as ``_near_index``), faster than ``argmin`` over the grid (docs/performance_history.md).
    ``b`` is padded to whole slices with
    columns of infinite penalty, which never win. Needs 2 ``bits`` <= 31 (``b`` under 32,768
    points); larger clouds take ``jnp.argmin``.
    """
    m = b.shape[0]
    width = max(8, -(-m // EXACT_SLICES))
    extra = -m % width
    bits = max(1, (m + extra - 1).bit_length())
    if 2 * bits > 31:
        return jnp.argmin(_pairwise_sq_dist(a, b) + penalty[None, :], axis=1).astype(jnp.int32)
    if extra:
        b = jnp.concatenate([b, jnp.broadcast_to(b[:1], (extra, b.shape[1]))])
        penalty = jnp.concatenate([penalty, jnp.full((extra,), jnp.inf, penalty.dtype)])
    low = (1 << bits) - 1

    def folded(key_of_slice) -> jax.Array:
        best = None
        for start in range(0, m + extra, width):
            dist = _pairwise_sq_dist(a, b[start : start + width]) + penalty[None, start : start + width]
            pattern = jax.lax.bitcast_convert_type(dist, jnp.int32)
            key = key_of_slice(pattern, jnp.arange(start, start + width, dtype=jnp.int32)[None, :])
            best = key if best is None else jnp.minimum(best, key)
        return jnp.min(best, axis=1)

    bucket = (folded(lambda pattern, column: (pattern & ~low) | column) & ~low)[:, None]

    def within_bucket(pattern: jax.Array, column: jax.Array) -> jax.Array:
        """(low bits, then the column) where the pattern is in the row's bucket, else the largest key."""
        return jnp.where((pattern & ~low) == bucket, ((pattern & low) << bits) | column,
                         jnp.iinfo(jnp.int32).max)

    return folded(within_bucket) & low


def one_way(
    a: jax.Array,
    b: jax.Array,
    a_mask: jax.Array | None = None,
    b_mask: jax.Array | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> jax.Array:
    """Mean over real points of ``a`` of the squared distance to the nearest real point of ``b``.

    Args:
      a: (n, 3) float.
      b: (m, 3) float.
      a_mask: optional (n,) bool, True where ``a`` holds a real point.
      b_mask: optional (m,) bool, True where ``b`` holds a real point.
      chunk_size: rows of ``a`` searched at once.

    Returns:
      scalar, differentiable in ``a`` and ``b``.
    """
    index = nearest_index(a, b, b_mask, chunk_size)
    sq_dist = jnp.sum((a - b[index]) ** 2, axis=-1)
    if a_mask is None:
        return jnp.mean(sq_dist)
    weights = a_mask.astype(sq_dist.dtype)
    return jnp.sum(sq_dist * weights) / jnp.sum(weights)


def chamfer_distance(
    a: jax.Array,
    b: jax.Array,
    a_mask: jax.Array | None = None,
    b_mask: jax.Array | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> jax.Array:
    """Two-way Chamfer distance ``(one_way(a, b) + one_way(b, a)) / 2``.

    Args:
      a: (n, 3) float.
      b: (m, 3) float.
      a_mask: optional (n,) bool for padded ``a``.
      b_mask: optional (m,) bool for padded ``b``.
      chunk_size: rows searched at once in each direction.

    Returns:
      scalar, differentiable in ``a`` and ``b``; vmap over a leading axis for
      batches.
    """
    forward = one_way(a, b, a_mask, b_mask, chunk_size)
    backward = one_way(b, a, b_mask, a_mask, chunk_size)
    return 0.5 * (forward + backward)


def _near_index(a: jax.Array, b: jax.Array) -> jax.Array:
    """(n,) int32 index into ``b`` of a point within 2^(bits - 23) (relative) of each point of ``a``'s nearest.

    Squared distances are non-negative floats, so their bit patterns order like
    the floats; the index replaces the lowest ``bits`` mantissa bits and one
    integer minimum gives a near-nearest point and its index together.

    ``b``'s columns are taken in at most ``NEAR_SLICES`` slices of at least 8
    points, folded by elementwise minima into one (n, width) array and reduced
    at the end: XLA:CPU fuses that chain into one pass that never holds the
    (n, m) grid, where a single minimum over the grid writes it to memory
    first (docs/performance_history.md has the timings).
    ``b`` is padded to whole slices with copies of its first point, whose
    larger indices lose every tie to it.
    """
    a = jax.lax.stop_gradient(a)
    b = jax.lax.stop_gradient(b)
    m = b.shape[0]
    width = max(8, -(-m // NEAR_SLICES))
    padded = b if m % width == 0 else jnp.concatenate([b, jnp.broadcast_to(b[:1], (-m % width, b.shape[1]))])
    bits = max(1, (padded.shape[0] - 1).bit_length())
    low = (1 << bits) - 1
    best = None
    for start in range(0, padded.shape[0], width):
        dist = _pairwise_sq_dist(a, padded[start : start + width])
        key = jax.lax.bitcast_convert_type(dist, jnp.int32) & ~low
        key = key | jnp.arange(start, start + width, dtype=jnp.int32)[None, :]
        best = key if best is None else jnp.minimum(best, key)
    return jnp.min(best, axis=1) & low


def near_chamfer_distance(a: jax.Array, b: jax.Array) -> jax.Array:
    """``chamfer_distance(a, b)`` of small unmasked clouds, up to a relative 2^(bits - 23) (module docstring).

    Args:
      a: (n, 3) float32, n up to a few thousand (the (n, m) grid is held at once).
      b: (m, 3) float32, m < 2^16.

    Returns:
      scalar, differentiable in ``a`` and ``b``; vmap over a leading axis for batches.
    """
    if max(a.shape[0], b.shape[0]) >= 1 << 16:
        raise ValueError(f"near_chamfer_distance is for clouds under 65536 points, got {a.shape[0]} and {b.shape[0]}")
    forward = jnp.mean(jnp.sum((a - b[_near_index(a, b)]) ** 2, axis=-1))
    backward = jnp.mean(jnp.sum((b - a[_near_index(b, a)]) ** 2, axis=-1))
    return 0.5 * (forward + backward)


def nearest_distances_kdtree(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest-neighbour distances both ways, by k-d tree in float64.

    Returns (forward (n,): from each point of a to b, backward (m,): from each
    point of b to a), unsquared; and raises ValueError unless both clouds are
    non-empty (n, 3) arrays.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != 3 or b.shape[1] != 3 or not len(a) or not len(b):
        raise ValueError(f"nearest-neighbour search needs two non-empty (n, 3) clouds, got {a.shape} and {b.shape}")
    forward, _ = cKDTree(b).query(a)
    backward, _ = cKDTree(a).query(b)
    return forward, backward


def chamfer_from_distances(forward: np.ndarray, backward: np.ndarray) -> float:
    """The Chamfer distance from ``nearest_distances_kdtree``'s two arrays."""
    return 0.5 * (float(np.mean(forward**2)) + float(np.mean(backward**2)))


def chamfer_distance_kdtree(a: np.ndarray, b: np.ndarray) -> float:
    """``chamfer_distance(a, b)`` for (n, 3) and (m, 3) host arrays, by k-d tree search in float64."""
    return chamfer_from_distances(*nearest_distances_kdtree(a, b))


def one_way_kdtree(a: np.ndarray, b: np.ndarray) -> float:
    """``one_way(a, b)`` for (n, 3) and (m, 3) host arrays: the mean over a of the squared distance to
    the nearest point of b, by k-d tree in float64."""
    distances, _ = cKDTree(np.asarray(b, np.float64)).query(np.asarray(a, np.float64))
    return float(np.mean(distances**2))
