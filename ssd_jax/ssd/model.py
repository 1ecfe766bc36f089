"""The SSD model as pure functions over a parameter pytree.

    params = {'alpha': (n, 6) object codes,
              'force': force encoder F (STN3d + PointNet + force MLP),
              'hyper': hyper-network Psi,
              'od':    main network OD}

Force encoder F (VIRDO's): contact points (C, 3) -> STN3d (per-point
3->64->128->1024, masked max-pool, 1024->512->256->9, + identity) gives a 3x3
transform; transformed points -> per-point 3->64->128->64, masked mean-pool
-> 64->4 contact code (ReLU); [contact code, force] (7) -> z (12).
Contact sets are padded to a common size with a boolean mask; padded points
never enter a pool, so padding does not change the code.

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
x + OD(x) is the closest surface point of x.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ssd_jax.ssd.config import SSDConfig

Params = dict


def _dense_init(key: jax.Array, fan_in: int, fan_out: int, scale: float = 1.0) -> dict:
    """Uniform(+-scale/sqrt(fan_in)) kernel (fan_in, fan_out) and bias (fan_out,), as torch's Linear."""
    kernel_key, bias_key = jax.random.split(key)
    bound = scale / np.sqrt(fan_in)
    return {
        "kernel": jax.random.uniform(kernel_key, (fan_in, fan_out), jnp.float32, -bound, bound),
        "bias": jax.random.uniform(bias_key, (fan_out,), jnp.float32, -bound, bound),
    }


def _he_init(key: jax.Array, fan_in: int, fan_out: int) -> dict:
    """He-normal kernel and zero bias, for ReLU layers of OD."""
    std = np.sqrt(2.0 / fan_in)
    return {
        "kernel": std * jax.random.normal(key, (fan_in, fan_out), jnp.float32),
        "bias": jnp.zeros((fan_out,), jnp.float32),
    }


def _dense(layer: dict, x: jax.Array) -> jax.Array:
    return x @ layer["kernel"] + layer["bias"]


def _mlp_init(key: jax.Array, widths: list[int]) -> list[dict]:
    keys = jax.random.split(key, len(widths) - 1)
    return [_dense_init(k, a, b) for k, a, b in zip(keys, widths[:-1], widths[1:])]


def theta_size(config: SSDConfig) -> int:
    """Number of values Psi produces: a FiLM (gamma, beta) pair per hidden unit of OD."""
    return 2 * config.od_depth * config.od_width


def init(key: jax.Array, config: SSDConfig, num_objects: int) -> Params:
    """Initial parameters for ``num_objects`` object codes."""
    if num_objects < 1:
        raise ValueError(f"num_objects must be >= 1, got {num_objects}")
    keys = jax.random.split(key, 8)
    stn_points = [3, *config.stn_point_widths]
    stn_head = [config.stn_point_widths[-1], *config.stn_head_widths, 9]
    pointnet = [3, *config.pointnet_widths]
    force = {
        "stn_points": _mlp_init(keys[0], stn_points),
        "stn_head": _mlp_init(keys[1], stn_head),
        "pointnet": _mlp_init(keys[2], pointnet),
        "contact_code": _dense_init(keys[3], config.pointnet_widths[-1], config.contact_code_dim),
        "force_code": _dense_init(keys[4], config.contact_code_dim + 3, config.force_code_dim),
    }
    hyper_widths = [config.object_code_dim + config.force_code_dim, *config.hyper_widths]
    hyper = _mlp_init(keys[5], hyper_widths)
    hyper.append(_dense_init(
        jax.random.fold_in(keys[5], 1), hyper_widths[-1], theta_size(config), config.film_init_scale
    ))
    od_keys = jax.random.split(keys[6], config.od_depth + 1)
    od_widths = [3] + [config.od_width] * config.od_depth
    od_hidden = [_he_init(k, a, b) for k, a, b in zip(od_keys, od_widths[:-1], od_widths[1:])]
    od_output = _dense_init(od_keys[-1], config.od_width, 3, config.od_output_init_scale)
    alpha = config.object_code_init_std * jax.random.normal(
        keys[7], (num_objects, config.object_code_dim), jnp.float32
    )
    return {"alpha": alpha, "force": force, "hyper": hyper, "od": {"hidden": od_hidden, "output": od_output}}


def count_params(params: Params) -> dict[str, int]:
    """Parameter count per part ('alpha', 'force', 'hyper', 'od') and 'total'."""
    counts = {
        part: int(sum(np.size(leaf) for leaf in jax.tree_util.tree_leaves(params[part])))
        for part in ("alpha", "force", "hyper", "od")
    }
    counts["total"] = sum(counts.values())
    return counts


def _masked_max(features: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.max(jnp.where(mask[:, None], features, -jnp.inf), axis=0)


def _masked_mean(features: jax.Array, mask: jax.Array) -> jax.Array:
    weights = mask.astype(features.dtype)
    return jnp.sum(features * weights[:, None], axis=0) / jnp.maximum(jnp.sum(weights), 1.0)


def force_code(params: Params, contact: jax.Array, contact_mask: jax.Array, force: jax.Array) -> jax.Array:
    """Force code z of one contact.

    Args:
      params: the SSD parameters.
      contact: (C, 3) float32 contact points, padded.
      contact_mask: (C,) bool, True for real contact points (at least one).
      force: (3,) float32 reaction force.

    Returns:
      (force_code_dim,) float32.
    """
    f = params["force"]
    h = contact
    for layer in f["stn_points"]:
        h = jax.nn.relu(_dense(layer, h))
    h = _masked_max(h, contact_mask)
    for layer in f["stn_head"][:-1]:
        h = jax.nn.relu(_dense(layer, h))
    transform = _dense(f["stn_head"][-1], h).reshape(3, 3) + jnp.eye(3, dtype=h.dtype)
    h = contact @ transform
    for layer in f["pointnet"][:-1]:
        h = jax.nn.relu(_dense(layer, h))
    h = _masked_mean(_dense(f["pointnet"][-1], h), contact_mask)
    code = jax.nn.relu(_dense(f["contact_code"], h))
    return _dense(f["force_code"], jnp.concatenate([code, force]))


def modulation(params: Params, object_id: jax.Array, z: jax.Array) -> jax.Array:
    """theta = Psi(alpha[object_id], z): (2 * od_depth, od_width) FiLM (gamma, beta) rows."""
    h = jnp.concatenate([params["alpha"][object_id], z])
    hyper = params["hyper"]
    for layer in hyper[:-1]:
        h = jax.nn.relu(_dense(layer, h))
    theta = _dense(hyper[-1], h)
    width = params["od"]["output"]["kernel"].shape[0]
    return theta.reshape(-1, width)


def apply_od(params: Params, theta: jax.Array, points: jax.Array) -> jax.Array:
    """OD(points; theta): (N, 3) displacements of (N, 3) points under one shape's modulation."""
    h = points
    for depth, layer in enumerate(params["od"]["hidden"]):
        gamma, beta = theta[2 * depth], theta[2 * depth + 1]
        h = jax.nn.relu(_dense(layer, h) * (1.0 + gamma) + beta)
    return _dense(params["od"]["output"], h)


def displace(params: Params, object_id: jax.Array, z: jax.Array, points: jax.Array) -> jax.Array:
    """Displacement of every point towards the surface of (object, force code).

    Args:
      params: the SSD parameters.
      object_id: int scalar, row of ``params['alpha']``.
      z: (force_code_dim,) force code from ``force_code``.
      points: (N, 3) float32.

    Returns:
      (N, 3) float32 displacements d; points + d lie on the surface.
    """
    return apply_od(params, modulation(params, object_id, z), points)
