"""Safe reader and interoperable writer for VIRDO's dataset pickle.

Layout (DESIGN.md, "VIRDO pickle layout"; VIRDO's public dataset readme)::

    data['train' | 'test'][object_idx]['nominal' | deform_idx] = {
        'coords':   tensor (1, M, 3)   query points, on- and off-surface
        'normals':  tensor (1, M, 3)
        'gt':       tensor (1, M, k)   signed distance in column 0, 0 = on-surface
        'scale':    float
        'contact':  tensor (1, Mc, 3)  deformed scenes only
        'reaction': tensor (1, 3)      deformed scenes only
    }

``train`` and ``test`` hold the same scenes with different query points.

Reading. A pickle can run arbitrary code, so the file is read by a restricted
``pickle.Unpickler`` whose ``find_class`` resolves only the few globals that
rebuild CPU torch tensors (``torch._utils._rebuild_tensor_v2``,
``torch.storage._load_from_bytes``, ``collections.OrderedDict``,
``_codecs.encode`` for protocol-2 bytes, numpy scalars); every other global is
refused with a ``DataError`` naming the file and the global, before anything
from the file runs. Each tensor's storage is a nested legacy ``torch.save``
stream; torch's own ``_load_from_bytes`` opens it with ``weights_only=False``,
so it is replaced by a loader that uses torch's restricted
(``weights_only=True``) unpickler. Files written by ``torch.save`` (zip or
legacy) are likewise read with ``torch.load(weights_only=True)`` only.

The layout has no closest points and no separate evaluation cloud, so both are
derived from the on-surface query points (sdf == 0): ``surface`` is the
on-surface points, ``closest`` of each query point is its nearest on-surface
point (on-surface points are their own closest point). This approximates the
true closest surface point of an off-surface query by the nearest sample.

Writing follows the dtypes VIRDO's own training code accepts: ``coords``
float32, ``contact`` float64, the rest float64, ``gt`` as (1, M, 1). ``test``
is the same scenes as ``train`` (the native format keeps one query set), and
``surface``/``closest`` are not stored (the layout has no place for them).

Reading and writing tensors needs torch: ``pip install -e '.[virdo]'``.
"""

from __future__ import annotations

import codecs
import collections
import io
import os
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from ssd_jax.io import write_atomically
from ssd_jax.data.scene import DataError, Dataset, Scene, scene_label

SPLITS = ("train", "test")
NOMINAL_KEY = "nominal"
SUFFIXES = (".pickle", ".pkl")
PICKLE_PROTOCOL = 4  # readable by VIRDO's Python 3.8 environment
TORCH_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # first record of a legacy torch.save file
INSTALL_HINT = "pip install -e '.[virdo]'"


def _import_torch(path: Path):
    """The torch module, or a DataError that says how to install it."""
    try:
        import torch
    except ImportError:
        raise DataError(
            f"{path}: VIRDO pickles hold torch tensors; install the virdo extra: {INSTALL_HINT}"
        ) from None
    return torch


def _refusal(path: Path, what: str) -> DataError:
    return DataError(
        f"{path}: refused to unpickle {what}; a VIRDO pickle may only hold torch tensors, "
        "numbers, strings and plain containers (nothing from the file was run)"
    )


class _TensorOnlyUnpickler(pickle.Unpickler):
    """An unpickler that resolves only the globals needed to rebuild CPU torch tensors."""

    def __init__(self, stream, path: Path, torch):
        super().__init__(stream)
        self._path = path
        self._torch = torch
        self._allowed = {
            ("torch._utils", "_rebuild_tensor_v2"): self._rebuild_tensor,
            ("torch.storage", "_load_from_bytes"): self._load_storage,
            ("collections", "OrderedDict"): collections.OrderedDict,
            ("_codecs", "encode"): self._latin1_bytes,
            ("numpy", "dtype"): self._numeric_dtype,
            ("numpy.core.multiarray", "scalar"): self._numpy_scalar,
            ("numpy._core.multiarray", "scalar"): self._numpy_scalar,
        }

    def find_class(self, module: str, name: str):
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise _refusal(self._path, f"global '{module}.{name}'") from None

    def persistent_load(self, pid):
        raise _refusal(self._path, f"persistent id {pid!r}")

    def _load_storage(self, data: bytes):
        """Opens a tensor's nested legacy torch.save stream with torch's restricted unpickler."""
        if not isinstance(data, bytes):
            raise _refusal(self._path, f"a tensor storage of type {type(data).__name__}")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # TypedStorage deprecation
                storage = self._torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
        except pickle.UnpicklingError as error:
            raise _refusal(self._path, f"a tensor storage ({error})") from None
        if not isinstance(storage, self._torch.storage.TypedStorage):
            raise _refusal(self._path, f"a tensor storage that is a {type(storage).__name__}")
        return storage

    def _rebuild_tensor(self, storage, offset, size, stride, requires_grad, hooks, metadata=None):
        """torch._utils._rebuild_tensor_v2 for a plain tensor: no hooks, no metadata."""
        torch = self._torch
        plain = (
            isinstance(storage, torch.storage.TypedStorage)
            and isinstance(offset, int)
            and all(
                isinstance(v, tuple) and all(isinstance(i, int) for i in v) for v in (size, stride)
            )
            and not hooks
            and not metadata
        )
        if not plain:
            raise _refusal(self._path, "a tensor with hooks, metadata or malformed layout")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # TypedStorage deprecation
            if not _fits_storage(storage.size(), offset, size, stride):
                raise _refusal(self._path, f"a tensor of size {size} outside its storage")
            return torch._utils._rebuild_tensor(storage, offset, size, stride)

    def _latin1_bytes(self, text, encoding="utf-8"):
        """_codecs.encode as protocol 2 uses it for bytes: (str, 'latin1') -> bytes."""
        if not isinstance(text, str) or encoding != "latin1":
            raise _refusal(self._path, f"_codecs.encode with encoding {encoding!r}")
        return codecs.encode(text, "latin1")

    def _numeric_dtype(self, name, align=False, copy=False):
        dtype = np.dtype(name)
        if dtype.kind not in "biuf":
            raise _refusal(self._path, f"numpy dtype {dtype}")
        return dtype

    def _numpy_scalar(self, dtype, data: bytes):
        if (
            not isinstance(dtype, np.dtype)
            or dtype.kind not in "biuf"
            or not isinstance(data, bytes)
        ):
            raise _refusal(self._path, "a non-numeric numpy scalar")
        return np.frombuffer(data, dtype=dtype, count=1)[0]


def _fits_storage(storage_size: int, offset: int, size: tuple, stride: tuple) -> bool:
    """Whether a (size, stride, offset) view reads only inside a storage of ``storage_size``.

    torch would silently grow the storage instead, an allocation the file controls.
    """
    if len(size) != len(stride) or offset < 0 or min(size + stride, default=0) < 0:
        return False
    if 0 in size:
        return True
    return offset + sum((n - 1) * s for n, s in zip(size, stride)) < storage_size


NUMERIC_DTYPE_CODES = "?bhilqBHILQefd"  # bool, signed and unsigned ints, floats


def _numpy_scalar_function():
    """The function numpy scalars pickle through (numpy._core in numpy 2, numpy.core before)."""
    try:
        from numpy._core.multiarray import scalar
    except ImportError:
        from numpy.core.multiarray import scalar
    return scalar


def _torch_load(path: Path, torch) -> Any:
    """A torch.save file, read with torch's restricted unpickler (plus numeric numpy scalars)."""
    numpy_scalars = [_numpy_scalar_function(), np.dtype]
    numpy_scalars += [type(np.dtype(code)) for code in NUMERIC_DTYPE_CODES]
    try:
        with torch.serialization.safe_globals(numpy_scalars):
            return torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as error:
        raise _refusal(path, f"content of a torch.save file ({error})") from None


def _read_pickle(path: Path, torch) -> Any:
    """The unpickled object; refuses any global beyond tensors and plain containers."""
    try:
        if zipfile.is_zipfile(path):
            return _torch_load(path, torch)
        with open(path, "rb") as stream:
            data = _TensorOnlyUnpickler(stream, path, torch).load()
        if isinstance(data, int) and data == TORCH_LEGACY_MAGIC:
            return _torch_load(path, torch)
        return data
    except DataError:
        raise
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except Exception as error:  # noqa: BLE001 - malformed streams raise many kinds of error
        raise DataError(
            f"{path}: not a readable pickle ({type(error).__name__}: {error})"
        ) from None


def _to_numpy(value, torch) -> np.ndarray | None:
    """A tensor or array as numpy, or None for anything else."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    return None


def _field(entry: dict, name: str, where: str, torch, columns: int | None) -> np.ndarray:
    """Field ``name`` of a scene entry as (N, columns), from (1, N, c), (N, c), (1, N) or (N,).

    ``columns=None`` keeps the first column only and returns (N,).
    """
    if name not in entry:
        raise DataError(f"{where}: missing field '{name}'")
    array = _to_numpy(entry[name], torch)
    if array is None:
        raise DataError(f"{where}: field '{name}' is a {type(entry[name]).__name__}, not a tensor")
    if array.ndim == 3 and array.shape[0] == 1:
        array = array[0]
    elif array.ndim == 2 and array.shape[0] == 1 and columns is None:
        array = array[0][:, None]
    elif array.ndim == 1 and columns is None:
        array = array[:, None]
    if (
        array.ndim != 2
        or (columns is not None and array.shape[1] != columns)
        or array.shape[1] == 0
    ):
        expected = "(1, N, k)" if columns is None else f"(1, N, {columns})"
        raise DataError(
            f"{where}: field '{name}' has shape {tuple(array.shape)}, expected {expected}"
        )
    return array[:, 0] if columns is None else array


def _force(entry: dict, where: str, torch) -> np.ndarray:
    if "reaction" not in entry:
        raise DataError(f"{where}: missing field 'reaction'")
    array = _to_numpy(entry["reaction"], torch)
    if array is None or array.size != 3:
        shape = None if array is None else tuple(array.shape)
        raise DataError(f"{where}: field 'reaction' has shape {shape}, expected (1, 3)")
    return array.reshape(3)


def _scale(entry: dict, where: str, torch) -> float:
    if "scale" not in entry:
        raise DataError(f"{where}: missing field 'scale'")
    value = entry["scale"]
    array = _to_numpy(value, torch)
    try:
        return float(value if array is None else array.reshape(()))
    except (TypeError, ValueError):
        raise DataError(f"{where}: field 'scale' must be a number, got {value!r}") from None


def derive_closest(points: np.ndarray, on_surface: np.ndarray) -> np.ndarray:
    """(M, 3) nearest on-surface point of every query point; on-surface points map to themselves.

    Args:
      points: (M, 3) float query points.
      on_surface: (M,) bool, True where a point is on the surface; at least one.
    """
    surface = points[on_surface]
    _, index = cKDTree(surface).query(points, k=1)
    closest = surface[index]
    closest[on_surface] = surface
    return closest


def _scene(object_id: int, deform_key, entries: list[tuple[str, dict]], path: Path, torch) -> Scene:
    """One Scene from the entries of this scene in each read split (query points concatenated)."""
    deform_id = None if deform_key == NOMINAL_KEY else deform_key
    label = scene_label(object_id, deform_id)
    points, sdf, normals = [], [], []
    for split, entry in entries:
        where = f"{path}: {split}, {label}"
        if not isinstance(entry, dict):
            raise DataError(f"{where}: expected a dict of fields, got a {type(entry).__name__}")
        points.append(_field(entry, "coords", where, torch, 3))
        sdf.append(_field(entry, "gt", where, torch, None))
        normals.append(_field(entry, "normals", where, torch, 3))
        if len(sdf[-1]) != len(points[-1]) or len(normals[-1]) != len(points[-1]):
            raise DataError(
                f"{where}: fields 'coords', 'gt', 'normals' have "
                f"{len(points[-1])}, {len(sdf[-1])}, {len(normals[-1])} points"
            )
    first_split, first = entries[0]
    where = f"{path}: {first_split}, {label}"
    points = np.concatenate(points).astype(np.float32)
    sdf = np.concatenate(sdf).astype(np.float32)
    if not np.all(np.isfinite(points)):
        raise DataError(f"{where}: field 'coords' holds NaN/inf values")
    on_surface = sdf == 0.0
    if not np.any(on_surface):
        raise DataError(f"{where}: field 'gt' has no on-surface points (gt == 0)")
    if deform_id is None:
        contact, force = np.zeros((0, 3), np.float32), np.zeros(3, np.float32)
    else:
        contact = _field(first, "contact", where, torch, 3)
        force = _force(first, where, torch)
    scale = _scale(first, where, torch)
    try:
        return Scene(
            object_id=object_id,
            deform_id=deform_id,
            points=points,
            sdf=sdf,
            normals=np.concatenate(normals),
            closest=derive_closest(points, on_surface),
            surface=points[on_surface],
            contact=contact,
            force=force,
            scale=scale,
        )
    except DataError as error:
        raise DataError(f"{path}: {first_split}, {error}") from None


def load_virdo(path: str | os.PathLike, include_test: bool = False) -> Dataset:
    """Reads a VIRDO pickle into a Dataset, refusing any content beyond tensors and containers.

    Args:
      path: a ``.pickle``/``.pkl`` file in VIRDO's layout.
      include_test: also read the ``test`` query points and append them to each
        scene's ``train`` query points (same scenes, more queries).

    Returns:
      a Dataset, scenes ordered by object index then nominal first then
      deformation index, with ``closest`` and ``surface`` derived from the
      on-surface points.
    """
    path = Path(path)
    torch = _import_torch(path)
    data = _read_pickle(path, torch)
    splits = SPLITS if include_test else SPLITS[:1]
    if not isinstance(data, dict) or any(split not in data for split in splits):
        raise DataError(f"{path}: expected a dict with keys {list(splits)}, got {_describe(data)}")
    for split in splits:
        if not isinstance(data[split], dict):
            raise DataError(
                f"{path}: '{split}' is a {type(data[split]).__name__}, not a dict of objects"
            )
    keys = []
    for object_id, scenes in data["train"].items():
        if (
            isinstance(object_id, bool)
            or not isinstance(object_id, int)
            or not isinstance(scenes, dict)
        ):
            raise DataError(
                f"{path}: train: object key {object_id!r} must be an int mapping to a dict"
            )
        for deform_key in scenes:
            if deform_key != NOMINAL_KEY and (
                isinstance(deform_key, bool) or not isinstance(deform_key, int)
            ):
                raise DataError(
                    f"{path}: train, object {object_id}: deformation key {deform_key!r} must be "
                    f"an int or '{NOMINAL_KEY}'"
                )
            keys.append((object_id, deform_key))
    keys.sort(key=lambda k: (k[0], k[1] != NOMINAL_KEY, 0 if k[1] == NOMINAL_KEY else k[1]))
    scenes = []
    for object_id, deform_key in tqdm(keys, desc=f"reading {path.name}", leave=False):
        entries = []
        for split in splits:
            objects = data[split].get(object_id)
            entry = objects.get(deform_key) if isinstance(objects, dict) else None
            if entry is None:
                label = scene_label(object_id, None if deform_key == NOMINAL_KEY else deform_key)
                raise DataError(f"{path}: {split}: missing scene {label}")
            entries.append((split, entry))
        scenes.append(_scene(object_id, deform_key, entries, path, torch))
    try:
        return Dataset(tuple(scenes))
    except DataError as error:
        raise DataError(f"{path}: {error}") from None


def _describe(value) -> str:
    if isinstance(value, dict):
        return f"a dict with keys {list(value)[:5]}"
    return f"a {type(value).__name__}"


def _scene_entry(scene: Scene, torch) -> dict:
    """One scene in VIRDO's layout with the dtypes its training code accepts."""
    entry = {
        "coords": torch.from_numpy(scene.points[None].astype(np.float32)),
        "normals": torch.from_numpy(scene.normals[None].astype(np.float64)),
        "gt": torch.from_numpy(scene.sdf[None, :, None].astype(np.float64)),
        "scale": float(scene.scale),
    }
    if not scene.is_nominal:
        entry["contact"] = torch.from_numpy(scene.contact[None].astype(np.float64))
        entry["reaction"] = torch.from_numpy(scene.force[None].astype(np.float64))
    return entry


def save_virdo(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Writes ``dataset`` in VIRDO's layout atomically (temp file + rename); returns the path.

    ``train`` and ``test`` are the same scenes. ``surface``, ``closest`` and
    ``object_names`` are not stored (the layout has no place for them).
    """
    path = Path(path)
    if path.suffix not in SUFFIXES:
        raise DataError(f"{path}: a VIRDO pickle needs a '.pickle' or '.pkl' file name")
    torch = _import_torch(path)
    objects: dict[int, dict] = {}
    for scene in dataset.scenes:
        key = NOMINAL_KEY if scene.is_nominal else scene.deform_id
        objects.setdefault(scene.object_id, {})[key] = _scene_entry(scene, torch)
    data = {"train": objects, "test": objects}
    return write_atomically(
        path, lambda stream: pickle.dump(data, stream, protocol=PICKLE_PROTOCOL)
    )
