"""Robust one-way terms: how far observed points are from a shape, with stray points held back.

A tracker's loss and retrieval's fit average one cost per observation, its
squared distance to the shape. A stray point (an outlier of the depth camera)
adds a cost far above the rest, and a plain mean follows it. A ``RobustLoss``
averages the costs (M,) (or (R, M), one row per candidate) one of three ways:

    mean      the plain mean (what the single-shot estimates use)
    trimmed   the mean of the smallest (1 - trim) share of the costs: the
              trim share of worst-fitting observations is left out
    huber     Huber's cost on the distance d = sqrt(cost): d^2 up to delta,
              2 delta d - delta^2 beyond, so a far point pulls with a
              constant force instead of one growing with its distance

Which one a tracker uses is chosen among ``CANDIDATES`` on training
sequences (``experiments.tracking``). The same reduction is given for JAX
arrays (``reduce``, differentiable, inside jitted losses) and NumPy arrays
(``reduce_numpy``); ``weights`` are its iteratively reweighted least-squares
weights (a Gauss-Newton step on the weighted squares follows the robust
cost); ``robust_best_fit`` is retrieval's best fit
(``ssd_jax.retrieval.best_fit``) under it.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ssd_jax import retrieval
from ssd_jax.retrieval import SceneRecords

KINDS = ("mean", "trimmed", "huber")


@dataclasses.dataclass(frozen=True)
class RobustLoss:
    """One way of averaging per-observation squared distances (the module docstring)."""

    kind: str = "mean"
    trim: float = 0.1  # trimmed: the share of the largest costs left out
    delta: float = 0.02  # huber: the distance (normalised units) past which a point's pull stays constant

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown robust loss {self.kind!r}; choose from {', '.join(KINDS)}")
        if not 0 <= self.trim < 1:
            raise ValueError(f"RobustLoss.trim must be in [0, 1), got {self.trim!r}")
        if not self.delta > 0:
            raise ValueError(f"RobustLoss.delta must be > 0, got {self.delta!r}")

    @property
    def label(self) -> str:
        """A short name: 'mean', 'trimmed 0.1', 'huber 0.02'."""
        return {"mean": "mean", "trimmed": f"trimmed {self.trim:g}", "huber": f"huber {self.delta:g}"}[self.kind]


CANDIDATES = (RobustLoss("mean"), RobustLoss("trimmed", trim=0.1), RobustLoss("huber", delta=0.02))  # the choice


def kept_count(count: int, trim: float) -> int:
    """How many of ``count`` costs a trimmed mean keeps (at least one)."""
    return max(1, count - int(np.floor(trim * count)))


def _reduce(xp, loss: RobustLoss, costs):
    """The robust mean of ``costs`` (..., M) over the last axis with the array module ``xp``."""
    if loss.kind == "trimmed":
        return xp.mean(xp.sort(costs, axis=-1)[..., :kept_count(costs.shape[-1], loss.trim)], axis=-1)
    if loss.kind == "huber":
        delta_sq = loss.delta**2
        far = 2.0 * loss.delta * xp.sqrt(xp.maximum(costs, delta_sq)) - delta_sq
        return xp.mean(xp.where(costs <= delta_sq, costs, far), axis=-1)
    return xp.mean(costs, axis=-1)


def reduce(loss: RobustLoss, costs):
    """(...,) the robust mean of squared distances ``costs`` (..., M) over the last axis, in JAX."""
    return _reduce(jnp, loss, costs)


def reduce_numpy(loss: RobustLoss, costs: np.ndarray) -> np.ndarray:
    """``reduce`` on NumPy arrays, in float64."""
    return _reduce(np, loss, np.asarray(costs, np.float64))


def robust_best_fit(records: SceneRecords, object_id: int, observed: np.ndarray, force: np.ndarray,
                    loss: RobustLoss, tolerance: float = retrieval.FIT_TOLERANCE,
                    points: int = retrieval.OBSERVED_POINTS, seed: int = 0) -> int | None:
    """The row of ``object_id`` whose kept surface best fits the (N, 3) observations (``points`` of them
    drawn by ``seed``) by the robust one-way term, the measured force (3,) breaking fits within
    ``tolerance`` (relative) of the best, as ``retrieval.best_fit`` does; None without a row of the object."""
    rows = np.flatnonzero(records.object_id == object_id)
    if len(rows) == 0:
        return None
    draw = retrieval.observation_draw(observed, points, seed)
    fits = np.array([reduce_numpy(loss, records.tree(int(row)).query(draw)[0] ** 2) for row in rows])
    plausible = rows[fits <= (1 + tolerance) * fits.min()]
    distances = np.linalg.norm(records.force[plausible].astype(np.float64) - np.asarray(force, np.float64), axis=1)
    return int(plausible[np.argmin(distances)])


def weights(loss: RobustLoss, costs):
    """(..., M) the iteratively reweighted least-squares weights of squared distances ``costs`` (..., M)
    under ``loss``, in JAX: 1 for the mean; 1 for the kept share and 0 for the trimmed one; 1 up to
    Huber's delta and delta / d beyond it (so the weighted squares' gradient is the robust cost's)."""
    if loss.kind == "trimmed":
        threshold = jnp.sort(costs, axis=-1)[..., kept_count(costs.shape[-1], loss.trim) - 1]
        return (costs <= threshold[..., None]).astype(costs.dtype)
    if loss.kind == "huber":
        return jnp.minimum(1.0, loss.delta / jnp.sqrt(jnp.maximum(costs, loss.delta**2)))
    return jnp.ones_like(costs)
