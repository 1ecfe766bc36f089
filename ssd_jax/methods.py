"""The method contract and the registry: what every reconstruction method gives the harness.

A method is one package under ``ssd_jax/`` (``config``, ``model``, ``loss``,
``train``, ``reconstruct`` modules, and optionally ``track``) registered below
by name. The package exports

    PRESETS: tuple[str, ...]                    training budgets it knows ("paper", "cpu", "smoke")
    fit(train: Dataset, out_dir, preset="cpu", seed=0, fresh=False, progress=True, devices=None)
        -> TrainedModel                         trains, or resumes / reuses a run in out_dir;
                                                devices: data-parallel over that many local
                                                devices (None: all; ssd_jax.training)
    load(run_dir) -> TrainedModel               a finished run, read back without its data
    reconstruct(model, scenes) -> list[mesh | ReconstructionFailure]
                                                one result per scene, from the scene's object
                                                id, contact points and force only
    render(model, object_id, contact, force) -> mesh | ReconstructionFailure
                                                one shape; contact (C, 3) or None (the
                                                object's nominal contact), force (3,)
    estimate(model, object_id, force, observed) -> mesh | SurfacePoints | ReconstructionFailure
                                                state estimation: the whole shape from observed
                                                surface points (N, 3) and the measured force,
                                                the contact unknown
    ESTIMATE_STRATEGIES: dict[str, str]         optional: the named ways ``estimate`` can answer,
                                                name -> description, the first the default;
                                                ``estimate(..., strategy=name)`` picks one, and
                                                the state-estimation table shows one row each
    adapt(model, nominal_scene, deformed_scenes) -> TrainedModel
                                                optional: a new object's code fitted with the
                                                networks frozen (SSD, VIRDO)

and its optional ``track`` module (``ssd_jax.<method>.track``, named in
``ssd_jax.track.TRACKERS``) exports what ``ssd_jax.track.Tracker`` follows a
stream of frames with, each frame answered from the previous one:

    TrackConfig                                 its settings (a frozen dataclass with a robust ``loss``)
    initial_state(model, object_id, config) -> state     ValueError for an object it cannot track
    step(model, state, force, observed) -> (mesh | SurfacePoints | ReconstructionFailure, next state)
                                                one checked frame: force (3,), observed points (N, 3)
    tuning_grid() -> dict[str, TrackConfig]     the settings experiments.tracking chooses among

A scene the method cannot reconstruct yields a ``ReconstructionFailure``
with the reason, so that the harness counts it instead of dropping it; a
mesh or point set with a non-finite coordinate is such a failure
(``finite_or_failure``), never a result. Adding a method is one package and
one line in ``REGISTRY`` (and, to track it, a ``track`` module and one line in
``ssd_jax.track.TRACKERS``).

What a trained method can be asked (for the command line, which records it
with the run, and for the experiments' refusals):

    objects_without_training(train, test)     test objects no training scene shows: untrained codes
    training_range(train)                     per object: forces and contact points seen in training
    extrapolation_warnings(range, object_id, contact, force)
                                              where a query leaves that range, in words
    outside_frame(points)                     how far points reach past the data's frame [-1, 1]^3
"""

from __future__ import annotations

import dataclasses
import importlib
from types import ModuleType
from typing import Any

import numpy as np

from ssd_jax.data import DataError

REGISTRY = {
    "ssd": "ssd_jax.ssd",
    "virdo": "ssd_jax.virdo",
    "nearest": "ssd_jax.nearest",
}
EXPORTS = ("PRESETS", "fit", "load", "reconstruct", "render", "estimate")
FRAME_HALF_WIDTH = 1.0  # the data's normalised frame is [-FRAME_HALF_WIDTH, FRAME_HALF_WIDTH]^3
CONTACT_MARGIN = 0.05  # normalised units a contact may reach past the box of the training contacts


@dataclasses.dataclass(frozen=True)
class TrainedModel:
    """A trained method: its parameters and the facts the tables report."""

    method: str  # a REGISTRY name
    params: Any  # the parameter pytree
    config: Any  # the resolved config dataclass of the method
    num_params: int  # trainable parameters in all (every part, codes included)
    train_seconds: float  # wall time of training, summed over resumed sessions
    epochs: int  # epochs trained (for VIRDO: pretraining + main)
    out_dir: str  # where its checkpoints and logs are
    extras: Any = None  # what the method's reconstruction needs besides params and config


@dataclasses.dataclass(frozen=True)
class ReconstructionFailure:
    """A scene for which a method produced no usable surface, and why."""

    object_id: int
    deform_id: int | None
    reason: str


@dataclasses.dataclass(frozen=True)
class SurfacePoints:
    """A reconstruction given as surface points with unit normals instead of a mesh.

    points (N, 3) float32, normals (N, 3) float32. Scored like a mesh: the
    metric draws its fixed number of points from it with its fixed seed.
    """

    points: Any
    normals: Any


class UnknownMethodError(ValueError):
    """A method name that is not in the registry."""


def names() -> tuple[str, ...]:
    """Every registered method, in registry order."""
    return tuple(REGISTRY)


def get(name: str) -> ModuleType:
    """The package of method ``name``, imported on first use and checked against the contract."""
    if name not in REGISTRY:
        raise UnknownMethodError(f"unknown method {name!r}; choose one of {', '.join(REGISTRY)}")
    module = importlib.import_module(REGISTRY[name])
    missing = [export for export in EXPORTS if not hasattr(module, export)]
    if missing:
        raise TypeError(f"method {name!r} ({REGISTRY[name]}) does not export {', '.join(missing)}")
    return module


def finite_or_failure(result, object_id: int, deform_id: int | None):
    """``result`` itself, or a ``ReconstructionFailure`` when it is a mesh or ``SurfacePoints``
    with a non-finite vertex, point or normal (a NaN mesh is never a result)."""
    if isinstance(result, ReconstructionFailure):
        return result
    if isinstance(result, SurfacePoints):
        arrays = {"points": result.points, "normals": result.normals}
    else:
        arrays = {"vertices": result.vertices}
    for name, array in arrays.items():
        bad = int(np.size(array) - np.count_nonzero(np.isfinite(array)))
        if bad:
            return ReconstructionFailure(object_id, deform_id, f"non-finite {name} ({bad} non-finite "
                                         f"coordinates of {np.size(array)})")
    return result


def check_new_object(trained_objects, nominal_scene, deformed_scenes) -> None:
    """Refuses (``DataError``) what is not one new object for an ``adapt``: ``nominal_scene`` must be
    nominal and of an object outside ``trained_objects``, each of ``deformed_scenes`` a deformation of
    the same object."""
    if not nominal_scene.is_nominal:
        raise DataError(f"{nominal_scene.label}: adapt needs the new object's nominal scene first")
    object_id = nominal_scene.object_id
    if object_id in trained_objects:
        raise DataError(f"object {object_id} already has a trained code; adapt is for a new object")
    for scene in deformed_scenes:
        if scene.is_nominal or scene.object_id != object_id:
            raise DataError(f"{scene.label}: the deformed scenes must be object {object_id}'s, not nominal")


def objects_without_training(train, test) -> tuple[int, ...]:
    """The object ids of ``test`` (a Dataset) that no scene of ``train`` shows, sorted: a method
    would answer them from an untrained object code."""
    return tuple(sorted(set(test.object_ids) - set(train.object_ids)))


def _box(points: np.ndarray) -> tuple[list[float], list[float]]:
    return np.min(points, 0).astype(float).tolist(), np.max(points, 0).astype(float).tolist()


def training_range(train) -> dict[str, dict]:
    """What a training set (a Dataset) shows a method of each object, as a JSON document.

    Keyed by the object id as a string; each entry: ``nominal_scenes`` and
    ``deformed_scenes`` (counts), and with deformed scenes ``force_norm``
    [min, max] of |force|, ``force_low`` / ``force_high`` (3,) per-component
    bounds of the forces, ``contact_low`` / ``contact_high`` (3,) the box of
    every contact point. Objects without a training scene are absent.
    """
    ranges = {}
    for object_id in train.object_ids:
        scenes = [s for s in train if s.object_id == object_id]
        deformed = [s for s in scenes if not s.is_nominal]
        entry = {"nominal_scenes": len(scenes) - len(deformed), "deformed_scenes": len(deformed)}
        if deformed:
            forces = np.stack([s.force for s in deformed]).astype(np.float64)
            norms = np.linalg.norm(forces, axis=1)
            entry["force_norm"] = [float(norms.min()), float(norms.max())]
            entry["force_low"], entry["force_high"] = _box(forces)
            entry["contact_low"], entry["contact_high"] = _box(np.concatenate([s.contact for s in deformed]))
        ranges[str(object_id)] = entry
    return ranges


def _interval(low: float, high: float) -> str:
    return f"[{low:.4g}, {high:.4g}]"


def _force_warnings(entry: dict, object_id: int, force: np.ndarray) -> list[str]:
    if not np.any(force != 0):
        return [] if entry["nominal_scenes"] else [
            f"object {object_id} had no nominal training scene: its zero-force shape was never seen"]
    if not entry["deformed_scenes"]:
        return [f"object {object_id} had no deformed training scene: any non-zero force is an "
                "extrapolation from its nominal shape"]
    warnings = []
    norm, (low, high) = float(np.linalg.norm(force.astype(np.float64))), entry["force_norm"]
    if not low <= norm <= high:
        warnings.append(f"|force| = {norm:.4g} is outside object {object_id}'s training range "
                        f"{_interval(low, high)} (its {entry['deformed_scenes']} deformed training scenes)")
    outside = [f"{axis} = {value:.4g} not in {_interval(lo, hi)}"
               for axis, value, lo, hi in zip("xyz", force, entry["force_low"], entry["force_high"])
               if not lo <= value <= hi]
    if outside:
        warnings.append(f"force component {', '.join(outside)}: outside object {object_id}'s training forces")
    return warnings


def _contact_warnings(entry: dict, object_id: int, contact: np.ndarray) -> list[str]:
    if "contact_low" not in entry:
        return []
    low = np.asarray(entry["contact_low"]) - CONTACT_MARGIN
    high = np.asarray(entry["contact_high"]) + CONTACT_MARGIN
    reach = float(np.max(np.maximum(low - contact, contact - high)))
    if reach <= 0:
        return []
    box = ", ".join(f"{axis} {_interval(lo, hi)}" for axis, lo, hi in
                    zip("xyz", entry["contact_low"], entry["contact_high"]))
    return [f"contact points reach {reach + CONTACT_MARGIN:.4g} past the box of object {object_id}'s "
            f"training contacts ({box})"]


def extrapolation_warnings(ranges: dict[str, dict], object_id: int, contact: np.ndarray | None,
                           force: np.ndarray) -> list[str]:
    """Where the query (object, contact (C, 3) or None, force (3,)) leaves what training showed of
    the object (``ranges``: ``training_range``'s document), one sentence each; [] inside it.

    A force outside the range of |force| or outside the per-component bounds
    of the object's deformed training scenes, a non-zero force on an object
    trained without deformed scenes, and contact points more than
    CONTACT_MARGIN past the box of its training contacts are named. An object
    absent from ``ranges`` is the caller's to refuse.
    """
    entry = ranges[str(object_id)]
    force = np.asarray(force, np.float64).reshape(3)
    warnings = _force_warnings(entry, object_id, force)
    if contact is not None:
        warnings += _contact_warnings(entry, object_id, np.asarray(contact, np.float64).reshape(-1, 3))
    return warnings


def outside_frame(points: np.ndarray) -> float:
    """How far (max-norm, normalised units) points (N, 3) reach past the data's frame
    [-FRAME_HALF_WIDTH, FRAME_HALF_WIDTH]^3: 0 when all lie inside, inf for a non-finite point."""
    points = np.asarray(points, np.float64)
    if points.size == 0:
        return 0.0
    if not np.all(np.isfinite(points)):
        return float("inf")
    return max(0.0, float(np.max(np.abs(points))) - FRAME_HALF_WIDTH)
