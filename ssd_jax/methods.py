"""The method contract and the registry: what every reconstruction method gives the harness.

A method is one package under ``ssd_jax/`` (``config``, ``model``, ``loss``,
``train``, ``reconstruct`` modules) registered below by name. The package
exports

    PRESETS: tuple[str, ...]                    training budgets it knows ("paper", "cpu", "smoke")
    fit(train: Dataset, out_dir, preset="cpu", seed=0, fresh=False, progress=True)
        -> TrainedModel                         trains, or resumes / reuses a run in out_dir
    load(run_dir) -> TrainedModel               a finished run, read back without its data
    reconstruct(model, scenes) -> list[mesh | ReconstructionFailure]
                                                one result per scene, from the scene's object
                                                id, contact points and force only
    render(model, object_id, contact, force) -> mesh | ReconstructionFailure
                                                one shape; contact (C, 3) or None (the
                                                object's nominal contact), force (3,)

A scene the method cannot reconstruct yields a ``ReconstructionFailure``
with the reason, so that the harness counts it instead of dropping it.
Adding a method is one package and one line in ``REGISTRY``.
"""

from __future__ import annotations

import dataclasses
import importlib
from types import ModuleType
from typing import Any

REGISTRY = {
    "ssd": "ssd_jax.ssd",
    "virdo": "ssd_jax.virdo",
    "nearest": "ssd_jax.nearest",
}
EXPORTS = ("PRESETS", "fit", "load", "reconstruct", "render")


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
