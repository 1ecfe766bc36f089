"""The lookup's "training": the training scenes' records (``ssd_jax.retrieval``), written to the run.

``fit`` keeps ``surface_points`` points of every training scene's ground-truth surface (drawn with
the config's seed) with their normals, its force and its contact points. It has no parameters and
takes no optimisation; it is rebuilt on every call (about a second). The run directory holds
``config.json`` and the records' file (``retrieval.RECORDS_FILE``); it is locked while they are
written, and a directory holding another method's run (checkpoints, or a ``config.json`` without a
``nearest`` section) is refused, never overwritten.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from ssd_jax import retrieval, training
from ssd_jax.data import DataError, Dataset
from ssd_jax.methods import TrainedModel
from ssd_jax.nearest.config import NearestConfig
from ssd_jax.retrieval import SceneRecords
from ssd_jax.io import read_json, write_json

CONFIG_FILE = "config.json"


def trained_model(records: SceneRecords, config: NearestConfig, seconds: float, out_dir: Path) -> TrainedModel:
    """The contract's view of the records: no parameters, no epochs."""
    return TrainedModel(method="nearest", params={}, config=config, num_params=0, train_seconds=seconds,
                        epochs=0, out_dir=str(out_dir), extras=records)


def check_not_another_run(out_dir: Path) -> None:
    """Refuses a directory that holds another method's run: checkpoints, or a ``config.json``
    that is not the lookup's."""
    config_path = out_dir / CONFIG_FILE
    if training.checkpoint_steps(out_dir):
        raise training.RunMismatchError(f"{out_dir} holds a trained run (checkpoints); choose another directory")
    if config_path.exists() and "nearest" not in training.load_saved_config(out_dir):
        raise training.RunMismatchError(
            f"{config_path}: another method's run (no 'nearest' section); choose another directory"
        )


def fit_records(train: Dataset, out_dir: str | Path, config: NearestConfig) -> TrainedModel:
    """Builds and writes the records of ``train`` into ``out_dir``."""
    if not isinstance(train, Dataset) or len(train) == 0:
        raise DataError("training set has no scenes")
    out_dir = Path(out_dir)
    with training.run_dir_lock(out_dir):
        check_not_another_run(out_dir)
        started = time.perf_counter()
        records = retrieval.build_records(train, config.surface_points, config.seed)
        seconds = time.perf_counter() - started
        retrieval.save_records(records, out_dir / retrieval.RECORDS_FILE)
        write_json({"nearest": dataclasses.asdict(config), "num_scenes": len(train), "build_seconds": seconds},
                   out_dir / CONFIG_FILE)
    return trained_model(records, config, seconds, out_dir)


def load_run(out_dir: str | Path) -> TrainedModel:
    """A run written by ``fit_records``."""
    out_dir = Path(out_dir)
    record = read_json(out_dir / CONFIG_FILE)
    config = NearestConfig(**record["nearest"])
    return trained_model(retrieval.load_records(out_dir / retrieval.RECORDS_FILE), config,
                         float(record["build_seconds"]), out_dir)
