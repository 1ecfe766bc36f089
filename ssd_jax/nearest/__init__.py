"""The ``nearest`` baseline: a lookup of the nearest training scene, which learns nothing.

For each scene it returns the ground-truth surface of the training scene of the same object nearest
in (reaction force, contact centroid), by the rule its config names (``ssd_jax.retrieval.FeatureRule``,
chosen on validation scenes); a nominal scene, or an object without deformed training scenes, gets
its nominal training scene. Its state estimate is the training scene whose surface best fits the
observed points, the measured force breaking near-ties (``ssd_jax.retrieval.best_fit``). It has no
parameters and no training. Shown beside SSD and VIRDO in every table: a method that truly learns
the deformation must beat it.

Modules: ``config`` (what is kept, the rule), ``train`` (the records on disk), ``reconstruct`` (the
lookup), ``estimate`` (the records' surface that best fits a partial point cloud).
"""

from __future__ import annotations

from pathlib import Path

from ssd_jax.data import Dataset
from ssd_jax.methods import TrainedModel
from ssd_jax.nearest import config as configs
from ssd_jax.nearest.config import NearestConfig
from ssd_jax.nearest.estimate import STRATEGIES as ESTIMATE_STRATEGIES
from ssd_jax.nearest.estimate import estimate
from ssd_jax.nearest.reconstruct import reconstruct, render
from ssd_jax.nearest.train import fit_records, load_run

PRESETS = tuple(configs.PRESETS)


def fit(train: Dataset, out_dir: str | Path, preset: str | NearestConfig = "cpu", seed: int = 0,
        fresh: bool = False, progress: bool = True, devices: int | None = None) -> TrainedModel:
    """Builds the lookup's records of ``train`` in ``out_dir`` (always anew: it takes a second)."""
    del fresh, progress, devices  # nothing to resume or show progress of, no training to split among devices
    config = preset if isinstance(preset, NearestConfig) else configs.preset(preset, seed=seed)
    return fit_records(train, out_dir, config)


def load(run_dir: str | Path) -> TrainedModel:
    """The records written by ``fit``."""
    return load_run(run_dir)


__all__ = ["ESTIMATE_STRATEGIES", "PRESETS", "NearestConfig", "configs", "estimate", "fit", "load",
           "reconstruct", "render"]
