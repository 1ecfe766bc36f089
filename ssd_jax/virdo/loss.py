"""VIRDO's losses, as its public code computes them (``loss_functions.py``, ``virdo.py``).

Each loss takes the trainable part of the parameters, the frozen part, one
scene's ``SceneBatch`` (``ssd_jax.virdo.data``) and the ``VirdoConfig`` and
returns ``(loss, stats)``, stats a dict of named, already weighted scalar terms
(``loss/sdf``, ...) and ``loss/total``, their sum, which is the loss. The
weights k_sdf ... k_emb and the clip are ``config.pretrain``'s in both stages;
k_cd is ``config.main``'s.

SDF terms (both stages), each a mean over *all* the step's query points of a
term that is zero where it does not apply, as VIRDO's ``torch.where(...).mean()``:

    loss/sdf     k_sdf    * mean(on  * |sdf|)
    loss/inter   k_inter  * mean(off * |clip(gt, +-c) - clip(sdf, +-c)|), c = sdf_clip
    loss/normal  k_normal * mean(on  * (1 - cos(grad_x sdf, gt normal)))

(VIRDO's gradient-norm term has weight 0 in its config and is left out.)
In the main stage the SDF is f_obj(x + d(x)) and its gradient is taken with
respect to the query point x, as VIRDO differentiates with respect to its
``model_in``.

Regularisers:

    loss/hypo   k_hypo * (mean square of every generated main-net parameter;
                the main stage adds that of the deformation net to that of the
                frozen object net, as VIRDO does)
    loss/emb    k_emb  * mean(object code^2)            (pretraining)
                k_emb  * (mean(force code^2) + mean(object code^2)
                          + mean(contact code^2))       (main stage)

Correspondence (main stage):

    loss/cd     k_cd * (one_way(W, N) + one_way(N, W)), W the warped on-surface
                points x + d(x) of the deformed scene, N the on-surface points of
                the object's nominal scene (pytorch3d's chamfer_distance: the sum
                of both one-way means, i.e. 2 x ``ssd_jax.chamfer.chamfer_distance``)
    loss/disp   ||d||, the Frobenius norm of the displacements of all the
                scene's query points (VIRDO: ``torch.norm``), unweighted.

With a surface-first batch (``SceneBatch.surface_rows``, ``ssd_jax.virdo.data``)
the point gradients and the Chamfer's warped points are computed on the rows
that may be on the surface only; the other rows get the SDF (and the
displacement) alone. Every term is the same, since each is zero off the
surface rows.

When a step uses a random subset of a scene's query points
(``points_per_step``), every mean above is estimated without bias; ``loss/disp``
is estimated as sqrt(M / m * sum_m ||d||^2) for m of the scene's M points, and
the nominal cloud N is subsampled at the same rate as the deformed one, so the
Chamfer compares clouds of like density. With every point (the ``paper``
preset) the terms are VIRDO's exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ssd_jax.chamfer import one_way
from ssd_jax.virdo import model
from ssd_jax.virdo.config import PretrainConfig, VirdoConfig
from ssd_jax.virdo.data import SceneBatch
from ssd_jax.virdo.model import Params


def mean_square(tree) -> jax.Array:
    """Sum of squares of every leaf over the number of scalars (VIRDO's hypo_weight_loss)."""
    leaves = jax.tree_util.tree_leaves(tree)
    total = sum(jnp.sum(leaf**2) for leaf in leaves)
    return total / sum(leaf.size for leaf in leaves)


def value_and_point_gradient(function, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(N,) values of a pointwise function and their gradients (N, 3) w.r.t. each point.

    ``function`` maps (N, 3) -> (N,) with each output depending on its own row
    only, so one vector-Jacobian product with ones gives every row's gradient.
    """
    values, pullback = jax.vjp(function, points)
    (gradients,) = pullback(jnp.ones_like(values))
    return values, gradients


def _cosine(a: jax.Array, b: jax.Array, eps: float = 1e-8) -> jax.Array:
    """Row-wise cosine similarity (N, 3), (N, 3) -> (N,), as torch.nn.functional.cosine_similarity.

    Norms are clamped below at ``eps`` before the square root, so a zero
    gradient (all ReLUs off) has a finite derivative.
    """

    def norm(v):
        return jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=-1), eps**2))

    return jnp.sum(a * b, axis=-1) / (norm(a) * norm(b))


def sdf_terms(
    pred_sdf: jax.Array, gradients: jax.Array, batch: SceneBatch, weights: PretrainConfig
) -> dict[str, jax.Array]:
    """VIRDO's three SDF terms, weighted: pred_sdf (N,), its gradients (S, 3) w.r.t. the first S =
    ``batch.rows_with_surface`` points (the only rows where the normal term can be non-zero)."""
    real = batch.mask.astype(pred_sdf.dtype)
    on = real * (batch.sdf == 0.0)
    off = real - on
    count = jnp.maximum(jnp.sum(real), 1.0)
    clip = weights.sdf_clip
    inter = jnp.abs(jnp.clip(batch.sdf, -clip, clip) - jnp.clip(pred_sdf, -clip, clip))
    surface = gradients.shape[0]
    normal = 1.0 - _cosine(gradients, batch.normals[:surface])
    return {
        "loss/sdf": weights.k_sdf * jnp.sum(on * jnp.abs(pred_sdf)) / count,
        "loss/inter": weights.k_inter * jnp.sum(off * inter) / count,
        "loss/normal": weights.k_normal * jnp.sum(on[:surface] * normal) / count,
    }


def values_and_surface_gradients(function, points: jax.Array, surface_rows: int):
    """A pointwise function's values at every point, and the vector-Jacobian product of its first
    output with ones on the first ``surface_rows`` points only.

    ``function`` maps (n, 3) points to a tuple of per-row outputs ((n,), ...), each row depending
    on its own point only. Returns (outputs at all N points, each concatenated from the two parts;
    gradients (surface_rows, 3) of the first output w.r.t. those points).
    """
    head, pullback = jax.vjp(function, points[:surface_rows])
    (gradients,) = pullback((jnp.ones_like(head[0]),) + tuple(jnp.zeros_like(h) for h in head[1:]))
    if surface_rows == points.shape[0]:
        return head, gradients
    tail = function(points[surface_rows:])
    return tuple(jnp.concatenate([h, t]) for h, t in zip(head, tail)), gradients


def _total(stats: dict[str, jax.Array]) -> tuple[jax.Array, dict[str, jax.Array]]:
    loss = sum(stats.values())
    return loss, {**stats, "loss/total": loss}


def pretrain_loss(
    trainable: Params, frozen: Params, batch: SceneBatch, config: VirdoConfig
) -> tuple[jax.Array, dict]:
    """Stage 1 on a nominal scene. trainable: {'object_codes', 'object_net'}; frozen unused."""
    del frozen
    weights = config.pretrain
    object_code = trainable["object_codes"][batch.object_index]
    layers = model.object_weights(trainable, object_code)
    (pred_sdf,), gradients = values_and_surface_gradients(
        lambda x: (model.sdf(layers, x),), batch.points, batch.rows_with_surface)
    stats = sdf_terms(pred_sdf, gradients, batch, weights)
    stats["loss/hypo"] = weights.k_hypo * mean_square(layers)
    stats["loss/emb"] = weights.k_emb * jnp.mean(object_code**2)
    return _total(stats)


def main_loss(
    trainable: Params, frozen: Params, batch: SceneBatch, config: VirdoConfig
) -> tuple[jax.Array, dict]:
    """Stage 2 on a deformed scene. trainable: {'force_net', 'deform_net'};
    frozen: {'object_codes', 'object_net'} (no gradient reaches them). A new object's adaptation
    (``ssd_jax.virdo.adapt``) passes 'object_codes' among the trainable parts instead."""
    weights = config.pretrain
    frozen = jax.lax.stop_gradient(frozen)
    params = {**frozen, **trainable}
    object_code = params["object_codes"][batch.object_index]
    force_code, contact_code = model.force_code(
        params, batch.contact, batch.contact_mask, batch.force
    )
    object_layers = model.object_weights(params, object_code)
    deform_layers = model.deform_weights(params, force_code, object_code)

    surface = batch.rows_with_surface
    (pred_sdf, displacement), gradients = values_and_surface_gradients(
        lambda x: model.deformed_sdf(object_layers, deform_layers, x), batch.points, surface)
    stats = sdf_terms(pred_sdf, gradients, batch, weights)

    real = batch.mask
    on = (real & (batch.sdf == 0.0))[:surface]
    warped = (batch.points + displacement)[:surface]
    chamfer_sum = one_way(warped, batch.nominal_points, on, batch.nominal_mask) + one_way(
        batch.nominal_points, warped, batch.nominal_mask, on
    )
    stats["loss/cd"] = config.main.k_cd * chamfer_sum
    sq_norm = jnp.sum(jnp.where(real[:, None], displacement**2, 0.0))
    sampled = jnp.maximum(jnp.sum(real.astype(sq_norm.dtype)), 1.0)
    stats["loss/disp"] = jnp.sqrt(jnp.maximum(sq_norm * batch.scene_points / sampled, 1e-12))
    stats["loss/hypo"] = weights.k_hypo * (mean_square(deform_layers) + mean_square(object_layers))
    stats["loss/emb"] = weights.k_emb * (
        jnp.mean(force_code**2) + jnp.mean(object_code**2) + jnp.mean(contact_code**2)
    )
    return _total(stats)
