"""What every reconstruction method (SSD, VIRDO) gives the shared harness.

Each method package (``ssd_jax.ssd``, ``ssd_jax.virdo``) exports

    fit(train: Dataset, out_dir: Path, preset: str = "cpu", seed: int = 0,
        fresh: bool = False, progress: bool = True) -> TrainedModel
    reconstruct(model: TrainedModel, scenes: Sequence[Scene])
        -> list[trimesh.Trimesh | ReconstructionFailure]

``fit`` trains on ``train`` (resuming or reusing a checkpoint found in
``out_dir`` unless ``fresh``); ``reconstruct`` renders one mesh per scene from
the scene's object id, contact points and force only (never its ground
truth). A scene the method cannot reconstruct yields a
``ReconstructionFailure`` with the reason, so that the harness counts it
instead of dropping it.
"""

from __future__ import annotations

import dataclasses
from typing import Any


@dataclasses.dataclass(frozen=True)
class TrainedModel:
    """A trained method: its parameters and the facts the tables report."""

    method: str  # "ssd" or "virdo"
    params: Any  # the parameter pytree
    config: Any  # the resolved config dataclass of the method
    num_params: int  # trainable parameters in all (every part, codes included)
    train_seconds: float  # wall time of training, summed over resumed sessions
    epochs: int  # epochs trained (for VIRDO: pretraining + main)
    out_dir: str  # where its checkpoints and logs are


@dataclasses.dataclass(frozen=True)
class ReconstructionFailure:
    """A scene for which a method produced no usable surface, and why."""

    object_id: int
    deform_id: int | None
    reason: str
