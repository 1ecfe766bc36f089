"""Packing scenes for jitted steps: padding to common sizes, masks, and per-step point draws.

Scenes differ in their numbers of query, surface and contact points. A jitted
step needs one shape, so arrays are stacked with zero padding and a count or a
boolean mask says which rows are real; the point draws below only ever pick
real rows (or, without replacement and with too few real rows, padded rows
whose mask stays False).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np


def pad_rows(arrays: Sequence[np.ndarray], length: int | None = None) -> np.ndarray:
    """Stacks (n_k, ...) arrays into (K, length, ...) float32, zero-padded (length: the largest n_k)."""
    if not arrays:
        raise ValueError("pad_rows: no arrays to stack")
    length = max(len(a) for a in arrays) if length is None else length
    trailing = np.shape(arrays[0])[1:]
    out = np.zeros((len(arrays), length, *trailing), np.float32)
    for k, array in enumerate(arrays):
        if len(array) > length:
            raise ValueError(f"pad_rows: array {k} has {len(array)} rows, more than {length}")
        out[k, : len(array)] = array
    return out


def row_mask(counts: Sequence[int], length: int) -> np.ndarray:
    """(K, length) bool, True for the first counts[k] rows of row k."""
    return np.arange(length)[None, :] < np.asarray(counts)[:, None]


def pad_contacts(contacts: Sequence[np.ndarray], size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pads contact sets into (K, C, 3) float32 and a (K, C) bool mask.

    ``size`` defaults to the largest set rounded up to a power of two (so few
    distinct shapes are ever compiled). Every set needs at least one point.
    """
    for position, contact in enumerate(contacts):
        if len(contact) == 0:
            raise ValueError(f"contact set {position} is empty; a shape needs contact points")
    largest = max(len(c) for c in contacts)
    size = size if size is not None else 1 << max(0, int(np.ceil(np.log2(largest))))
    if size < largest:
        raise ValueError(f"pad size {size} is smaller than the largest contact set ({largest})")
    return pad_rows(contacts, size), row_mask([len(c) for c in contacts], size)


def draw_with_replacement(key: jax.Array, count: jax.Array, num: int) -> jax.Array:
    """(num,) int32 indices drawn uniformly, with replacement, from range(count) (traced count)."""
    index = jnp.floor(jax.random.uniform(key, (num,)) * count).astype(jnp.int32)
    return jnp.minimum(index, count - 1)


def draw_without_replacement(key: jax.Array, mask: jax.Array, num: int | None) -> jax.Array:
    """Indices of ``num`` rows drawn uniformly without replacement among the real rows of ``mask``.

    ``num=None`` (or at least the row count) gives every row. With fewer real
    rows than ``num`` some padded rows are drawn too; their mask stays False.
    """
    if num is None or num >= mask.shape[0]:
        return jnp.arange(mask.shape[0])
    scores = jnp.where(mask, jax.random.uniform(key, mask.shape), -1.0)
    return jax.lax.top_k(scores, num)[1]
