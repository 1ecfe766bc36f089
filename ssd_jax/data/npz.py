"""The native dataset file: one ``.npz`` per dataset, no pickle, exact round trip.

Layout (every entry a plain numpy array):

    format_version      ()      int, FORMAT_VERSION
    object_names        (n,)    unicode, may be empty
    object_offsets      (n, 3)  float64, metres: where each object's normalised origin lies
                                (``Dataset.object_offsets``); only where the dataset records them,
                                so files without them, older ones included, keep the first layout
    num_scenes          ()      int
    scene{i}/object_id  ()      int
    scene{i}/deform_id  ()      int, -1 for a nominal scene
    scene{i}/scale      ()      float64
    scene{i}/<field>    ...     float32, one entry per ARRAY_FIELDS name

``save`` writes to a temporary file beside the target and renames it into
place, so an existing file is never left half-written.

Reading checks the file against this layout before it trusts it, through
``ssd_jax.data.checked_npz`` (the zip read by this program, each npy header
before its data, sizes capped; see that module), and then:

- every entry is one of the layout's and the scene entries are exactly
  ``scene0`` to ``scene{num_scenes - 1}``;
- ids and counts are 0-d integers, ``object_id`` at least 0, ``deform_id`` at least -1;
- each scene is a valid ``Scene``: its arrays finite, its force finite and at
  most ``ssd_jax.data.scene.MAX_FORCE_NEWTONS`` in magnitude.

The simulator's ``paper`` preset, 150 scenes, unpacks to 171 MB from a 144 MB
file, within the reader's 1 GiB.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ssd_jax.data.checked_npz import (  # noqa: F401 - the limits are part of this format's description
    INTEGER, MAX_UNPACK_RATIO, MAX_UNPACKED_BYTES, RATIO_FREE_BYTES, REAL, TEXT, NpzArchive, open_npz,
)
from ssd_jax.data.scene import ARRAY_FIELDS, DataError, Dataset, Scene
from ssd_jax.io import write_atomically

FORMAT_VERSION = 1
TOP_FIELDS = ("format_version", "object_names", "object_offsets", "num_scenes")
SCENE_FIELDS = ("object_id", "deform_id", "scale") + ARRAY_FIELDS
SCENE_ENTRY = re.compile(r"scene(0|[1-9][0-9]*)/(\w+)")
LAYOUT = "the dataset layout"


def save_npz(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Writes ``dataset`` to ``path`` (.npz) atomically; returns the path."""
    path = Path(path)
    if path.suffix != ".npz":
        raise DataError(f"{path}: the native format needs a '.npz' file name")
    entries: dict[str, np.ndarray] = {
        "format_version": np.asarray(FORMAT_VERSION),
        "object_names": np.asarray(dataset.object_names, dtype=np.str_),
        "num_scenes": np.asarray(len(dataset.scenes)),
    }
    if len(dataset.object_offsets):
        entries["object_offsets"] = dataset.object_offsets
    for index, scene in enumerate(dataset.scenes):
        prefix = f"scene{index}/"
        entries[prefix + "object_id"] = np.asarray(scene.object_id)
        entries[prefix + "deform_id"] = np.asarray(-1 if scene.deform_id is None else scene.deform_id)
        entries[prefix + "scale"] = np.asarray(scene.scale, dtype=np.float64)
        for field in ARRAY_FIELDS:
            entries[prefix + field] = getattr(scene, field)
    return write_atomically(path, lambda stream: np.savez_compressed(stream, **entries))


def in_layout(key: str) -> bool:
    """Whether a field name ('scene3/points') is one of the layout's."""
    scene = SCENE_ENTRY.fullmatch(key)
    return key in TOP_FIELDS or bool(scene and scene[2] in SCENE_FIELDS)


def scene_indices(archive: NpzArchive) -> set[int]:
    """The scene numbers the archive's entries use."""
    return {int(SCENE_ENTRY.fullmatch(key)[1]) for key in archive.keys if key.startswith("scene")}


def _scene(archive: NpzArchive, index: int, path: Path) -> Scene:
    prefix = f"scene{index}/"
    object_id = archive.scalar(prefix + "object_id", INTEGER)
    if object_id < 0:
        raise DataError(f"{path}: field '{prefix}object_id' is {object_id}, expected >= 0")
    deform_id = archive.scalar(prefix + "deform_id", INTEGER)
    if deform_id < -1:
        raise DataError(f"{path}: field '{prefix}deform_id' is {deform_id}, expected -1 (nominal) or >= 0")
    try:
        return Scene(
            object_id=object_id,
            deform_id=None if deform_id == -1 else deform_id,
            scale=archive.scalar(prefix + "scale", REAL),
            **{field: archive.array(prefix + field, REAL) for field in ARRAY_FIELDS},
        )
    except DataError as error:
        message = str(error)
        raise DataError(message if message.startswith(f"{path}: ") else f"{path}: {message}") from None


def _dataset(archive: NpzArchive, path: Path) -> Dataset:
    version = archive.scalar("format_version", INTEGER)
    if version != FORMAT_VERSION:
        raise DataError(f"{path}: format_version {version}, this reader knows {FORMAT_VERSION}")
    names = archive.array("object_names", TEXT)
    if names.ndim != 1:
        raise DataError(f"{path}: field 'object_names' has shape {names.shape}, expected (n,)")
    num_scenes = archive.scalar("num_scenes", INTEGER)
    indices = scene_indices(archive)
    if num_scenes < 0 or any(index >= num_scenes for index in indices):
        raise DataError(f"{path}: field 'num_scenes' is {num_scenes}, but the file holds "
                        f"{len(indices)} scenes, scene0 to scene{max(indices, default=-1)}")
    for index in range(num_scenes):
        missing = [f for f in SCENE_FIELDS if not archive.has(f"scene{index}/{f}")]
        if missing:
            raise DataError(f"{path}: missing field 'scene{index}/{missing[0]}'")
    offsets = archive.array("object_offsets", REAL) if archive.has("object_offsets") else ()
    scenes = tuple(_scene(archive, index, path) for index in range(num_scenes))
    try:
        return Dataset(scenes, tuple(str(n) for n in names), offsets)
    except DataError as error:
        raise DataError(f"{path}: {error}") from None


def load_npz(path: str | os.PathLike) -> Dataset:
    """Reads a dataset written by ``save_npz``; errors name the file, scene and field (module docstring)."""
    path = Path(path)
    with open_npz(path, in_layout, LAYOUT) as archive:
        return _dataset(archive, path)
