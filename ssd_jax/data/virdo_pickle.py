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

Reading. A pickle can run arbitrary code and can make a small file cost
unbounded memory, time or a crash, so no file is given to ``pickle`` or
``torch.load``. ``ssd_jax.data.restricted_pickle`` interprets the opcodes
itself and builds plain data only; the globals it resolves are the few that
rebuild CPU tensors (``torch._utils._rebuild_tensor_v2``,
``torch.storage._load_from_bytes``, an empty ``collections.OrderedDict``,
``_codecs.encode`` for protocol-2 bytes, numeric numpy dtypes and scalars,
torch's storage types inside torch.save files). Any other global, BUILD
(``__setstate__``) on anything but a numpy dtype, and any opcode that creates
objects is refused with a ``DataError`` naming the file, before anything from
the file runs. Files written by ``torch.save`` (zip or legacy format) and the
legacy stream inside each pickled tensor storage are parsed by this module with
the same interpreter. Limits:

- nesting: at most ``MAX_DEPTH`` (32) containers deep (VIRDO's layout needs 7);
- the stack: at most ``MAX_STACK`` (16,384) values and marks at once. pickle
  adds dict items in batches of ``PICKLE_BATCH`` (1,000) pairs, so while the
  layout's four nested dicts are written each holds at most a batch, its
  mark and itself on the stack (4 x 2,002), and a tensor being rebuilt a few
  more;
- the memo: each entry is charged ``MEMO_ENTRY_WEIGHT`` (64) against the
  expansion limit below; the layout's files memoize a few values per tensor
  and stay far below it;
- expansion: every value, with each memo reference counted as a copy, at most
  ``MAX_EXPANSION`` (4) times the file size plus ``EXPANSION_ALLOWANCE`` (1 MiB);
  the layout's own files reach 1x (2x when ``train`` and ``test`` share scenes);
- sizes: every length field, storage element count and zip record size must fit
  in the bytes the file actually has left;
- tensors: a view of at most ``MAX_TENSOR_DIMS`` (8) dimensions inside its
  storage, no stride 0 on a dimension longer than 1, no two elements in one
  place (dimensions sorted by stride each step over the span of the smaller
  ones), numeric dtypes only, little-endian.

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
import dataclasses
import io
import mmap
import os
import pickle
import reprlib
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from ssd_jax.io import write_atomically
from ssd_jax.data.restricted_pickle import RestrictedUnpickler
from ssd_jax.data.scene import DataError, Dataset, Scene, scene_label

SPLITS = ("train", "test")
NOMINAL_KEY = "nominal"
SUFFIXES = (".pickle", ".pkl")
PICKLE_PROTOCOL = 4  # readable by VIRDO's Python 3.8 environment
TORCH_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # first record of a legacy torch.save file
TORCH_LEGACY_PROTOCOL = 1001  # second record of a legacy torch.save file
INSTALL_HINT = "pip install -e '.[virdo]'"

MAX_DEPTH = 32
PICKLE_BATCH = 1000  # items per APPENDS / SETITEMS as pickle writes them
LAYOUT_DICTS = 4  # data[split][object][deformation][field]
MAX_STACK = 1 << 14  # twice LAYOUT_DICTS * (2 * PICKLE_BATCH + 2): a batch of pairs, its mark and its dict per level
MEMO_ENTRY_WEIGHT = 64
MAX_EXPANSION = 4
EXPANSION_ALLOWANCE = 1 << 20
MAX_TENSOR_DIMS = 8
MAX_LAYOUT_NUMBER = 2**48  # offsets, sizes and strides above this cannot describe a file's storage
STORAGE_DTYPES = {  # torch storage type -> torch dtype name
    "DoubleStorage": "float64", "FloatStorage": "float32", "HalfStorage": "float16",
    "LongStorage": "int64", "IntStorage": "int32", "ShortStorage": "int16",
    "CharStorage": "int8", "ByteStorage": "uint8",
}
NUMPY_SCALAR_MODULES = ("numpy.core.multiarray", "numpy._core.multiarray")
_brief = reprlib.Repr()
_brief.maxstring = _brief.maxother = 60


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


def _is_int(value) -> bool:
    return type(value) is int


def _view_problem(numel: int, offset: int, size: tuple, stride: tuple) -> str | None:
    """Why a (size, stride, offset) view of a storage of ``numel`` elements is refused, or None.

    torch would silently grow the storage for a view that reads past it (an
    allocation the file controls), and a stride-0 or overlapping view repeats
    stored elements (a small file standing for a huge array).
    """
    if len(size) != len(stride):
        return f"with {len(size)} sizes but {len(stride)} strides"
    if len(size) > MAX_TENSOR_DIMS:
        return f"with {len(size)} dimensions (at most {MAX_TENSOR_DIMS})"
    if not all(0 <= v <= MAX_LAYOUT_NUMBER for v in (offset, *size, *stride)):
        return f"with offset {offset} and stride {stride} (negative or beyond any storage)"
    if 0 in size and offset <= numel:
        return None
    span = 0  # last element reached by the dimensions taken so far
    for step, count in sorted((s, n) for n, s in zip(size, stride) if n > 1):
        if step == 0:
            return f"with stride 0 on a dimension of {count} elements (one element repeated)"
        if step <= span:
            return f"with stride {stride}, whose elements overlap"
        span += (count - 1) * step
    if offset + span >= numel:
        return f"with stride {stride} and offset {offset}, outside its storage of {numel} elements"
    return None


@dataclasses.dataclass(frozen=True)
class _StorageType:
    """A torch storage class named in a persistent id, e.g. torch.FloatStorage."""

    name: str
    dtype: Any  # torch.dtype


@dataclasses.dataclass(frozen=True, eq=False)
class _Storage:
    """A tensor's flat storage: ``flat`` (numel,) torch tensor sharing ``data``, bytes from the file."""

    data: bytearray
    flat: Any  # torch.Tensor

    @property
    def numel(self) -> int:
        return self.flat.numel()


class _TensorFileReader:
    """Reads one file (plain pickle, legacy or zip torch.save) into plain data and CPU tensors."""

    def __init__(self, path: Path, torch):
        self._path = path
        self._torch = torch
        self._size = path.stat().st_size
        self._max_weight = MAX_EXPANSION * self._size + EXPANSION_ALLOWANCE
        self._max_memo = self._max_weight // MEMO_ENTRY_WEIGHT
        storage_types = {
            ("torch", name): _StorageType(name, getattr(torch, dtype)) for name, dtype in STORAGE_DTYPES.items()
        }
        data_globals = {
            ("torch._utils", "_rebuild_tensor_v2"): self._rebuild_tensor,
            ("collections", "OrderedDict"): self._empty_ordered_dict,
            ("_codecs", "encode"): self._latin1_bytes,
            ("numpy", "dtype"): self._numeric_dtype,
            **{(module, "scalar"): self._numpy_scalar for module in NUMPY_SCALAR_MODULES},
        }
        self._pickle_globals = {**data_globals, ("torch.storage", "_load_from_bytes"): self._load_storage}
        self._torch_save_globals = {**data_globals, **storage_types}
        self._storage_stream_globals = storage_types

    def refusal(self, what: str) -> DataError:
        return _refusal(self._path, what)

    def read(self) -> Any:
        """The file's data, tensors rebuilt on the CPU."""
        if self._size == 0:
            raise DataError(f"{self._path}: empty file (0 bytes), not a pickle")
        if zipfile.is_zipfile(self._path):
            return self._read_zip()
        with open(self._path, "rb") as file, mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as stream:
            data = self._unpickle(stream, self._pickle_globals)
            if _is_int(data) and data == TORCH_LEGACY_MAGIC:
                data = self._read_legacy(stream, self._size, self._torch_save_globals)
            if stream.tell() != self._size:
                raise DataError(f"{self._path}: {self._size - stream.tell()} bytes after the end of the pickle")
        return data

    def _unpickle(self, stream: io.BytesIO | mmap.mmap, table: dict, persistent_load=None) -> Any:
        def find_global(module: str, name: str):
            if (module, name) not in table:
                raise self.refusal(f"global '{module}.{name}'")
            return table[(module, name)]

        return RestrictedUnpickler(
            self._path, find_global, self.refusal, MAX_DEPTH, self._max_weight, MAX_STACK, self._max_memo,
            persistent_load=persistent_load, build=self._build_dtype,
        ).load(stream)

    # torch.save formats
    def _storage_pid(self, pid, length: int) -> tuple[_StorageType, str, int]:
        """(type, key, numel) of a persistent id ('storage', type, key, location, numel[, None])."""
        well_formed = (
            type(pid) is tuple
            and len(pid) == length
            and pid[0] == "storage"
            and isinstance(pid[1], _StorageType)
            and type(pid[2]) is str
            and type(pid[3]) is str
            and _is_int(pid[4])
            and 0 <= pid[4] <= MAX_LAYOUT_NUMBER
            and pid[5:] in ((), (None,))
        )
        if not well_formed:
            raise self.refusal(f"a persistent id {_brief.repr(pid)}")
        return pid[1], pid[2], pid[4]

    def _allocate(self, storage_type: _StorageType, numel: int) -> _Storage:
        data = bytearray(numel * storage_type.dtype.itemsize)
        flat = self._torch.frombuffer(data, dtype=storage_type.dtype) if numel else self._torch.empty(
            0, dtype=storage_type.dtype
        )
        return _Storage(data, flat)

    def _read_legacy(self, stream: io.BytesIO | mmap.mmap, end: int, table: dict) -> Any:
        """The object of a legacy torch.save stream (``end`` bytes) whose magic-number record was just read.

        Records: protocol, system info, the object (storages as persistent ids),
        the storage keys, then per key an int64 element count and the raw elements.
        """
        protocol = self._unpickle(stream, {})
        if not _is_int(protocol) or protocol != TORCH_LEGACY_PROTOCOL:
            raise DataError(f"{self._path}: legacy torch.save protocol {_brief.repr(protocol)}, "
                            f"expected {TORCH_LEGACY_PROTOCOL}")
        system = self._unpickle(stream, {})
        if not isinstance(system, dict) or system.get("little_endian") is not True:
            raise DataError(f"{self._path}: a torch.save stream that is not little-endian")
        storages: dict[str, _Storage] = {}

        def persistent_load(pid):
            storage_type, key, numel = self._storage_pid(pid, 6)
            if key not in storages:
                declared = sum(len(s.data) + 8 for s in storages.values()) + numel * storage_type.dtype.itemsize
                if declared > end - stream.tell():
                    raise DataError(
                        f"{self._path}: storage '{key}' declares {numel} elements, more than the "
                        f"{end - stream.tell()} bytes left in the stream hold"
                    )
                storages[key] = self._allocate(storage_type, numel)
            storage = storages[key]
            if storage.flat.dtype != storage_type.dtype or storage.numel != numel:
                raise DataError(f"{self._path}: storage '{key}' declared twice with different types or sizes")
            return storage, len(storage.data)

        value = self._unpickle(stream, table, persistent_load)
        keys = self._unpickle(stream, {})
        if not (isinstance(keys, list) and all(type(k) is str for k in keys)
                and len(keys) == len(storages) and set(keys) == set(storages)):
            raise DataError(f"{self._path}: storage keys {_brief.repr(keys)} do not match the "
                            f"{len(storages)} storages the stream uses")
        for key in keys:
            storage = storages[key]
            numel = int.from_bytes(self._read_exactly(stream, 8), "little", signed=True)
            if numel != storage.numel:
                raise DataError(f"{self._path}: storage '{key}' holds {numel} elements, declared {storage.numel}")
            storage.data[:] = self._read_exactly(stream, len(storage.data))
        return value

    def _read_exactly(self, stream: io.BytesIO | mmap.mmap, count: int) -> bytes:
        data = stream.read(count)
        if len(data) != count:
            raise DataError(f"{self._path}: not a readable pickle (a storage ends {count - len(data)} bytes "
                            f"early, at byte {stream.tell()})")
        return data

    def _record(self, archive: zipfile.ZipFile, name: str) -> tuple[zipfile.ZipInfo, io.BytesIO]:
        """A zip record and its content; its declared size must fit in the file."""
        try:
            info = archive.getinfo(name)
        except KeyError:
            raise DataError(f"{self._path}: torch.save archive has no record '{name}'") from None
        declared = max(info.file_size, info.compress_size)  # zipfile reads up to the packed size at once
        if declared > self._size:
            raise DataError(f"{self._path}: zip record '{name}' declares {declared} bytes, "
                            f"more than the file's {self._size}")
        return info, io.BytesIO(archive.read(info))

    def _read_zip(self) -> Any:
        """A zip torch.save file: '<name>/data.pkl' with storages in '<name>/data/<key>'."""
        with zipfile.ZipFile(self._path) as archive:
            records = [n for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
            if len(records) != 1:
                raise DataError(f"{self._path}: a torch.save archive holds one '<name>/data.pkl', "
                                f"found {len(records)}")
            prefix = records[0][: -len("data.pkl")]
            if prefix + "byteorder" in archive.namelist():
                _, stream = self._record(archive, prefix + "byteorder")
                if stream.getvalue() != b"little":
                    raise DataError(f"{self._path}: a torch.save archive that is not little-endian")
            storages: dict[str, _Storage] = {}

            def persistent_load(pid):
                storage_type, key, numel = self._storage_pid(pid, 5)
                if key not in storages:
                    info, stream = self._record(archive, f"{prefix}data/{key}")
                    unpacked = sum(len(s.data) for s in storages.values()) + info.file_size
                    if unpacked > self._max_weight:
                        raise DataError(f"{self._path}: storage records unpack to more than {self._max_weight} "
                                        f"bytes, the limit for this file")
                    if info.file_size != numel * storage_type.dtype.itemsize:
                        raise DataError(
                            f"{self._path}: zip record '{info.filename}' holds {info.file_size} bytes, "
                            f"its storage declares {numel} {storage_type.name} elements"
                        )
                    storages[key] = self._allocate(storage_type, numel)
                    storages[key].data[:] = stream.getbuffer()
                storage = storages[key]
                if storage.flat.dtype != storage_type.dtype or storage.numel != numel:
                    raise DataError(f"{self._path}: storage '{key}' declared twice with different types or sizes")
                return storage, len(storage.data)

            info, stream = self._record(archive, records[0])
            data = self._unpickle(stream, self._torch_save_globals, persistent_load)
            if stream.tell() != info.file_size:
                raise DataError(f"{self._path}: {info.file_size - stream.tell()} bytes after the end of '{records[0]}'")
        return data

    # the globals a file may call
    def _load_storage(self, data) -> _Storage:
        """torch.storage._load_from_bytes: a storage from its nested legacy torch.save stream."""
        if type(data) is not bytes:
            raise self.refusal(f"a tensor storage of type {type(data).__name__}")
        stream = io.BytesIO(data)
        magic = self._unpickle(stream, {})
        if not _is_int(magic) or magic != TORCH_LEGACY_MAGIC:
            raise self.refusal("a tensor storage that is not a torch.save stream")
        storage = self._read_legacy(stream, len(data), self._storage_stream_globals)
        if not isinstance(storage, _Storage) or stream.tell() != len(data):
            raise self.refusal("a tensor storage stream holding more than one storage")
        return storage

    def _rebuild_tensor(self, storage, offset, size, stride, requires_grad, hooks, metadata=None):
        """torch._utils._rebuild_tensor_v2 for a plain tensor: no hooks, no metadata, a checked view."""
        plain = (
            isinstance(storage, _Storage)
            and _is_int(offset)
            and all(type(v) is tuple and all(_is_int(i) for i in v) for v in (size, stride))
            and type(requires_grad) is bool
            and isinstance(hooks, dict) and not hooks
            and not metadata
        )
        if not plain:
            raise self.refusal("a tensor with hooks, metadata or malformed layout")
        problem = _view_problem(storage.numel, offset, size, stride)
        if problem:
            raise self.refusal(f"a tensor of size {size} {problem}")
        return self._torch.as_strided(storage.flat, size, stride, offset)

    def _empty_ordered_dict(self, *args):
        """collections.OrderedDict() as torch pickles a tensor's (empty) backward hooks."""
        if args:
            raise self.refusal("collections.OrderedDict with arguments")
        return dict()

    def _latin1_bytes(self, text, encoding="utf-8"):
        """_codecs.encode as protocol 2 uses it for bytes: (str, 'latin1') -> bytes."""
        if type(text) is not str or encoding != "latin1":
            raise self.refusal(f"_codecs.encode with encoding {_brief.repr(encoding)}")
        return codecs.encode(text, "latin1")

    def _numeric_dtype(self, name, align=False, copy=False):
        if type(name) is not str or len(name) > 4:
            raise self.refusal(f"numpy dtype {_brief.repr(name)}")
        dtype = np.dtype(name)
        if dtype.kind not in "biuf":
            raise self.refusal(f"numpy dtype {dtype}")
        return dtype

    def _build_dtype(self, value, state):
        """BUILD on a numpy dtype (its byte order); refused on anything else, tensors included."""
        numeric_state = type(state) is tuple and len(state) in (8, 9) and state[2:5] == (None, None, None)
        if not isinstance(value, np.dtype) or not numeric_state or state[1] not in ("<", ">", "=", "|"):
            raise self.refusal(f"BUILD (__setstate__) on a {type(value).__name__}")
        return value.newbyteorder(state[1]) if state[1] in "<>" else value

    def _numpy_scalar(self, dtype, data):
        if not isinstance(dtype, np.dtype) or type(data) is not bytes or len(data) != dtype.itemsize:
            raise self.refusal("a non-numeric numpy scalar")
        return np.frombuffer(data, dtype=dtype, count=1)[0]


def _read_pickle(path: Path, torch) -> Any:
    """The file's data; refuses any global beyond tensors and plain containers, and oversized content."""
    try:
        return _TensorFileReader(path, torch).read()
    except DataError:
        raise
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except Exception as error:  # noqa: BLE001 - malformed streams raise many kinds of error
        raise DataError(
            f"{path}: not a readable pickle ({type(error).__name__}: {_brief.repr(str(error))})"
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
        raise DataError(f"{where}: field 'scale' must be a number, got {_brief.repr(value)}") from None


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
                f"{path}: train: object key {_brief.repr(object_id)} must be an int mapping to a dict"
            )
        for deform_key in scenes:
            if deform_key != NOMINAL_KEY and (
                isinstance(deform_key, bool) or not isinstance(deform_key, int)
            ):
                raise DataError(
                    f"{path}: train, object {object_id}: deformation key {_brief.repr(deform_key)} must be "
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
        return f"a dict with keys {_brief.repr(list(value)[:5])}"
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
