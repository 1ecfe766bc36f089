"""The native dataset file: one ``.npz`` per dataset, no pickle, exact round trip.

Layout (every entry a plain numpy array):

    format_version      ()      int, FORMAT_VERSION
    object_names        (n,)    unicode, may be empty
    num_scenes          ()      int
    scene{i}/object_id  ()      int
    scene{i}/deform_id  ()      int, -1 for a nominal scene
    scene{i}/scale      ()      float64
    scene{i}/<field>    ...     float32, one entry per ARRAY_FIELDS name

``save`` writes to a temporary file beside the target and renames it into
place, so an existing file is never left half-written.

Reading checks the file against this layout before it trusts it, and reads the
zip itself (not ``np.load``), so a small or careless file can neither exhaust
memory nor load as different data:

- the entries' declared unpacked sizes total at most ``MAX_UNPACKED_BYTES``
  (1 GiB; the simulator's ``paper`` preset, 150 scenes, unpacks to 171 MB from
  a 144 MB file), and beyond ``RATIO_FREE_BYTES`` (64 MiB) at most
  ``MAX_UNPACK_RATIO`` (20) times the file's size: float data packs ~1.2x, a
  zip bomb hundreds of times;
- each array's npy header is read before its data: the size it declares must
  be within the limit and equal to what its entry holds; its dtype must be
  real numbers (integers for ids and counts, text for ``object_names``), never
  complex, object or structured;
- every entry is one of the layout's, none twice, packed in no more bytes
  than the file has, and the scene entries are
  exactly ``scene0`` to ``scene{num_scenes - 1}``;
- ids and counts are 0-d integers, ``object_id`` at least 0, ``deform_id`` at least -1.
"""

from __future__ import annotations

import math
import os
import re
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ssd_jax.io import write_atomically
from ssd_jax.data.scene import ARRAY_FIELDS, DataError, Dataset, Scene

FORMAT_VERSION = 1
MAX_UNPACKED_BYTES = 1 << 30
MAX_UNPACK_RATIO = 20
RATIO_FREE_BYTES = 64 << 20
TOP_FIELDS = ("format_version", "object_names", "num_scenes")
SCENE_FIELDS = ("object_id", "deform_id", "scale") + ARRAY_FIELDS
SCENE_ENTRY = re.compile(r"scene(0|[1-9][0-9]*)/(\w+)")
INTEGER, REAL, TEXT = "iu", "iuf", "U"
KIND_NAMES = {INTEGER: "an integer", REAL: "real numbers", TEXT: "unicode text"}
NPY_VERSIONS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0,
                (3, 0): np.lib.format.read_array_header_2_0}
# what a damaged zip or npy stream raises inside zipfile, zlib and numpy's header parser
READ_ERRORS = (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error, NotImplementedError,
               RuntimeError, OverflowError, struct.error)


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


def _entries(archive: zipfile.ZipFile, path: Path, file_size: int) -> dict[str, zipfile.ZipInfo]:
    """The archive's entries by field name ('scene3/points'), checked against the layout and the size limits."""
    entries: dict[str, zipfile.ZipInfo] = {}
    for info in archive.infolist():
        key = info.filename.removesuffix(".npy")
        scene = SCENE_ENTRY.fullmatch(key)
        if key == info.filename or not (key in TOP_FIELDS or (scene and scene[2] in SCENE_FIELDS)):
            raise DataError(f"{path}: unexpected entry '{info.filename}' (not part of the dataset layout)")
        if key in entries:
            raise DataError(f"{path}: entry '{info.filename}' appears twice")
        if info.compress_size > file_size:  # zipfile reads up to the packed size at once
            raise DataError(f"{path}: entry '{info.filename}' declares {info.compress_size} packed bytes, "
                            f"more than the file's {file_size}")
        entries[key] = info
    unpacked = sum(info.file_size for info in entries.values())
    if unpacked > MAX_UNPACKED_BYTES:
        raise DataError(f"{path}: unpacks to {unpacked} bytes, more than the loader's limit of "
                        f"{MAX_UNPACKED_BYTES} (1 GiB)")
    if unpacked > max(RATIO_FREE_BYTES, MAX_UNPACK_RATIO * file_size):
        raise DataError(f"{path}: unpacks to {unpacked} bytes from {file_size}, more than "
                        f"{MAX_UNPACK_RATIO} times its size (a zip bomb?)")
    return entries


def _fill(stream, buffer: memoryview, where: str) -> None:
    """Reads exactly ``len(buffer)`` bytes from ``stream`` into ``buffer``."""
    filled = 0
    while filled < len(buffer):
        got = stream.readinto(buffer[filled:])
        if not got:
            raise DataError(f"{where}: entry ends {len(buffer) - filled} bytes early")
        filled += got


def _read_array(archive: zipfile.ZipFile, info: zipfile.ZipInfo, where: str, kinds: str) -> np.ndarray:
    """One entry's array, its npy header checked (dtype among ``kinds``, declared size) before its data."""
    with archive.open(info) as stream:
        version = np.lib.format.read_magic(stream)
        if version not in NPY_VERSIONS:
            raise DataError(f"{where}: npy format version {version}, this reader knows {sorted(NPY_VERSIONS)}")
        shape, fortran_order, dtype = NPY_VERSIONS[version](stream)
        if dtype.kind not in kinds or dtype.itemsize == 0:
            raise DataError(f"{where} has dtype {dtype}, expected {KIND_NAMES[kinds]}")
        if any(n < 0 for n in shape):
            raise DataError(f"{where}: npy header declares shape {shape}")
        declared = math.prod(shape) * dtype.itemsize
        held = info.file_size - stream.tell()
        if declared > MAX_UNPACKED_BYTES:
            raise DataError(f"{where} declares shape {shape} of {dtype}, {declared} bytes, more than the "
                            f"loader's limit of {MAX_UNPACKED_BYTES}")
        if declared != held:
            raise DataError(f"{where} declares shape {shape} of {dtype} ({declared} bytes), "
                            f"but its entry holds {held} bytes")
        array = np.empty(shape[::-1] if fortran_order else shape, dtype)
        if declared:
            _fill(stream, memoryview(array.reshape(-1).view(np.uint8)), where)
    return array.T if fortran_order else array


class _Archive:
    """An open .npz whose entries passed ``_entries``; reads fields by name with errors naming them."""

    def __init__(self, archive: zipfile.ZipFile, path: Path, file_size: int):
        self._archive = archive
        self._path = path
        self._entries = _entries(archive, path, file_size)

    @property
    def scene_indices(self) -> set[int]:
        return {int(SCENE_ENTRY.fullmatch(key)[1]) for key in self._entries if key.startswith("scene")}

    def has(self, key: str) -> bool:
        return key in self._entries

    def array(self, key: str, kinds: str) -> np.ndarray:
        if key not in self._entries:
            raise DataError(f"{self._path}: missing field '{key}'")
        where = f"{self._path}: field '{key}'"
        try:
            return _read_array(self._archive, self._entries[key], where, kinds)
        except DataError:
            raise
        except READ_ERRORS as error:
            raise DataError(f"{where}: corrupt entry ({type(error).__name__}: {error})") from None

    def scalar(self, key: str, kinds: str) -> int | float:
        array = self.array(key, kinds)
        if array.shape != ():
            raise DataError(f"{self._path}: field '{key}' has shape {array.shape}, expected ()")
        return array.item()


def _scene(archive: _Archive, index: int, path: Path) -> Scene:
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


def _dataset(archive: _Archive, path: Path) -> Dataset:
    version = archive.scalar("format_version", INTEGER)
    if version != FORMAT_VERSION:
        raise DataError(f"{path}: format_version {version}, this reader knows {FORMAT_VERSION}")
    names = archive.array("object_names", TEXT)
    if names.ndim != 1:
        raise DataError(f"{path}: field 'object_names' has shape {names.shape}, expected (n,)")
    num_scenes = archive.scalar("num_scenes", INTEGER)
    indices = archive.scene_indices
    if num_scenes < 0 or any(index >= num_scenes for index in indices):
        raise DataError(f"{path}: field 'num_scenes' is {num_scenes}, but the file holds "
                        f"{len(indices)} scenes, scene0 to scene{max(indices, default=-1)}")
    for index in range(num_scenes):
        missing = [f for f in SCENE_FIELDS if not archive.has(f"scene{index}/{f}")]
        if missing:
            raise DataError(f"{path}: missing field 'scene{index}/{missing[0]}'")
    scenes = tuple(_scene(archive, index, path) for index in range(num_scenes))
    try:
        return Dataset(scenes, tuple(str(n) for n in names))
    except DataError as error:
        raise DataError(f"{path}: {error}") from None


def load_npz(path: str | os.PathLike) -> Dataset:
    """Reads a dataset written by ``save_npz``; errors name the file, scene and field (module docstring)."""
    path = Path(path)
    try:
        file_size = path.stat().st_size
        if file_size == 0:
            raise DataError(f"{path}: empty file (0 bytes), not a .npz archive")
        with zipfile.ZipFile(path) as zipped:
            return _dataset(_Archive(zipped, path, file_size), path)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except DataError:
        raise
    except READ_ERRORS as error:
        raise DataError(f"{path}: not a readable .npz file ({type(error).__name__}: {error})") from None
