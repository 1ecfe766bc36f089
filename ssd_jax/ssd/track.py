"""SSD's tracker: the contact code carried from frame to frame, and the template displaced under it, a mesh a frame.

What is searched is the estimate's variable (``ssd_jax.ssd.estimate``): the
force encoder's contact code c, with the measured force f beside it in
z = F_force([c, f]); the networks stay frozen. The loss is the template
strategy's fixed-point loss, ||OD(p; alpha, z)||^2 at the observations p,
averaged by the config's robust loss (``ssd_jax.robust``), so stray points
are held back.

* The first frame starts cold, as the template estimate does: the
  ``candidates`` patches' contact codes are scored in one batched call and
  the ``refine_top`` best refined by ``cold_iterations`` steps.
* Every later frame starts from the previous frame's code and takes
  ``warm_iterations`` steps. The contact code is the PointNet's pooled view
  of the contact points alone, the force entering beside it, so at one patch
  under a ramping load the right code stays nearly the same: the steps only
  follow the patch's small motion, and they add up over the frames as the
  growing load makes the code better determined.
* A step is Levenberg-Marquardt's on the residuals OD(p) (3M of them, c = 4
  unknowns: the Jacobian is c forward passes), each observation weighted as
  the robust loss weights it (iteratively reweighted least squares), taken
  only where it lowers the loss. Its size comes from the curvature, not from
  a learning rate, so two steps follow a moving shape where a few Adam steps
  of a fixed rate lag behind it, and a converged code does not jitter.
* A frame whose warm loss is more than ``reacquire_factor`` times the last
  frame's (floored at ``loss_floor``) is searched cold as well, and the
  better of the two kept: the track recovers from a lost frame.

The answer is the object's template displaced under (c, f), x + OD(x), with
the template's faces: a watertight mesh. With ``correction="anchor"`` and a
run that keeps its training scenes (``ssd_jax.retrieval``), the retrieval
component corrects it and it stays a mesh: the training scene A that best
fits the frame's observations (the same robust one-way term, the force
breaking near-ties) gives every vertex the offset that takes SSD's own
rendering of A, v_A = x + OD(x; z_A), to the nearest kept point of A's true
surface; the frame's vertices are x + OD(x; z) + (P_A(v_A) - v_A): SSD's
error at A's shape removed, its change of shape away from A kept. The
offsets of every training scene of the object are computed when the track
starts, so no frame waits for them.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from ssd_jax import retrieval
from ssd_jax.methods import TrainedModel
from ssd_jax.robust import CANDIDATES, RobustLoss, reduce, robust_best_fit, weights
from ssd_jax.ssd.estimate import (anchor_codes, candidate_patches, contact_codes, force_code_from_contact_code,
                                  render_code)
from ssd_jax.ssd import model as ssd_model
from ssd_jax.ssd.reconstruct import nominal_contact, subsample_contact, template_for, to_mesh

CORRECTIONS = ("anchor", "none")
INITIAL_DAMPING = 1e-3  # Levenberg-Marquardt's damping at a frame's first step, relative to the normal matrix
DAMPING_DOWN, DAMPING_UP = 0.3, 10.0  # the damping after a step that lowers the loss, and after one that does not
jitted_contact_codes = jax.jit(contact_codes)  # compiled once per patch shape, not per track


@dataclasses.dataclass(frozen=True)
class TrackConfig:
    """Settings of SSD's tracker (the module docstring)."""

    candidates: int = 64  # contact patches scored at a cold start
    refine_top: int = 4  # the best candidates refined at a cold start
    cold_iterations: int = 10  # damped Gauss-Newton steps of a cold start
    warm_iterations: int = 2  # damped Gauss-Newton steps of every later frame
    observed_points: int = 256  # observations drawn (with replacement) into a frame's loss
    loss: RobustLoss = RobustLoss("trimmed", trim=0.1)
    reacquire_factor: float = 4.0  # a warm loss this many times the last frame's starts a cold search too
    loss_floor: float = 1e-4  # the last frame's loss counts as at least this: a distance of 0.01, squared
    correction: str = "anchor"  # "anchor": corrected by the best-fitting training scene; "none"
    anchor_observed_points: int = 512  # observations drawn into the anchor's fit
    anchor_fit_tolerance: float = retrieval.FIT_TOLERANCE  # fits within this (relative) of the best: nearest force
    seed: int = 0  # the candidate patches' and the observations' draws

    def __post_init__(self):
        for name in ("candidates", "refine_top", "observed_points", "anchor_observed_points"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"TrackConfig.{name} must be a positive integer, got {getattr(self, name)!r}")
        for name in ("cold_iterations", "warm_iterations"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"TrackConfig.{name} must be an integer >= 0, got {getattr(self, name)!r}")
        if self.correction not in CORRECTIONS:
            raise ValueError(f"unknown correction {self.correction!r}; choose from {', '.join(CORRECTIONS)}")
        if not (self.reacquire_factor >= 1 and self.loss_floor >= 0):
            raise ValueError("TrackConfig needs reacquire_factor >= 1 and loss_floor >= 0")


@dataclasses.dataclass(frozen=True)
class Context:
    """What every frame of one object's track reuses."""

    params: dict
    object_id: jax.Array  # () int32
    template: trimesh.Trimesh
    template_vertices: jax.Array  # (V, 3) float32
    patch_codes: jax.Array  # (K, c) the candidate patches' contact codes
    records: retrieval.SceneRecords | None  # the run's training scenes (None: no correction)
    offsets: dict  # record row of the object -> its (V, 3) float32 offsets (``anchor_offsets``)


@dataclasses.dataclass(frozen=True)
class State:
    """The track so far: the code (c,) carried on, its last loss, the frames answered."""

    context: Context
    config: TrackConfig
    code: jax.Array | None = None
    loss: float | None = None
    frame: int = 0


def residuals(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array,
              code: jax.Array) -> jax.Array:
    """(M, 3) OD(p) at each of the (M, 3) observations under one contact code (c,)."""
    z = force_code_from_contact_code(params, code[None], force)[0]
    return ssd_model.displace(params, object_id, z, observed)


def robust_value(loss: RobustLoss, residual: jax.Array) -> jax.Array:
    """() the robust mean of the squared residuals (M, 3)."""
    return reduce(loss, jnp.sum(residual**2, axis=-1))


def damped_step(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array, loss: RobustLoss,
                carry: tuple) -> tuple:
    """One Levenberg-Marquardt step on (code (c,), damping (), loss ()), its normal equations weighted as
    the robust loss weights each observation; the step is taken only if it lowers the loss."""
    code, damping, value = carry
    residual = residuals(params, object_id, force, observed, code)
    jacobian = jax.jacfwd(residuals, argnums=4)(params, object_id, force, observed, code)  # (M, 3, c)
    weight = weights(loss, jnp.sum(residual**2, axis=-1))
    normal = jnp.einsum("m,mkc,mkd->cd", weight, jacobian, jacobian)
    gradient = jnp.einsum("m,mkc,mk->c", weight, jacobian, residual)
    scale = jnp.mean(jnp.diag(normal)) + 1e-12
    proposal = code - jnp.linalg.solve(normal + damping * scale * jnp.eye(code.shape[0]), gradient)
    proposed = robust_value(loss, residuals(params, object_id, force, observed, proposal))
    better = jnp.isfinite(proposed) & (proposed < value)
    return (jnp.where(better, proposal, code), jnp.where(better, damping * DAMPING_DOWN, damping * DAMPING_UP),
            jnp.where(better, proposed, value))


@functools.partial(jax.jit, static_argnames=("iterations", "loss"))
def refine(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array, codes: jax.Array,
           iterations: int, loss: RobustLoss) -> tuple[jax.Array, jax.Array]:
    """``iterations`` damped steps on each of R contact codes (R, c): (codes, their robust losses (R,))."""
    def one(code):
        value = robust_value(loss, residuals(params, object_id, force, observed, code))
        carry = (code, jnp.float32(INITIAL_DAMPING), value)
        carry, _ = jax.lax.scan(lambda c, _: (damped_step(params, object_id, force, observed, loss, c), None),
                                carry, None, length=iterations)
        return carry[0], carry[2]

    return jax.vmap(one)(codes)


@functools.partial(jax.jit, static_argnames=("loss",))
def code_losses(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array, codes: jax.Array,
                loss: RobustLoss) -> jax.Array:
    """(R,) the robust fixed-point loss of R contact codes (R, c)."""
    return jax.vmap(lambda code: robust_value(loss, residuals(params, object_id, force, observed, code)))(codes)


@jax.jit
def render_force_code(params: dict, template_vertices: jax.Array, object_id: jax.Array, z: jax.Array) -> jax.Array:
    """(V, 3) template vertices displaced under a force code (force_code_size,)."""
    return template_vertices + ssd_model.displace(params, object_id, z, template_vertices)


def initial_state(model: TrainedModel, object_id: int, config: TrackConfig) -> State:
    """The state before the first frame; ValueError for an object without a trained code."""
    if object_id not in model.extras["trained_objects"]:
        trained = ", ".join(map(str, sorted(model.extras["trained_objects"])))
        raise ValueError(f"object {object_id} has no trained code (trained objects: {trained})")
    params = model.params
    template = template_for(model, object_id)
    template_vertices = jnp.asarray(template.vertices, jnp.float32)
    nominal_patch = subsample_contact(nominal_contact(model.extras["trivial_contacts"], object_id),
                                      model.config.max_contact_points)
    nominal_code = jitted_contact_codes(params, jnp.asarray(nominal_patch[None]))[0]
    nominal_surface = np.asarray(render_code(params, template_vertices, jnp.int32(object_id),
                                                      jnp.zeros(3, jnp.float32), nominal_code))
    patches = candidate_patches(nominal_patch, nominal_surface, config.candidates, config.seed)
    records = model.extras.get("scene_memory") if config.correction == "anchor" else None
    rows = [] if records is None else np.flatnonzero(records.object_id == object_id).tolist()
    offsets = {row: anchor_offsets(params, template_vertices, jnp.int32(object_id), records, row) for row in rows}
    context = Context(params, jnp.int32(object_id), template, template_vertices,
                      jitted_contact_codes(params, jnp.asarray(patches)), records if rows else None, offsets)
    return State(context, config)


def cold_search(state: State, force: jax.Array, draw: jax.Array) -> tuple[jax.Array, float]:
    """(code (c,), its loss): the candidates scored, the ``refine_top`` best refined, the best kept."""
    context, config = state.context, state.config
    losses = np.asarray(code_losses(context.params, context.object_id, force, draw, context.patch_codes, config.loss))
    best = context.patch_codes[np.argsort(np.where(np.isfinite(losses), losses, np.inf))[:config.refine_top]]
    codes, losses = refine(context.params, context.object_id, force, draw, best, config.cold_iterations, config.loss)
    losses = np.where(np.isfinite(np.asarray(losses)), np.asarray(losses), np.inf)
    return codes[int(np.argmin(losses))], float(losses.min())


def search(state: State, force: jax.Array, draw: jax.Array) -> tuple[jax.Array, float]:
    """(code (c,), loss) of this frame: warm from the state, cold at the first frame or when the warm
    loss jumps (the module docstring)."""
    config = state.config
    if state.code is None:
        return cold_search(state, force, draw)
    codes, losses = refine(state.context.params, state.context.object_id, force, draw, state.code[None],
                           config.warm_iterations, config.loss)
    code, loss = codes[0], float(losses[0])
    if np.isfinite(loss) and loss <= config.reacquire_factor * max(state.loss, config.loss_floor):
        return code, loss
    cold_code, cold_loss = cold_search(state, force, draw)
    return (cold_code, cold_loss) if not np.isfinite(loss) or cold_loss < loss else (code, loss)


def anchor_offsets(params: dict, template_vertices: jax.Array, object_id: jax.Array,
                   records: retrieval.SceneRecords, row: int) -> np.ndarray:
    """(V, 3) float32: per template vertex, the move from SSD's rendering of record row ``row`` to the
    nearest kept point of its true surface."""
    anchor_z, _ = anchor_codes(params, jnp.asarray(records.contact[row]), jnp.asarray(records.contact_mask[row]),
                               jnp.asarray(records.force[row]))
    rendered = np.asarray(render_force_code(params, template_vertices, object_id, anchor_z), np.float64)
    _, nearest = records.tree(row).query(rendered)
    return (records.surface[row][nearest] - rendered).astype(np.float32)


def step(model: TrainedModel, state: State, force: np.ndarray,
         observed: np.ndarray) -> tuple[trimesh.Trimesh, State]:
    """(the frame's mesh, the next state) from checked observations (N, 3) and force (3,)."""
    del model  # everything the track needs is in its state
    context, config = state.context, state.config
    rows = np.random.default_rng([config.seed, state.frame]).integers(0, len(observed), config.observed_points)
    force_j = jnp.asarray(force)
    code, loss = search(state, force_j, jnp.asarray(observed[rows]))
    vertices = np.asarray(render_code(context.params, context.template_vertices, context.object_id,
                                               force_j, code))
    if context.records is not None:
        anchor = robust_best_fit(context.records, int(context.object_id), observed, force, config.loss,
                                 config.anchor_fit_tolerance, config.anchor_observed_points, config.seed)
        if anchor is not None:
            vertices = vertices + context.offsets[anchor]
    next_state = dataclasses.replace(state, code=code, loss=loss, frame=state.frame + 1)
    return to_mesh(vertices, context.template), next_state


def tuning_grid() -> dict[str, TrackConfig]:
    """The settings ``experiments.tracking`` chooses among on training sequences: each robust loss,
    with and without the anchor's correction."""
    return {f"{loss.label}, correction {correction}": TrackConfig(loss=loss, correction=correction)
            for loss in CANDIDATES for correction in CORRECTIONS}
