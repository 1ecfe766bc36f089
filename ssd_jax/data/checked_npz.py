"""Reading ``.npz`` files this program wrote, trusting nothing in them: the datasets and a run's own files.

The zip is read by this module (not ``np.load``), each array's npy header
before its data, so a small, damaged or hostile file can neither exhaust
memory nor load as different data. Every refusal is a ``DataError`` whose
message starts with the file and names the entry or field:

- entries: each one the caller allows (by name), none twice, packed in no
  more bytes than the file has;
- sizes: the entries' declared unpacked sizes total at most ``max_bytes``
  (default ``MAX_UNPACKED_BYTES``, 1 GiB), and beyond ``RATIO_FREE_BYTES``
  (64 MiB) at most ``MAX_UNPACK_RATIO`` (20) times the file's size: float
  data packs ~1.2x, a zip bomb hundreds of times. Nothing is unpacked before
  these totals pass;
- each array: its npy header's dtype among the kinds asked for (never
  complex, object or structured), its declared size within the limit and
  equal to what its entry holds.

``read_arrays`` reads a whole file of named arrays against an ``ArraySpec``
per field (dtype kinds, shape with named dimensions shared between fields,
finite floats, a minimum for integers):

    arrays = read_arrays(path, {"ids": ArraySpec(INTEGER, ("n",), minimum=0),
                                "points": ArraySpec(REAL, ("n", None, 3))})
    patches = read_arrays(path, {}, pattern=(OBJECT_ID_NAME, ArraySpec(REAL, (None, 3))))

``NpzArchive`` is the lower level the dataset reader (``ssd_jax.data.npz``) uses.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
import struct
import zipfile
import zlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np

from ssd_jax.data.scene import DataError

MAX_UNPACKED_BYTES = 1 << 30
MAX_UNPACK_RATIO = 20
RATIO_FREE_BYTES = 64 << 20
INTEGER, REAL, BOOL, TEXT = "iu", "iuf", "b", "U"
KIND_NAMES = {INTEGER: "an integer", REAL: "real numbers", BOOL: "booleans", TEXT: "unicode text"}
OBJECT_ID_NAME = re.compile(r"0|[1-9][0-9]{0,17}")  # a non-negative int64 written as an entry name
NPY_VERSIONS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0,
                (3, 0): np.lib.format.read_array_header_2_0}
# what a damaged zip or npy stream raises inside zipfile, zlib and numpy's header parser
READ_ERRORS = (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error, NotImplementedError,
               RuntimeError, OverflowError, struct.error)


def check_sizes(infos: Mapping[str, zipfile.ZipInfo], path: Path, file_size: int, max_bytes: int) -> None:
    """Refuses entries packed in more bytes than the file has, or unpacking past the limits."""
    for info in infos.values():
        if info.compress_size > file_size:  # zipfile reads up to the packed size at once
            raise DataError(f"{path}: entry '{info.filename}' declares {info.compress_size} packed bytes, "
                            f"more than the file's {file_size}")
    unpacked = sum(info.file_size for info in infos.values())
    if unpacked > max_bytes:
        raise DataError(f"{path}: unpacks to {unpacked} bytes, more than the loader's limit of "
                        f"{max_bytes} ({max_bytes / 2**30:.3g} GiB)")
    if unpacked > max(RATIO_FREE_BYTES, MAX_UNPACK_RATIO * file_size):
        raise DataError(f"{path}: unpacks to {unpacked} bytes from {file_size}, more than "
                        f"{MAX_UNPACK_RATIO} times its size (a zip bomb?)")


def _fill(stream, buffer: memoryview, where: str) -> None:
    """Reads exactly ``len(buffer)`` bytes from ``stream`` into ``buffer``."""
    filled = 0
    while filled < len(buffer):
        got = stream.readinto(buffer[filled:])
        if not got:
            raise DataError(f"{where}: entry ends {len(buffer) - filled} bytes early")
        filled += got


def read_array(archive: zipfile.ZipFile, info: zipfile.ZipInfo, where: str, kinds: str,
               max_bytes: int = MAX_UNPACKED_BYTES) -> np.ndarray:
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
        if declared > max_bytes:
            raise DataError(f"{where} declares shape {shape} of {dtype}, {declared} bytes, more than the "
                            f"loader's limit of {max_bytes}")
        if declared != held:
            raise DataError(f"{where} declares shape {shape} of {dtype} ({declared} bytes), "
                            f"but its entry holds {held} bytes")
        array = np.empty(shape[::-1] if fortran_order else shape, dtype)
        if declared:
            _fill(stream, memoryview(array.reshape(-1).view(np.uint8)), where)
    return array.T if fortran_order else array


class NpzArchive:
    """An open .npz whose entries passed the name, duplicate and size checks; reads fields by name.

    Args:
      archive: the open zip.
      path: the file, for messages.
      file_size: its size in bytes.
      allowed: field name (entry name without '.npy') -> whether the layout has it.
      layout: what the layout is, for the message on an entry it lacks ("the dataset layout").
      max_bytes: the most bytes the entries may unpack to.
    """

    def __init__(self, archive: zipfile.ZipFile, path: Path, file_size: int, allowed: Callable[[str], bool],
                 layout: str, max_bytes: int = MAX_UNPACKED_BYTES):
        self._archive = archive
        self._path = path
        self._max_bytes = max_bytes
        self._entries: dict[str, zipfile.ZipInfo] = {}
        for info in archive.infolist():
            key = info.filename.removesuffix(".npy")
            if key == info.filename or not allowed(key):
                raise DataError(f"{path}: unexpected entry '{info.filename}' (not part of {layout})")
            if key in self._entries:
                raise DataError(f"{path}: entry '{info.filename}' appears twice")
            self._entries[key] = info
        check_sizes(self._entries, path, file_size, max_bytes)

    @property
    def keys(self) -> tuple[str, ...]:
        """The field names, in the archive's order."""
        return tuple(self._entries)

    def has(self, key: str) -> bool:
        return key in self._entries

    def array(self, key: str, kinds: str) -> np.ndarray:
        """Field ``key``'s array, its dtype among ``kinds``."""
        if key not in self._entries:
            raise DataError(f"{self._path}: missing field '{key}'")
        where = f"{self._path}: field '{key}'"
        try:
            return read_array(self._archive, self._entries[key], where, kinds, self._max_bytes)
        except DataError:
            raise
        except READ_ERRORS as error:
            raise DataError(f"{where}: corrupt entry ({type(error).__name__}: {error})") from None

    def scalar(self, key: str, kinds: str) -> int | float:
        """Field ``key`` as a Python number; refused unless 0-d."""
        array = self.array(key, kinds)
        if array.shape != ():
            raise DataError(f"{self._path}: field '{key}' has shape {array.shape}, expected ()")
        return array.item()


@contextlib.contextmanager
def open_npz(path: Path, allowed: Callable[[str], bool], layout: str, max_bytes: int = MAX_UNPACKED_BYTES,
             kind: str = ".npz file") -> Iterator[NpzArchive]:
    """The checked archive of ``path``; a missing, empty or unreadable file is a DataError naming it
    (unreadable: 'not a readable {kind}')."""
    try:
        file_size = path.stat().st_size
        if file_size == 0:
            raise DataError(f"{path}: empty file (0 bytes), not a .npz archive")
        with zipfile.ZipFile(path) as zipped:
            yield NpzArchive(zipped, path, file_size, allowed, layout, max_bytes)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except DataError:
        raise
    except READ_ERRORS as error:
        raise DataError(f"{path}: not a readable {kind} ({type(error).__name__}: {error})") from None


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """What one array of a file must be.

    kinds: the dtype kinds allowed, ``INTEGER``, ``REAL``, ``BOOL`` or ``TEXT``.
    shape: one entry per dimension: an int (that length), None (any length) or a name ('n'): the
      same length in every field of the file using that name.
    minimum: for integers, the smallest value allowed.
    """

    kinds: str
    shape: tuple[int | str | None, ...]
    minimum: int | None = None


def _shape_text(shape: tuple[int | str | None, ...], lengths: Mapping[str, int]) -> str:
    """'(n=4, N, 3)': a named length with the value the file's earlier fields gave it, N for any."""
    def dimension(n) -> str:
        if isinstance(n, str):
            return f"{n}={lengths[n]}" if n in lengths else n
        return "N" if n is None else str(n)

    return "(" + ", ".join(dimension(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"


def check_shape(array: np.ndarray, spec: ArraySpec, where: str, lengths: dict[str, int]) -> None:
    """Refuses a shape other than ``spec.shape``; a named length first seen here is bound in ``lengths``."""
    expected = _shape_text(spec.shape, lengths)
    if array.ndim == len(spec.shape):
        for got, want in zip(array.shape, spec.shape):
            if isinstance(want, str):
                lengths.setdefault(want, got)
    wanted = tuple(lengths.get(n) if isinstance(n, str) else n for n in spec.shape)
    if array.ndim != len(wanted) or any(w is not None and g != w for g, w in zip(array.shape, wanted)):
        raise DataError(f"{where} has shape {array.shape}, expected {expected}")


def check_values(array: np.ndarray, spec: ArraySpec, where: str) -> None:
    """Refuses NaN/inf floats and integers below ``spec.minimum``."""
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        bad = int(array.size - np.count_nonzero(np.isfinite(array)))
        raise DataError(f"{where} holds {bad} NaN/inf value(s)")
    if spec.minimum is not None and array.dtype.kind in "iu" and array.size and array.min() < spec.minimum:
        raise DataError(f"{where} holds {int(array.min())}, expected values >= {spec.minimum}")


def _spec_of(name: str, fields: Mapping[str, ArraySpec],
             pattern: tuple[re.Pattern, ArraySpec] | None) -> ArraySpec | None:
    if name in fields:
        return fields[name]
    if pattern is not None and pattern[0].fullmatch(name):
        return pattern[1]
    return None


def _layout_text(fields: Mapping[str, ArraySpec], pattern: tuple[re.Pattern, ArraySpec] | None) -> str:
    names = [f"'{name}'" for name in fields] + ([f"names matching '{pattern[0].pattern}'"] if pattern else [])
    return "the file's layout: " + ", ".join(names)


def read_arrays(path: str | os.PathLike, fields: Mapping[str, ArraySpec], *,
                pattern: tuple[re.Pattern, ArraySpec] | None = None, max_bytes: int = MAX_UNPACKED_BYTES,
                kind: str = ".npz file") -> dict[str, np.ndarray]:
    """Every array of an .npz, each checked against its spec; refused with a DataError naming the file
    and field (module docstring).

    Args:
      path: the file.
      fields: the arrays the file must hold, by name.
      pattern: (name pattern, spec) of further arrays it may hold (an object id per entry, say).
      max_bytes: the most bytes the file may unpack to.
      kind: what the file is, for the message on one that is not a zip ('not a readable scene record').

    Returns:
      name -> array, in the file's order.
    """
    path = Path(path)
    lengths: dict[str, int] = {}
    arrays: dict[str, np.ndarray] = {}
    allowed = lambda name: _spec_of(name, fields, pattern) is not None  # noqa: E731
    with open_npz(path, allowed, _layout_text(fields, pattern), max_bytes, kind) as archive:
        missing = [name for name in fields if not archive.has(name)]
        if missing:
            raise DataError(f"{path}: field(s) {', '.join(missing)} missing")
        for name in archive.keys:
            spec, where = _spec_of(name, fields, pattern), f"{path}: field '{name}'"
            array = archive.array(name, spec.kinds)
            check_shape(array, spec, where, lengths)
            check_values(array, spec, where)
            arrays[name] = array
    return arrays
