"""VIRDO's tracker: its state estimate's contact feature, warm-started from the previous frame.

The search is VIRDO's inference (``ssd_jax.virdo.estimate``): the networks
frozen, Adam at 3e-2 on the 4-d contact feature c (z = F_force([c, f])), the
loss the mean |SDF| of the deformed shape at the observed points, or, with
the config's trimmed loss (``ssd_jax.robust``), the mean over all but the
trim share of worst-fitting points.
The first frame runs the recipe's 60 steps from c ~ N(0, 0.01^2). Every later
frame starts from the previous frame's code and Adam moments and runs
``warm_iterations`` (10) steps: at one contact patch the right feature stays
nearly the same while the load ramps (the force enters beside it), so the
optimisation goes on across frames instead of restarting, and the 60 steps a
cold estimate needs to leave its random start are not needed again. The mesh
is marching cubes of the deformed SDF at the run's render settings, which is
most of a frame's time whatever the steps.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import trimesh

from ssd_jax import layers
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from ssd_jax.robust import RobustLoss, kept_count
from ssd_jax.virdo import model as networks
from ssd_jax.virdo.reconstruct import _deformed_sdf, _object_layers, mesh_sdf

LOSS_KINDS = ("mean", "trimmed")  # Huber's cost is for squared distances; |SDF| is already a distance


@dataclasses.dataclass(frozen=True)
class TrackConfig:
    """Settings of VIRDO's tracker (the module docstring)."""

    cold_iterations: int = 60  # Adam steps of the first frame (VIRDO's recipe)
    warm_iterations: int = 10  # Adam steps of every later frame
    learning_rate: float = 3e-2  # Adam's rate (VIRDO: 3e-2)
    init_std: float = 0.01  # the first frame's c ~ N(0, init_std^2) (VIRDO: 0.01)
    observed_points: int = 2048  # observations drawn (with replacement) into a frame's loss
    loss: RobustLoss = RobustLoss("mean")
    seed: int = 0  # the start's and the observations' draws

    def __post_init__(self):
        if self.loss.kind not in LOSS_KINDS:
            raise ValueError(f"VIRDO's tracker takes the losses {', '.join(LOSS_KINDS)}, not {self.loss.kind!r}")
        for name in ("cold_iterations", "warm_iterations"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"TrackConfig.{name} must be an integer >= 0, got {getattr(self, name)!r}")
        if not (isinstance(self.observed_points, int) and self.observed_points >= 1 and self.learning_rate > 0):
            raise ValueError("TrackConfig needs observed_points >= 1 and learning_rate > 0")


@dataclasses.dataclass(frozen=True)
class State:
    """The track so far: the contact code (c,) and Adam state carried on, the frames answered."""

    object_id: int
    config: TrackConfig
    code: jax.Array
    optimizer_state: object = None
    frame: int = 0


def deform_layers(params: dict, object_id: jax.Array, code: jax.Array, force: jax.Array) -> list[dict]:
    """The deformation net's layers under contact code (c,) and force (3,)."""
    z = layers.dense(params["force_net"]["force_code"], jnp.concatenate([code, force]))
    return networks.deform_weights(params, z, params["object_codes"][object_id])


def robust_abs_sdf(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array, code: jax.Array,
                   loss: RobustLoss) -> jax.Array:
    """() |f_obj(x + d(x))| at the (M, 3) observations, averaged by ``loss`` (mean or trimmed)."""
    object_layers = networks.object_weights(params, params["object_codes"][object_id])
    values, _ = networks.deformed_sdf(object_layers, deform_layers(params, object_id, code, force), observed)
    magnitude = jnp.abs(values)
    if loss.kind == "trimmed":
        return jnp.mean(jnp.sort(magnitude)[:kept_count(magnitude.shape[0], loss.trim)])
    return jnp.mean(magnitude)


@functools.partial(jax.jit, static_argnames=("iterations", "learning_rate", "loss"))
def fit_code(params: dict, object_id: jax.Array, force: jax.Array, observed: jax.Array, code: jax.Array,
             optimizer_state, iterations: int, learning_rate: float, loss: RobustLoss) -> tuple[jax.Array, object]:
    """Adam on the contact code (c,) from ``optimizer_state``, networks frozen: (code, Adam state)."""
    optimizer = optax.adam(learning_rate)
    objective = functools.partial(robust_abs_sdf, params, object_id, force, observed, loss=loss)

    def update(carry, _):
        current, state = carry
        updates, state = optimizer.update(jax.grad(objective)(current), state)
        return (optax.apply_updates(current, updates), state), None

    (code, optimizer_state), _ = jax.lax.scan(update, (code, optimizer_state), None, length=iterations)
    return code, optimizer_state


jitted_deform_layers = jax.jit(deform_layers)


def initial_state(model: TrainedModel, object_id: int, config: TrackConfig) -> State:
    """The state before the first frame (c drawn as VIRDO's recipe draws it); ValueError for an
    object without a trained code."""
    if object_id not in model.extras["trained_objects"]:
        trained = ", ".join(map(str, sorted(model.extras["trained_objects"])))
        raise ValueError(f"object {object_id} has no trained object code (trained objects: {trained})")
    rng = np.random.default_rng(config.seed)
    code = jnp.asarray(rng.normal(0.0, config.init_std, model.config.main.contact_code_size).astype(np.float32))
    return State(object_id, config, code)


def step(model: TrainedModel, state: State, force: np.ndarray,
         observed: np.ndarray) -> tuple[trimesh.Trimesh | ReconstructionFailure, State]:
    """(the frame's mesh or failure, the next state) from checked observations (N, 3) and force (3,)."""
    config = state.config
    cold = state.optimizer_state is None
    optimizer_state = optax.adam(config.learning_rate).init(state.code) if cold else state.optimizer_state
    rows = np.random.default_rng([config.seed, state.frame]).integers(0, len(observed), config.observed_points)
    params, object_j, force_j = model.params, jnp.int32(state.object_id), jnp.asarray(force)
    code, optimizer_state = fit_code(params, object_j, force_j, jnp.asarray(observed[rows]), state.code,
                                     optimizer_state, config.cold_iterations if cold else config.warm_iterations,
                                     config.learning_rate, config.loss)
    object_layers = _object_layers(params, object_j)
    frame_layers = jitted_deform_layers(params, object_j, code, force_j)
    mesh = mesh_sdf(lambda points: _deformed_sdf(object_layers, frame_layers, points), state.object_id, None,
                    model.config.render)
    return mesh, dataclasses.replace(state, code=code, optimizer_state=optimizer_state, frame=state.frame + 1)


def tuning_grid() -> dict[str, TrackConfig]:
    """The settings ``experiments.tracking`` chooses among on training sequences: the recipe's mean
    |SDF| and a trimmed one."""
    return {loss.label: TrackConfig(loss=loss) for loss in (RobustLoss("mean"), RobustLoss("trimmed", trim=0.1))}
