"""Layers every method builds from, as pure functions over parameter pytrees.

A dense layer is ``{'kernel': (fan_in, fan_out), 'bias': (fan_out,)}``; an MLP
is a list of them. Initialisers take a PRNG key:

    torch_linear(key, fan_in, fan_out, scale=1)   U(+-scale/sqrt(fan_in)), PyTorch's Linear
    he_normal(key, fan_in, fan_out, scale=1)      N(0, 2/fan_in) * scale^2 kernel, zero bias

``dense`` applies a layer to row-major (..., fan_in) points;
``feature_major_dense`` to feature-major (fan_in, N) columns, with a backward
whose every product runs at full speed on the CPU (training's form of a wide
per-point network).

The force encoder F of VIRDO, which SSD reuses (DESIGN.md, "The method"):
contact points (C, 3) -> STN3d (per-point ``stn_points`` widths, masked max
pool, ``stn_head`` widths -> 9, plus the identity) gives a 3x3 transform; the
transformed points go through the per-point ``pointnet`` widths (ReLU but
after the last), a masked mean pool and Linear(-> contact code) + ReLU; then
Linear([contact code, reaction force] -> force code). Contact sets are padded
to a common size with a boolean mask; padded points never enter a pool, so
padding does not change the code. The encoder takes one contact set or a
batch of them. The STN's last per-point layer and its max pool are one
function with the pool's own backward (``max_pooled_relu_dense``), the widest
layer's weight gradient taken at the pooled points only.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp


def torch_linear(key: jax.Array, fan_in: int, fan_out: int, scale: float = 1.0) -> dict:
    """Kernel and bias U(+-scale/sqrt(fan_in)), PyTorch's default Linear/Conv1d init."""
    kernel_key, bias_key = jax.random.split(key)
    bound = scale / math.sqrt(fan_in)
    return {
        "kernel": jax.random.uniform(kernel_key, (fan_in, fan_out), jnp.float32, -bound, bound),
        "bias": jax.random.uniform(bias_key, (fan_out,), jnp.float32, -bound, bound),
    }


def he_normal(key: jax.Array, fan_in: int, fan_out: int, scale: float = 1.0) -> dict:
    """Kaiming-normal kernel for ReLU on fan-in, N(0, 2/fan_in) times ``scale``, and zero bias."""
    std = scale * math.sqrt(2.0 / fan_in)
    return {
        "kernel": std * jax.random.normal(key, (fan_in, fan_out), jnp.float32),
        "bias": jnp.zeros((fan_out,), jnp.float32),
    }


def dense(layer: dict, x: jax.Array) -> jax.Array:
    """x @ kernel + bias: (..., fan_in) -> (..., fan_out)."""
    return x @ layer["kernel"] + layer["bias"]


def materialized_transpose(matrix: jax.Array) -> jax.Array:
    """matrix.T (2-d) as a new row-major array, not a transposed view of the same buffer.

    XLA folds a plain transpose into its consumer (a dot's dimension numbers, a
    fusion's strided reads); a matrix product on the CPU then runs in its slow
    transposed-operand form, or an elementwise fusion reads a small matrix
    column-wise once per row of a large one. A gather of the elements in
    transposed order is not folded, and costs one pass over ``matrix``.
    """
    rows, cols = matrix.shape
    order = (jnp.arange(cols)[:, None] + cols * jnp.arange(rows)[None, :]).reshape(-1)
    return jnp.take(matrix.reshape(-1), order).reshape(cols, rows)


@jax.custom_vjp
def feature_major_matmul(kernel: jax.Array, features: jax.Array) -> jax.Array:
    """kernel.T @ features: a dense layer on feature-major points, (K, F) kernel, (K, N) -> (F, N).

    Every product of the forward and backward passes has its operands in the
    orientation the CPU runs at full speed: the forward multiplies a
    materialized kernel.T; the kernel's gradient contracts the two arrays'
    point axes, their minor ones (``features @ g.T``); the features' gradient
    is ``kernel @ g``. The same layer on point-major (N, K) rows takes its
    kernel gradient as ``x.T @ g``, over the major axis of both, which runs
    well below GEMM speed on the CPU.
    """
    return materialized_transpose(kernel) @ features


def _feature_major_forward(kernel, features):
    return feature_major_matmul(kernel, features), (kernel, features)


def _feature_major_backward(residuals, cotangent):
    kernel, features = residuals
    return jnp.einsum("kn,fn->kf", features, cotangent), kernel @ cotangent


feature_major_matmul.defvjp(_feature_major_forward, _feature_major_backward)


def feature_major_dense(layer: dict, features: jax.Array) -> jax.Array:
    """``dense`` on feature-major points: (fan_in, N) -> (fan_out, N), kernel.T @ x + bias."""
    return feature_major_matmul(layer["kernel"], features) + layer["bias"][:, None]


def mlp_init(key: jax.Array, widths: Sequence[int]) -> list[dict]:
    """PyTorch-default dense layers widths[0] -> widths[1] -> ... -> widths[-1]."""
    keys = jax.random.split(key, len(widths) - 1)
    return [torch_linear(k, a, b) for k, a, b in zip(keys, widths[:-1], widths[1:])]


def relu_mlp(layers: Sequence[dict], x: jax.Array, final_relu: bool = False) -> jax.Array:
    """Dense layers with ReLU between them (and after the last when ``final_relu``)."""
    for depth, layer in enumerate(layers):
        x = dense(layer, x)
        if final_relu or depth < len(layers) - 1:
            x = jax.nn.relu(x)
    return x


def count(tree) -> int:
    """Number of scalars in a pytree of arrays or ShapeDtypeStructs."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree)))


@dataclasses.dataclass(frozen=True)
class ForceEncoderWidths:
    """Layer widths of the force encoder; the defaults are VIRDO's."""

    stn_points: tuple[int, ...] = (64, 128, 1024)  # STN3d per-point layers (max-pooled)
    stn_head: tuple[int, ...] = (512, 256)  # STN3d layers from the pooled feature to the 3x3
    pointnet: tuple[int, ...] = (64, 128, 64)  # PointNet per-point layers (mean-pooled)
    contact_code: int = 4  # contact code, joined with the 3-d force
    force_code: int = 12  # force code z


def force_encoder_init(keys: Sequence[jax.Array], widths: ForceEncoderWidths) -> dict:
    """Force encoder parameters from five keys (STN points, STN head, PointNet, two heads).

    Returns ``{'stn_points': [...], 'stn_head': [...], 'pointnet': [...],
    'contact_code': layer, 'force_code': layer}``, PyTorch's default init.
    """
    if len(keys) != 5:
        raise ValueError(f"force_encoder_init needs 5 keys, got {len(keys)}")
    return {
        "stn_points": mlp_init(keys[0], [3, *widths.stn_points]),
        "stn_head": mlp_init(keys[1], [widths.stn_points[-1], *widths.stn_head, 9]),
        "pointnet": mlp_init(keys[2], [3, *widths.pointnet]),
        "contact_code": torch_linear(keys[3], widths.pointnet[-1], widths.contact_code),
        "force_code": torch_linear(keys[4], widths.contact_code + 3, widths.force_code),
    }


@jax.custom_vjp
def max_pooled_relu_dense(layer: dict, x: jax.Array, mask: jax.Array) -> jax.Array:
    """The masked max pool of a per-point dense layer and ReLU: (B, C, K) point features, (B, C)
    bool mask (at least one True per set) -> (B, F), max over the real points c of
    relu(x[b, c] @ kernel + bias).

    Its gradient is the max pool's: each pooled value's cotangent reaches only the point that
    holds the maximum (the first, where several hold it) and only where the maximum is positive.
    Taken as such (a gather of those B x F points for the weights, a scatter back to them for
    ``x``) it costs 2 B F K multiply-adds, where the dense layer's own backward costs 2 B C K F:
    for the STN's 128 -> 1024 layer on 16 x 128 contact points, 4M against 537M. (Autodiff of
    ``jnp.max`` splits a cotangent among tied maxima instead; ties of positive values of a dense
    layer's outputs do not occur in practice.)
    """
    return jnp.max(_masked_features(layer, x, mask), axis=1)


def _masked_features(layer: dict, x: jax.Array, mask: jax.Array) -> jax.Array:
    """(B, C, F) relu(x @ kernel + bias), -inf at the padded points."""
    b, c, k = x.shape
    h = jax.nn.relu(dense(layer, x.reshape(b * c, k))).reshape(b, c, -1)
    return jnp.where(mask[:, :, None], h, -jnp.inf)


def _max_pooled_vjp_forward(layer, x, mask):
    """The pooled values, and for the backward the index (B, F) of the first real point holding
    each maximum."""
    h = _masked_features(layer, x, mask)
    pooled = jnp.max(h, axis=1)
    points = jnp.arange(x.shape[1], dtype=jnp.int32)[None, :, None]
    first = jnp.min(jnp.where(h == pooled[:, None, :], points, x.shape[1]), axis=1)
    return pooled, (layer["kernel"], x, pooled, first)


def _max_pooled_vjp_backward(residuals, cotangent):
    kernel, x, pooled, first = residuals
    delta = jnp.where(pooled > 0, cotangent, 0.0)  # (B, F): the ReLU passes positive maxima only
    chosen = jnp.take_along_axis(x, first[:, :, None], axis=1)  # (B, F, K): each maximum's point
    layer_grad = {"kernel": jnp.einsum("bfk,bf->kf", chosen, delta), "bias": jnp.sum(delta, axis=0)}
    sets = jnp.broadcast_to(jnp.arange(x.shape[0])[:, None], first.shape)
    rows = materialized_transpose(kernel)  # (F, K): each feature's weights, contiguous
    x_grad = jnp.zeros_like(x).at[sets, first].add(delta[:, :, None] * rows[None])
    return layer_grad, x_grad, None


max_pooled_relu_dense.defvjp(_max_pooled_vjp_forward, _max_pooled_vjp_backward)


def _per_point(layer_fn, x: jax.Array) -> jax.Array:
    """A row-wise function on (B, C, d) points as one (B * C, d) matrix (one GEMM per layer)."""
    b, c = x.shape[:2]
    y = layer_fn(x.reshape(b * c, x.shape[2]))
    return y.reshape(b, c, y.shape[-1])


def force_encoder(
    params: dict, contact: jax.Array, contact_mask: jax.Array, force: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(force code, contact code) of one contact set, or of a batch of them.

    The per-point layers of all contact sets run as one matrix of rows (their
    weights are shared), which keeps the backward pass's weight gradients plain
    matrix products; under ``jax.vmap`` they would be batched products that
    XLA:CPU runs far slower.

    Args:
      params: ``force_encoder_init``'s pytree.
      contact: (C, 3) or (B, C, 3) float32 contact points, padded.
      contact_mask: (C,) or (B, C) bool, True for real contact points (at least one per set).
      force: (3,) or (B, 3) reaction force.

    Returns:
      ((force_code,), (contact_code,)) float32, with the leading B when batched.
    """
    if contact.ndim == 2:
        code, contact_code = force_encoder(params, contact[None], contact_mask[None], force[None])
        return code[0], contact_code[0]
    mask = contact_mask[:, :, None]
    *inner, last = params["stn_points"]
    h = _per_point(lambda x: relu_mlp(inner, x, final_relu=True), contact) if inner else contact
    h = max_pooled_relu_dense(last, h, contact_mask)
    transform = relu_mlp(params["stn_head"], h).reshape(-1, 3, 3) + jnp.eye(3, dtype=h.dtype)
    # (B, C, 3) x (B, 3, 3) as three-term sums: a tiny batched matmul costs more than it computes.
    moved = jnp.sum(contact[:, :, :, None] * transform[:, None, :, :], axis=2)
    h = _per_point(lambda x: relu_mlp(params["pointnet"], x), moved)
    weights = mask.astype(h.dtype)
    pooled = jnp.sum(h * weights, axis=1) / jnp.maximum(jnp.sum(weights, axis=1), 1.0)
    contact_code = jax.nn.relu(dense(params["contact_code"], pooled))
    joined = jnp.concatenate([contact_code, force.astype(contact_code.dtype)], axis=1)
    return dense(params["force_code"], joined), contact_code
