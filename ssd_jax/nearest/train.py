"""The lookup's "training": the training scenes' features and kept surfaces, written to the run.

``fit`` computes each deformed training scene's features, their
standardisation, and keeps ``surface_points`` points of every training
scene's ground-truth surface (drawn with the config's seed) with the normal
of each point's nearest on-surface query point. It has no parameters and
takes no optimisation; it is rebuilt on every call (about a second). The run
directory holds ``config.json`` and ``library.npz``; it is locked while they
are written, and a directory holding another method's run (checkpoints, or a
``config.json`` without a ``nearest`` section) is refused, never overwritten.
"""

from __future__ import annotations

import dataclasses
import io as bytes_io
import json
import time
from pathlib import Path

import numpy as np

from ssd_jax import training
from ssd_jax.data import DataError, Dataset
from ssd_jax.data.kept_surface import kept_rows
from ssd_jax.io import write_atomically, write_json
from ssd_jax.methods import TrainedModel
from ssd_jax.nearest.config import NearestConfig
from ssd_jax.nearest.model import Standardiser, features

CONFIG_FILE = "config.json"
LIBRARY_FILE = "library.npz"


@dataclasses.dataclass(frozen=True)
class Library:
    """The training scenes a lookup can answer with, as arrays.

    object_id (n,) int, deform_id (n,) int (``kept_surface.NOMINAL`` for a nominal scene),
    features (n, 6) raw features (zeros for a nominal scene), surface (n, P, 3)
    and normals (n, P, 3) float32; the standardiser of the deformed rows.
    """

    object_id: np.ndarray
    deform_id: np.ndarray
    features: np.ndarray
    surface: np.ndarray
    normals: np.ndarray
    standardiser: Standardiser


def build_library(train: Dataset, config: NearestConfig) -> Library:
    """The library of every training scene."""
    if not isinstance(train, Dataset) or len(train) == 0:
        raise DataError("training set has no scenes")
    rows = np.array([np.zeros(6) if s.is_nominal else features(s.force, s.contact) for s in train])
    deformed = np.array([not s.is_nominal for s in train])
    return Library(**kept_rows(list(train), config.surface_points, config.seed), features=rows,
                   standardiser=Standardiser.fit(rows[deformed]))


def save_library(library: Library, path: Path) -> None:
    """Writes the library as one npz, atomically."""
    buffer = bytes_io.BytesIO()
    np.savez(buffer, object_id=library.object_id, deform_id=library.deform_id, features=library.features,
             surface=library.surface, normals=library.normals, mean=library.standardiser.mean,
             scale=library.standardiser.scale)
    write_atomically(path, lambda stream: stream.write(buffer.getvalue()))


def load_library(path: Path) -> Library:
    """The library a run wrote."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (the nearest baseline's training scenes)")
    with np.load(path, allow_pickle=False) as stored:
        return Library(stored["object_id"], stored["deform_id"], stored["features"], stored["surface"],
                       stored["normals"], Standardiser(stored["mean"], stored["scale"]))


def trained_model(library: Library, config: NearestConfig, seconds: float, out_dir: Path) -> TrainedModel:
    """The contract's view of a library: no parameters, no epochs."""
    return TrainedModel(method="nearest", params={}, config=config, num_params=0, train_seconds=seconds,
                        epochs=0, out_dir=str(out_dir), extras=library)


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


def fit_library(train: Dataset, out_dir: str | Path, config: NearestConfig) -> TrainedModel:
    """Builds and writes the library of ``train`` into ``out_dir``."""
    out_dir = Path(out_dir)
    with training.run_dir_lock(out_dir):
        check_not_another_run(out_dir)
        started = time.perf_counter()
        library = build_library(train, config)
        seconds = time.perf_counter() - started
        save_library(library, out_dir / LIBRARY_FILE)
        write_json({"nearest": dataclasses.asdict(config), "num_scenes": len(train), "build_seconds": seconds},
                   out_dir / CONFIG_FILE)
    return trained_model(library, config, seconds, out_dir)


def load_run(out_dir: str | Path) -> TrainedModel:
    """A run written by ``fit_library``."""
    out_dir = Path(out_dir)
    record = json.loads((out_dir / CONFIG_FILE).read_text())
    config = NearestConfig(**record["nearest"])
    return trained_model(load_library(out_dir / LIBRARY_FILE), config, float(record["build_seconds"]), out_dir)
