"""The SSD objective (the paper, Sec. III-E), on one batch of scenes.

    L = lambda_shape (L_vec + L_CD) + lambda_reg (L_alpha + L_w)

  L_vec   mean over query points x (on- and off-surface) of
          ||x + OD(x) - p*||^2, p* the closest surface point (``closest``)
  L_CD    two-way Chamfer (``ssd_jax.chamfer.chamfer_distance``) between the
          displaced template vertices (what gets rendered) and the GT surface
  L_alpha mean(alpha^2) over every object code
  L_w     mean(w^2) over OD's weights: its kernels and its conditioned
          parameters theta (the FiLM scales and shifts Psi produces)

Scene terms are averaged over the batch. Each step draws a fixed number of
query points, template vertices and surface points per scene (uniformly, with
replacement, from the scene's real points), so shapes never change.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ssd_jax.chamfer import chamfer_distance
from ssd_jax.data.packing import draw_with_replacement
from ssd_jax.ssd import model
from ssd_jax.ssd.config import SSDConfig


def scene_terms(params, config: SSDConfig, scene: dict, template: jax.Array, key: jax.Array) -> dict:
    """L_vec, L_CD and sum(theta^2) of one scene.

    Args:
      params: SSD parameters.
      config: the SSD config (point counts).
      scene: one scene's padded arrays: ``object_id`` (), ``points``/``closest``
        (M, 3), ``num_points`` (), ``surface`` (S, 3), ``num_surface`` (),
        ``contact`` (C, 3), ``contact_mask`` (C,), ``force`` (3,).
      template: (V, 3) template vertices.
      key: PRNG key for the point draws.
    """
    query_key, template_key, surface_key = jax.random.split(key, 3)
    index = draw_with_replacement(query_key, scene["num_points"], config.query_points)
    query, target = scene["points"][index], scene["closest"][index]
    vertices = template[draw_with_replacement(template_key, template.shape[0], config.template_points)]
    surface = scene["surface"][draw_with_replacement(surface_key, scene["num_surface"], config.surface_points)]
    z = model.force_code(params, scene["contact"], scene["contact_mask"], scene["force"])
    theta = model.modulation(params, scene["object_id"], z)
    displacement = model.apply_od(params, theta, jnp.concatenate([query, vertices]))
    moved_query = query + displacement[: config.query_points]
    moved_vertices = vertices + displacement[config.query_points :]
    return {
        "vec": jnp.mean(jnp.sum((moved_query - target) ** 2, axis=-1)),
        "cd": chamfer_distance(moved_vertices, surface),
        "theta_sq": jnp.sum(theta**2),
        "theta_count": jnp.asarray(theta.size, jnp.float32),
    }


def loss(params, config: SSDConfig, scenes: dict, template: jax.Array, key: jax.Array):
    """The SSD loss of a batch of scenes.

    Args:
      params: SSD parameters.
      config: the SSD config (loss weights, point counts).
      scenes: the arrays of ``scene_terms`` with a leading batch axis (B, ...).
      template: (V, 3) template vertices.
      key: PRNG key.

    Returns:
      (loss scalar, stats) with stats ``loss/vec``, ``loss/cd``, ``loss/alpha``,
      ``loss/w``, ``loss/shape``, ``loss/reg`` (unweighted terms).
    """
    batch = scenes["object_id"].shape[0]
    template = jnp.asarray(template)
    terms = jax.vmap(scene_terms, in_axes=(None, None, 0, None, 0))(
        params, config, scenes, template, jax.random.split(key, batch)
    )
    l_vec = jnp.mean(terms["vec"])
    l_cd = jnp.mean(terms["cd"])
    l_alpha = jnp.mean(params["alpha"] ** 2)
    od_layers = [*params["od"]["hidden"], params["od"]["output"]]
    kernel_sq = sum(jnp.sum(layer["kernel"] ** 2) for layer in od_layers)
    kernel_count = sum(layer["kernel"].size for layer in od_layers)
    l_w = (kernel_sq + jnp.mean(terms["theta_sq"])) / (kernel_count + terms["theta_count"][0])
    shape_term = l_vec + l_cd
    reg_term = l_alpha + l_w
    total = config.lambda_shape * shape_term + config.lambda_reg * reg_term
    stats = {
        "loss/vec": l_vec,
        "loss/cd": l_cd,
        "loss/alpha": l_alpha,
        "loss/w": l_w,
        "loss/shape": shape_term,
        "loss/reg": reg_term,
    }
    return total, stats
