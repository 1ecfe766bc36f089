"""Datasets of objects deformed by contact forces: schema, readers, writers and splits.

``load(path)`` reads the native ``.npz`` or a VIRDO ``.pickle``/``.pkl``;
``save(dataset, path)`` writes ``.npz`` (or, with the ``virdo`` extra, a
VIRDO-layout pickle for ``.pickle``/``.pkl``).
"""

from __future__ import annotations

import os
from pathlib import Path

from ssd_jax.data.npz import load_npz, save_npz
from ssd_jax.data.scene import DataError, Dataset, Scene

VIRDO_SUFFIXES = (".pickle", ".pkl")


def load(path: str | os.PathLike) -> Dataset:
    """Reads a dataset from ``.npz`` or a VIRDO pickle, chosen by the file's suffix."""
    path = Path(path)
    if path.suffix == ".npz":
        return load_npz(path)
    if path.suffix in VIRDO_SUFFIXES:
        from ssd_jax.data.virdo_pickle import load_virdo

        return load_virdo(path)
    raise DataError(f"{path}: unknown dataset format (expected .npz, .pickle or .pkl)")


def save(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Writes a dataset as ``.npz``, or as a VIRDO pickle for ``.pickle``/``.pkl``."""
    path = Path(path)
    if path.suffix in VIRDO_SUFFIXES:
        from ssd_jax.data.virdo_pickle import save_virdo

        return save_virdo(dataset, path)
    return save_npz(dataset, path)


__all__ = ["DataError", "Dataset", "Scene", "load", "save"]
