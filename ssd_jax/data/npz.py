"""The native dataset file: one ``.npz`` per dataset, no pickle, exact round trip.

Layout (every entry a plain numpy array, read with ``allow_pickle=False``):

    format_version      ()      int, FORMAT_VERSION
    object_names        (n,)    unicode, may be empty
    num_scenes          ()      int
    scene{i}/object_id  ()      int
    scene{i}/deform_id  ()      int, -1 for a nominal scene
    scene{i}/scale      ()      float64
    scene{i}/<field>    ...     float32, one entry per ARRAY_FIELDS name

``save`` writes to a temporary file beside the target and renames it into
place, so an existing file is never left half-written.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from ssd_jax.io import write_atomically
from ssd_jax.data.scene import ARRAY_FIELDS, DataError, Dataset, Scene

FORMAT_VERSION = 1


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
    for index, scene in enumerate(dataset.scenes):
        prefix = f"scene{index}/"
        entries[prefix + "object_id"] = np.asarray(scene.object_id)
        entries[prefix + "deform_id"] = np.asarray(-1 if scene.deform_id is None else scene.deform_id)
        entries[prefix + "scale"] = np.asarray(scene.scale, dtype=np.float64)
        for field in ARRAY_FIELDS:
            entries[prefix + field] = getattr(scene, field)
    return write_atomically(path, lambda stream: np.savez_compressed(stream, **entries))


def _entry(archive, path: Path, key: str) -> np.ndarray:
    if key not in archive.files:
        raise DataError(f"{path}: missing field '{key}'")
    return archive[key]


def load_npz(path: str | os.PathLike) -> Dataset:
    """Reads a dataset written by ``save_npz``; errors name the file, scene and field."""
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except (ValueError, OSError, zipfile.BadZipFile) as error:
        raise DataError(f"{path}: not a readable .npz file ({error})") from None
    with archive:
        try:
            version = int(_entry(archive, path, "format_version"))
            if version != FORMAT_VERSION:
                raise DataError(
                    f"{path}: format_version {version}, this reader knows {FORMAT_VERSION}"
                )
            names = tuple(str(n) for n in _entry(archive, path, "object_names"))
            scenes = []
            for index in range(int(_entry(archive, path, "num_scenes"))):
                prefix = f"scene{index}/"
                deform_id = int(_entry(archive, path, prefix + "deform_id"))
                fields = {f: _entry(archive, path, prefix + f) for f in ARRAY_FIELDS}
                scenes.append(
                    Scene(
                        object_id=int(_entry(archive, path, prefix + "object_id")),
                        deform_id=None if deform_id < 0 else deform_id,
                        scale=float(_entry(archive, path, prefix + "scale")),
                        **fields,
                    )
                )
            return Dataset(tuple(scenes), names)
        except DataError as error:
            message = str(error)
            raise DataError(message if message.startswith(str(path)) else f"{path}: {message}") from None
        except (ValueError, zipfile.BadZipFile, OSError) as error:
            raise DataError(f"{path}: corrupt entry ({error})") from None
