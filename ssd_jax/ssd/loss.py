"""The SSD objective (the paper, Sec. III-E), on one batch of scenes.

    L = lambda_shape (L_vec + L_CD + w_tv L_tv) + lambda_reg (L_alpha + L_w)

  L_vec   mean over query points x (on- and off-surface) of
          ||x + OD(x) - p*||^2, p* the closest surface point (``closest``)
  L_CD    two-way Chamfer (``ssd_jax.chamfer.near_chamfer_distance``, the fast
          form of the training-size clouds) between the
          displaced template vertices (what gets rendered) and the GT surface
  L_tv    (``template_vec_weight`` w_tv > 0 only; not in the paper) mean over the
          drawn template vertices v of ||v + OD(v) - q(v)||^2, q(v) the scene's
          surface point nearest v (``scenes["template_closest"]``): L_vec at the
          points rendering queries
  L_alpha mean(alpha^2) over every object code
  L_w     mean(w^2) over OD's weights: its kernels and its conditioned
          parameters theta (the FiLM scales and shifts Psi produces)

Scene terms are averaged over the batch. Each step draws a fixed number of
query points, template vertices and surface points per scene (uniformly, with
replacement, from the scene's real points), so shapes never change. The
networks run on the whole batch at once (``model``'s batched forms: every
per-point layer one matrix product over all scenes' points; OD on feature-major
activations, ``model.apply_od_feature_major``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ssd_jax.chamfer import near_chamfer_distance
from ssd_jax.data.packing import draw_with_replacement
from ssd_jax.ssd import model
from ssd_jax.ssd.config import SSDConfig


def draws(config: SSDConfig, num_points: jax.Array, num_surface: jax.Array, num_template: jax.Array,
          key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(B, query_points), (B, template_points), (B, surface_points) int32 indices of one step.

    ``num_template`` (B,): the vertex count of each scene's template. Scene b draws with the b-th
    of ``split(key, B)``, split again in three (query, template, surface); uniformly with
    replacement among its real points and its template's vertices.
    """
    keys = jax.random.split(key, num_points.shape[0])

    def one(scene_key, points_count, template_count, surface_count):
        query_key, template_key, surface_key = jax.random.split(scene_key, 3)
        return (draw_with_replacement(query_key, points_count, config.query_points),
                draw_with_replacement(template_key, template_count, config.template_points),
                draw_with_replacement(surface_key, surface_count, config.surface_points))

    return jax.vmap(one)(keys, num_points, num_template, num_surface)


def _rows(array: jax.Array, index: jax.Array) -> jax.Array:
    """array[b, index[b]] for (B, M, 3) arrays and (B, n) indices."""
    return jnp.take_along_axis(array, index[:, :, None], axis=1)


def loss(params, config: SSDConfig, scenes: dict, templates: dict, key: jax.Array):
    """The SSD loss of a batch of scenes.

    Args:
      params: SSD parameters.
      config: the SSD config (loss weights, point counts).
      scenes: B scenes' padded arrays: ``object_id`` (B,), ``points``/``closest``
        (B, M, 3), ``num_points`` (B,), ``surface`` (B, S, 3), ``num_surface`` (B,),
        ``contact`` (B, C, 3), ``contact_mask`` (B, C), ``force`` (B, 3).
      templates: the templates of every object code (``template.stacked_rows``): ``vertices``
        (O, V, 3) padded, ``counts`` (O,) real vertices per row.
      key: PRNG key of the step's point draws.

    Returns:
      (loss scalar, stats) with stats ``loss/vec``, ``loss/cd``, ``loss/alpha``,
      ``loss/w``, ``loss/shape``, ``loss/reg`` (unweighted terms).
    """
    object_id = scenes["object_id"]
    query_index, vertex_index, surface_index = draws(
        config, scenes["num_points"], scenes["num_surface"], templates["counts"][object_id], key)
    query, target = _rows(scenes["points"], query_index), _rows(scenes["closest"], query_index)
    vertices = _rows(templates["vertices"][object_id], vertex_index)
    surface = _rows(scenes["surface"], surface_index)
    z = model.force_code(params, scenes["contact"], scenes["contact_mask"], scenes["force"])
    theta = model.modulation(params, object_id, z)  # (B, 2 * depth, width)
    displacement = model.apply_od_feature_major(params, theta, jnp.concatenate([query, vertices], axis=1))
    moved_query = query + displacement[:, : config.query_points]
    moved_vertices = vertices + displacement[:, config.query_points :]
    l_vec = jnp.mean(jnp.sum((moved_query - target) ** 2, axis=-1))
    l_cd = jnp.mean(jax.vmap(near_chamfer_distance)(moved_vertices, surface))
    l_alpha = jnp.mean(params["alpha"] ** 2)
    od_layers = [*params["od"]["hidden"], params["od"]["output"]]
    kernel_sq = sum(jnp.sum(layer["kernel"] ** 2) for layer in od_layers)
    kernel_count = sum(layer["kernel"].size for layer in od_layers)
    theta_count = theta.shape[1] * theta.shape[2]
    l_w = (kernel_sq + jnp.sum(theta**2) / theta.shape[0]) / (kernel_count + theta_count)
    shape_term = l_vec + l_cd
    if config.template_vec_weight > 0:
        l_tv = jnp.mean(jnp.sum((moved_vertices - _rows(scenes["template_closest"], vertex_index)) ** 2, axis=-1))
        shape_term = shape_term + config.template_vec_weight * l_tv
    reg_term = l_alpha + l_w
    total = config.lambda_shape * shape_term + config.lambda_reg * reg_term
    stats = {
        "loss/vec": l_vec,
        "loss/cd": l_cd,
        "loss/alpha": l_alpha,
        "loss/w": l_w,
        "loss/shape": shape_term,
        "loss/reg": reg_term,
        **({"loss/tv": l_tv} if config.template_vec_weight > 0 else {}),
    }
    return total, stats
