"""One fingerprint of a dataset's content, for every record that must know which data it was made from.

A run is resumed only on the data it started with (``ssd_jax.ssd.train``,
``ssd_jax.virdo.train``), and a run folder records the data it was trained on
(``ssd_jax.run_folder``): each compares this fingerprint.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Iterable

import numpy as np

from ssd_jax.data.scene import Scene


def data_fingerprint(scenes: Iterable[Scene]) -> str:
    """16 hex digits of the SHA-256 of every scene's fields (ids, arrays with their shapes and dtypes,
    scale), in order: the data's content, whatever file format or zip timestamps hold it."""
    digest = hashlib.sha256()
    for scene in scenes:
        for field in dataclasses.fields(scene):
            value = getattr(scene, field.name)
            if isinstance(value, np.ndarray):
                digest.update(f"{field.name}{value.shape}{value.dtype}".encode())
                digest.update(np.ascontiguousarray(value).tobytes())
            else:
                digest.update(f"{field.name}={value!r}".encode())
    return digest.hexdigest()[:16]
