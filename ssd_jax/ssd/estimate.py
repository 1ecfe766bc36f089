"""State estimation with SSD: the whole deformed shape from observed surface points and a measured force.

The contact patch is unknown. The networks stay frozen; what is searched is
the force encoder's contact code c (``contact_code_size`` values, the
PointNet's pooled output), which enters the force MLP together with the
measured force f: z = F_force([c, f]). Searching c rather than z keeps the
measured force in the code exactly as training put it there, and the space
is 4-d rather than 12-d (VIRDO's inference fits its contact feature too).
The candidates, scored in one jitted and batched call, are the codes of
``candidates`` contact patches: the object's nominal patch and patches of as
many points around random centres on its nominal surface (the rendered
template at zero force), so that every candidate is the code of a real
contact set.

Two named strategies (``STRATEGIES``; ``estimate(..., strategy=name)``):

``anchored`` (the default) starts from a retrieved training scene of the
object, the anchor A with its own code z_A: the scene of the run's records
(``ssd_jax.retrieval.best_fit``) whose kept surface fits the observations
best, the measured force breaking near-ties within ``anchor_fit_tolerance``.
Each of its points x moves by SSD's predicted change of shape:

    x' = x + OD(x; alpha, z) - OD(x; alpha, z_A)

(the closest point under the new code, less SSD's own residual at the
anchor's shape, which the difference cancels). The code z is the candidate
of lowest

    mean_o min_x' ||o - x'||^2  +  deformation_weight * (10,000 / N) * mean ||x' - x||^2

over a fixed draw of the observations o and of ``anchor_points`` anchor
points (N: the number of observations, so that the fewer are seen the more
the move is held back, as a sum over observations against one prior term
would). Besides the patches, the anchor's own contact code under the
measured force and z_A itself (no move: the retrieval's answer) are candidates.
The answer is the anchor's moved points with its normals (``SurfacePoints``).
A run without records, or an object they have no scene of, is answered as
``template`` answers it.

``template`` retrieves nothing: the loss is that observed points lie on the
surface, so they are fixed points of the closest-point field, mean
||OD(p; alpha, z)||^2 over the observations; the candidate of lowest loss wins
(optionally the ``refine_top`` best are refined by ``refine_iterations`` Adam
steps on c), and the template displaced under it is the answer, a watertight mesh.

How the settings were chosen, on training scenes only: docs/results/state_estimation.md.

    answer = estimate(model, object_id, force, observed)                      # anchored
    answer = estimate(model, object_id, force, observed, strategy="template")  # a mesh
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ssd_jax import chamfer, layers, retrieval, training
from ssd_jax.data.partial import checked_observation
from ssd_jax.methods import ReconstructionFailure, SurfacePoints, TrainedModel
from ssd_jax.retrieval import SceneRecords
from ssd_jax.ssd import model as ssd_model
from ssd_jax.ssd.reconstruct import nominal_contact, subsample_contact, template_for, to_mesh


@dataclasses.dataclass(frozen=True)
class EstimateConfig:
    """Settings of SSD's test-time search."""

    candidates: int = 64  # contact patches tried (the nominal one and patches on the nominal surface)
    refine_iterations: int = 0  # Adam steps on the best codes afterwards (0: none)
    refine_top: int = 4  # candidates refined together
    learning_rate: float = 1e-2  # Adam's rate of the refinement
    observed_points: int = 256  # observations drawn (with replacement) into the loss
    anchor_points: int = 2000  # the anchor's points in the anchored criterion
    anchor_observed_points: int = retrieval.OBSERVED_POINTS  # observations drawn to pick the anchor
    anchor_fit_tolerance: float = retrieval.FIT_TOLERANCE  # fits within this (relative) of the best: nearest force
    deformation_weight: float = 0.003  # the anchored criterion's weight on the move, per 10,000 observations
    seed: int = 0  # the patch centres', the observations' and the anchor points' draws

    def __post_init__(self):
        for name in ("candidates", "refine_top", "observed_points", "anchor_points", "anchor_observed_points"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"EstimateConfig.{name} must be a positive integer, got {value!r}")
        if not isinstance(self.refine_iterations, int) or self.refine_iterations < 0:
            raise ValueError(f"EstimateConfig.refine_iterations must be >= 0, got {self.refine_iterations!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"EstimateConfig.learning_rate must be > 0, got {self.learning_rate!r}")
        if not self.anchor_fit_tolerance >= 0:
            raise ValueError(f"EstimateConfig.anchor_fit_tolerance must be >= 0, got {self.anchor_fit_tolerance!r}")
        if not self.deformation_weight >= 0:
            raise ValueError(f"EstimateConfig.deformation_weight must be >= 0, got {self.deformation_weight!r}")


PRIOR_OBSERVATIONS = 10_000  # the observation count at which the move's weight is deformation_weight
STRATEGIES = {
    "anchored": "retrieval (the best-fitting training scene, force tie-break) moved by SSD's change of shape",
    "template": "SSD's template under the searched contact code; no retrieval",
}


def force_code_from_contact_code(params: dict, codes: jax.Array, force: jax.Array) -> jax.Array:
    """(R, force_code_size) z of R contact codes (R, c) under one measured force (3,)."""
    joined = jnp.concatenate([codes, jnp.broadcast_to(force, (codes.shape[0], 3))], axis=1)
    return layers.dense(params["force"]["force_code"], joined)


def fixed_point_losses(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array,
                       codes: jax.Array) -> jax.Array:
    """(R,) mean ||OD(p)||^2 over the (M, 3) observations under each of R contact codes (R, c)."""
    z = force_code_from_contact_code(params, codes, force)
    ids = jnp.full((codes.shape[0],), object_id, jnp.int32)
    points = jnp.broadcast_to(observed, (codes.shape[0], *observed.shape))
    displacement = ssd_model.displace(params, ids, z, points)
    return jnp.mean(jnp.sum(displacement**2, axis=-1), axis=1)


def contact_codes(params: dict, patches: jax.Array) -> jax.Array:
    """(K, c) the force encoder's contact codes of K contact patches (K, P, 3)."""
    mask = jnp.ones(patches.shape[:2], bool)
    return layers.force_encoder(params["force"], patches, mask, jnp.zeros((patches.shape[0], 3)))[1]


_jitted_contact_codes = jax.jit(contact_codes)  # compiled once per patch shape, not per estimate


@jax.jit
def candidate_losses(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array,
                     patches: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Losses (K,) and contact codes (K, c) of K candidate contact patches (K, P, 3)."""
    codes = contact_codes(params, patches)
    return fixed_point_losses(params, object_id, force, observed, codes), codes


@functools.partial(jax.jit, static_argnames=("iterations", "learning_rate"))
def refine_codes(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array,
                 codes: jax.Array, iterations: int, learning_rate: float) -> tuple[jax.Array, jax.Array]:
    """Adam on R contact codes (R, c) at once, networks frozen: (final codes, their losses (R,))."""
    def total(current, _key):
        return jnp.sum(fixed_point_losses(params, object_id, force, observed, current))

    codes, _ = training.adam_scan(total, codes, jax.random.PRNGKey(0), iterations, learning_rate)
    return codes, fixed_point_losses(params, object_id, force, observed, codes)


@jax.jit
def render_code(params: dict, template_vertices: jax.Array, object_id: jax.Array, force: jax.Array,
                code: jax.Array) -> jax.Array:
    """(V, 3) template vertices displaced under one contact code (c,) and force (3,)."""
    z = force_code_from_contact_code(params, code[None], force)[0]
    return template_vertices + ssd_model.displace(params, object_id, z, template_vertices)


@jax.jit
def anchor_codes(params: dict, contact: jax.Array, contact_mask: jax.Array,
                 force: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(z_A (force_code_size,), contact code (c,)) of the anchor's padded contact set (C, 3) with its
    mask (C,) and its own force (3,)."""
    return layers.force_encoder(params["force"], contact, contact_mask, force)


def move_anchor(params: dict, object_id: jax.Array, codes: jax.Array, anchor_code: jax.Array,
                points: jax.Array) -> jax.Array:
    """(R, P, 3) the anchor's points (P, 3) moved by SSD's change of shape from the anchor's force code
    (force_code_size,) to each of R codes (R, force_code_size): x + OD(x; z_r) - OD(x; z_A)."""
    residual = ssd_model.displace(params, object_id, anchor_code, points)
    ids = jnp.full((codes.shape[0],), object_id, jnp.int32)
    moved = ssd_model.displace(params, ids, codes, jnp.broadcast_to(points, (codes.shape[0], *points.shape)))
    return points + moved - residual


@jax.jit
def anchored_criteria(params: dict, object_id: jax.Array, codes: jax.Array, anchor_code: jax.Array,
                      anchor_points: jax.Array, observed: jax.Array, move_weight: jax.Array) -> jax.Array:
    """(R,) the anchored criterion of R force codes (R, force_code_size): the one-way Chamfer from the
    observations (M, 3) to the moved anchor points (P, 3), plus ``move_weight`` times their mean
    squared move."""
    moved = move_anchor(params, object_id, codes, anchor_code, anchor_points)
    fit = jax.vmap(lambda cloud: chamfer.one_way(observed, cloud))(moved)
    return fit + move_weight * jnp.mean(jnp.sum((moved - anchor_points) ** 2, axis=-1), axis=1)


_jitted_move_anchor = jax.jit(move_anchor)


def candidate_patches(nominal_patch: np.ndarray, surface: np.ndarray, count: int, seed: int) -> np.ndarray:
    """(count, P, 3): the nominal patch (P, 3), then the P points of ``surface`` nearest random centres."""
    rng = np.random.default_rng(seed)
    centres = surface[rng.choice(len(surface), count - 1, replace=len(surface) < count - 1)]
    _, index = cKDTree(surface).query(centres, k=len(nominal_patch))
    index = index.reshape(count - 1, len(nominal_patch))
    return np.concatenate([nominal_patch[None], surface[index]]).astype(np.float32)


def estimate(model: TrainedModel, object_id: int, force, observed, strategy: str = "anchored",
             config: EstimateConfig = EstimateConfig()) -> SurfacePoints | trimesh.Trimesh | ReconstructionFailure:
    """The whole shape of ``object_id`` under the measured ``force`` (3,) from ``observed`` (N, 3) points,
    by the named strategy (``STRATEGIES``, the module docstring).

    Raises ValueError for a malformed force or cloud or an unknown strategy; an object without a
    trained code or nominal patch, or a non-finite result, is a ReconstructionFailure.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown SSD estimate strategy {strategy!r}; choose from {', '.join(STRATEGIES)}")
    force, observed = checked_observation(force, observed)
    if object_id not in model.extras["trained_objects"]:
        trained = ", ".join(map(str, sorted(model.extras["trained_objects"])))
        return ReconstructionFailure(object_id, None, f"object {object_id} has no trained code "
                                     f"(trained objects: {trained})")
    params = model.params
    template = template_for(model, object_id)
    template_vertices = jnp.asarray(template.vertices, jnp.float32)
    nominal_patch = subsample_contact(nominal_contact(model.extras["trivial_contacts"], object_id),
                                      model.config.max_contact_points)
    nominal_code = _jitted_contact_codes(params, jnp.asarray(nominal_patch[None]))[0]
    nominal_surface = np.asarray(render_code(  # the nominal shape, as ``render`` draws it: zero force
        params, template_vertices, jnp.int32(object_id), jnp.zeros(3, jnp.float32), nominal_code))
    patches = jnp.asarray(candidate_patches(nominal_patch, nominal_surface, config.candidates, config.seed))
    draw = np.random.default_rng(config.seed).integers(0, len(observed), config.observed_points)
    observed_draw, force_j, object_j = jnp.asarray(observed[draw]), jnp.asarray(force), jnp.int32(object_id)
    records: SceneRecords | None = model.extras.get("scene_memory")
    if strategy == "anchored" and records is not None:
        anchor = retrieval.best_fit(records, object_id, observed, force, config.anchor_fit_tolerance,
                                    config.anchor_observed_points, config.seed)
        if anchor is not None:
            return anchored_answer(params, records, anchor, object_j, force_j, observed_draw, len(observed),
                                   _jitted_contact_codes(params, patches), config)
    losses, codes = candidate_losses(params, object_j, force_j, observed_draw, patches)
    order = np.argsort(np.where(np.isfinite(losses), np.asarray(losses), np.inf))
    if config.refine_iterations:
        codes, losses = refine_codes(params, object_j, force_j, observed_draw, codes[order[:config.refine_top]],
                                     config.refine_iterations, config.learning_rate)
        order = np.argsort(np.where(np.isfinite(losses), np.asarray(losses), np.inf))
    vertices = np.asarray(render_code(params, template_vertices, object_j, force_j, codes[order[0]]))
    if not np.all(np.isfinite(vertices)):
        return ReconstructionFailure(object_id, None, "non-finite vertices")
    return to_mesh(vertices, template)


def anchored_answer(params: dict, records: SceneRecords, anchor: int, object_id: jax.Array, force: jax.Array,
                    observed_draw: jax.Array, num_observed: int, patch_codes: jax.Array,
                    config: EstimateConfig) -> SurfacePoints | ReconstructionFailure:
    """The anchor's points moved under the candidate force code of lowest anchored criterion (the
    module docstring); ``patch_codes`` (K, c) are the candidate patches' contact codes."""
    anchor_z, anchor_contact_code = anchor_codes(params, jnp.asarray(records.contact[anchor]),
                                                 jnp.asarray(records.contact_mask[anchor]),
                                                 jnp.asarray(records.force[anchor]))
    contact_codes_tried = jnp.concatenate([patch_codes, anchor_contact_code[None]])
    codes = jnp.concatenate([force_code_from_contact_code(params, contact_codes_tried, force), anchor_z[None]])
    surface = jnp.asarray(records.surface[anchor])
    subset = np.random.default_rng(config.seed).choice(len(surface), min(config.anchor_points, len(surface)),
                                                        replace=False)
    move_weight = jnp.float32(config.deformation_weight * PRIOR_OBSERVATIONS / num_observed)
    criteria = np.asarray(anchored_criteria(params, object_id, codes, anchor_z, surface[subset], observed_draw,
                                            move_weight))
    best = int(np.argmin(np.where(np.isfinite(criteria), criteria, np.inf)))
    points = np.asarray(_jitted_move_anchor(params, object_id, codes[best][None], anchor_z, surface)[0])
    if not np.all(np.isfinite(points)):
        return ReconstructionFailure(int(object_id), None, "non-finite moved anchor points")
    return SurfacePoints(points, records.normals[anchor])
