"""The SSD model as pure functions over a parameter pytree.

    params = {'alpha': (n, 6) object codes,
              'force': force encoder F (STN3d + PointNet + force MLP),
              'hyper': hyper-network Psi,
              'od':    main network OD}

Force encoder F: VIRDO's, from ``ssd_jax.layers`` (STN3d + PointNet over the
padded, masked contact points; the contact code joined with the reaction
force gives z), with the widths of the config.

Hyper-network Psi: [alpha, z] (18) -> 128 -> 128 -> theta, where theta holds
one FiLM scale gamma and shift beta per hidden unit of every hidden layer of
OD. "theta is joined with the output of a hidden layer" (the paper, Sec.
III-A) is done as feature-wise modulation, h <- (W h + b) * (1 + gamma) +
beta before each ReLU: concatenating theta to a hidden output and applying a
linear layer only adds a per-shape bias, the multiplicative term lets one
narrow OD serve every object and deformation. Psi's last layer starts small
so that OD starts unmodulated.

Main network OD(x; theta): 3 -> 128 (x3 hidden, FiLM + ReLU) -> 3, its last
layer initialised near zero so that the displacement is ~0 at init.
x + OD(x) is the closest surface point of x. With ``od_frequency_bands`` L > 0
OD reads the positional encoding [x, sin(2^k pi x), cos(2^k pi x)], k < L
(3 + 6 L values), instead of x alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ssd_jax import layers
from ssd_jax.ssd.config import SSDConfig

Params = dict
PARTS = ("alpha", "force", "hyper", "od")


def theta_size(config: SSDConfig) -> int:
    """Number of values Psi produces: a FiLM (gamma, beta) pair per hidden unit of OD."""
    return 2 * config.od_depth * config.od_width


def init(key: jax.Array, config: SSDConfig, num_objects: int) -> Params:
    """Initial parameters for ``num_objects`` object codes."""
    if num_objects < 1:
        raise ValueError(f"num_objects must be >= 1, got {num_objects}")
    keys = jax.random.split(key, 8)
    force = layers.force_encoder_init(keys[:5], config.force_widths)
    hyper_widths = [config.object_code_size + config.force_code_size, *config.hyper_widths]
    hyper = layers.mlp_init(keys[5], hyper_widths)
    hyper.append(layers.torch_linear(
        jax.random.fold_in(keys[5], 1), hyper_widths[-1], theta_size(config), config.film_init_scale
    ))
    od_keys = jax.random.split(keys[6], config.od_depth + 1)
    od_widths = [encoding_size(config.od_frequency_bands)] + [config.od_width] * config.od_depth
    od_hidden = [layers.he_normal(k, a, b) for k, a, b in zip(od_keys, od_widths[:-1], od_widths[1:])]
    od_output = layers.torch_linear(od_keys[-1], config.od_width, 3, config.od_output_init_scale)
    alpha = config.object_code_init_std * jax.random.normal(
        keys[7], (num_objects, config.object_code_size), jnp.float32
    )
    return {"alpha": alpha, "force": force, "hyper": hyper, "od": {"hidden": od_hidden, "output": od_output}}


def encoding_size(bands: int) -> int:
    """Values per point of ``positional_encoding`` with ``bands`` frequency bands."""
    return 3 + 6 * bands


def positional_encoding(points: jax.Array, bands: int) -> jax.Array:
    """(..., 3 + 6 bands): the points, then sin and cos of 2^k pi x for k < bands (all 3 axes)."""
    if bands == 0:
        return points
    angles = jnp.pi * points[..., None, :] * (2.0 ** jnp.arange(bands, dtype=points.dtype))[:, None]
    angles = angles.reshape(*points.shape[:-1], 3 * bands)
    return jnp.concatenate([points, jnp.sin(angles), jnp.cos(angles)], axis=-1)


def count_params(params: Params) -> dict[str, int]:
    """Parameter count per part ('alpha', 'force', 'hyper', 'od') and 'total'."""
    counts = {part: layers.count(params[part]) for part in PARTS}
    counts["total"] = sum(counts.values())
    return counts


def force_code(params: Params, contact: jax.Array, contact_mask: jax.Array, force: jax.Array) -> jax.Array:
    """Force code z of one contact set, or of a batch of them.

    Args:
      params: the SSD parameters.
      contact: (C, 3) or (B, C, 3) float32 contact points, padded.
      contact_mask: (C,) or (B, C) bool, True for real contact points (at least one per set).
      force: (3,) or (B, 3) float32 reaction force.

    Returns:
      (force_code_size,) or (B, force_code_size) float32.
    """
    return layers.force_encoder(params["force"], contact, contact_mask, force)[0]


def modulation(params: Params, object_id: jax.Array, z: jax.Array) -> jax.Array:
    """theta = Psi(alpha[object_id], z): (2 * od_depth, od_width) FiLM (gamma, beta) rows of one
    shape, or (B, 2 * od_depth, od_width) of B shapes for (B,) ids and (B, d) codes."""
    h = jnp.concatenate([params["alpha"][object_id], z], axis=-1)
    theta = layers.relu_mlp(params["hyper"], h)
    width = params["od"]["output"]["kernel"].shape[0]
    return theta.reshape(*theta.shape[:-1], -1, width)


def _encoded_rows(params: Params, points: jax.Array) -> jax.Array:
    """OD's input rows of (B, N, 3) points: (B * N, 3 + 6 L), the frequency bands L read from the
    width of OD's first kernel."""
    bands = (params["od"]["hidden"][0]["kernel"].shape[0] - 3) // 6
    return positional_encoding(points.reshape(-1, 3), bands)


def apply_od(params: Params, theta: jax.Array, points: jax.Array) -> jax.Array:
    """OD(points; theta): (N, 3) displacements of (N, 3) points under one shape's theta, or
    (B, N, 3) of (B, N, 3) points, scene b under theta[b] (B, 2 * od_depth, od_width).

    The batched form runs every layer as one (B * N, width) matrix product (OD's
    weights are shared; only gamma and beta differ per shape). This row-major
    form is the fastest forward pass (rendering, the state estimate's search);
    training differentiates ``apply_od_feature_major``, the same function.
    """
    if points.ndim == 2:
        return apply_od(params, theta[None], points[None])[0]
    b, n, _ = points.shape
    h = _encoded_rows(params, points)
    for depth, layer in enumerate(params["od"]["hidden"]):
        gamma, beta = theta[:, 2 * depth, None, :], theta[:, 2 * depth + 1, None, :]  # (B, 1, w)
        pre = layers.dense(layer, h).reshape(b, n, -1)
        h = jax.nn.relu(pre * (1.0 + gamma) + beta).reshape(b * n, -1)
    return layers.dense(params["od"]["output"], h).reshape(b, n, 3)


def apply_od_feature_major(params: Params, theta: jax.Array, points: jax.Array) -> jax.Array:
    """``apply_od`` of a batch, (B, N, 3) points and (B, 2 * od_depth, od_width) theta -> (B, N, 3),
    computed on feature-major (width, B * N) activations for its gradient.

    Every layer is ``layers.feature_major_dense``: its forward and both
    gradients run as full-speed CPU matrix products, where the row-major
    layers' kernel gradients contract the long point axis in the slow
    transposed form. The training step is faster this way and the forward
    alone slower than ``apply_od``'s, which rendering uses
    (docs/performance_history.md).
    """
    b, n, _ = points.shape
    h = layers.materialized_transpose(_encoded_rows(params, points))  # (E, B * N)
    for depth, layer in enumerate(params["od"]["hidden"]):
        gamma, beta = theta[:, 2 * depth].T[:, :, None], theta[:, 2 * depth + 1].T[:, :, None]  # (w, B, 1)
        pre = layers.feature_major_dense(layer, h).reshape(-1, b, n)
        h = jax.nn.relu(pre * (1.0 + gamma) + beta).reshape(-1, b * n)
    return layers.feature_major_dense(params["od"]["output"], h).T.reshape(b, n, 3)


def displace(params: Params, object_id: jax.Array, z: jax.Array, points: jax.Array) -> jax.Array:
    """Displacement of every point towards the surface of (object, force code).

    Args:
      params: the SSD parameters.
      object_id: int scalar, row of ``params['alpha']`` (or (B,) ids).
      z: (force_code_size,) force code from ``force_code`` (or (B, force_code_size)).
      points: (N, 3) float32 (or (B, N, 3)).

    Returns:
      (N, 3) (or (B, N, 3)) float32 displacements d; points + d lie on the surface.
    """
    return apply_od(params, modulation(params, object_id, z), points)
