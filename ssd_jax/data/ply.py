"""The vertices of a PLY file (a point cloud or a mesh), its header checked against what the file holds.

    vertices = read_ply_vertices("observed.ply")     # (N, 3) float64: x, y, z of each vertex
    columns = read_ply_vertices("scan.ply", ("x", "y", "z", "nx", "ny", "nz"))   # (N, 6): with normals
    header = read_ply_header("scan.ply")              # its elements: a mesh has a non-empty 'face'

Formats: ``ascii``, ``binary_little_endian`` and ``binary_big_endian`` 1.0,
scalar and list properties. Refused with a ``DataError`` naming the file:

- a header that is not PLY, longer than ``MAX_HEADER_BYTES``, or with a line
  this reader does not know;
- no ``vertex`` element, or one without scalar ``x``, ``y``, ``z`` (and the
  other properties asked for) or with a list property;
- element counts the file does not hold: in ascii one line per element, so
  the lines after the header must number the declared elements exactly; in
  binary the vertex records must fit in the bytes after the header, and the
  elements together must fill them: exactly where every record has a fixed
  size or its list is as long as the first record's (a triangle mesh's
  faces), else at least their smallest size (every list empty);
- binary elements with lists before the vertices (their size is unknown
  until read);
- ascii vertex lines that are not one number per property.

Values are not checked here (NaN, scale): the caller decides what a cloud may hold.
"""

from __future__ import annotations

import dataclasses
import io
import os
from pathlib import Path

import numpy as np

from ssd_jax.data.scene import DataError

MAX_HEADER_BYTES = 64 << 10
FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
SCALAR_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
COORDINATES = ("x", "y", "z")


@dataclasses.dataclass(frozen=True)
class Property:
    """One property of an element: a scalar of ``dtype``, or a list (``count_dtype`` then items of ``dtype``)."""

    name: str
    dtype: str
    count_dtype: str | None = None


@dataclasses.dataclass(frozen=True)
class Element:
    """An element of the header: its name, declared count and properties."""

    name: str
    count: int
    properties: tuple[Property, ...]

    @property
    def fixed_size(self) -> bool:
        return all(p.count_dtype is None for p in self.properties)

    def min_record_bytes(self) -> int:
        """Bytes of one record in binary, each list taken as empty."""
        return sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in self.properties)


@dataclasses.dataclass(frozen=True)
class Header:
    """A parsed header: format ('ascii', ...), elements in file order, and the byte where the body starts."""

    format: str
    elements: tuple[Element, ...]
    body_start: int


def _header_lines(data: bytes, path: Path) -> tuple[list[str], int]:
    """The header's lines (without 'ply' and 'end_header') and the byte after 'end_header''s newline."""
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise DataError(f"{path}: not a PLY file (it does not start with 'ply')")
    end = data.find(b"end_header", 0, MAX_HEADER_BYTES)
    newline = data.find(b"\n", end) if end >= 0 else -1
    if newline < 0 or data[end + len(b"end_header"):newline].strip():
        raise DataError(f"{path}: PLY header without 'end_header' in its first {MAX_HEADER_BYTES} bytes")
    try:
        text = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise DataError(f"{path}: PLY header is not ASCII text") from None
    return text.splitlines()[1:], newline + 1


def _property(words: list[str], line: str, path: Path) -> Property:
    if len(words) == 3 and words[1] in SCALAR_TYPES:
        return Property(words[2], SCALAR_TYPES[words[1]])
    if len(words) == 5 and words[1] == "list" and words[2] in SCALAR_TYPES and words[3] in SCALAR_TYPES:
        return Property(words[4], SCALAR_TYPES[words[3]], SCALAR_TYPES[words[2]])
    raise DataError(f"{path}: PLY header line '{line}' is not a property this reader knows")


def _count(text: str, line: str, path: Path) -> int:
    if not text.isdigit():
        raise DataError(f"{path}: PLY header line '{line}' does not declare a count (a whole number)")
    return int(text)


def parse_header(data: bytes, path: Path) -> Header:
    """The header of a PLY file's bytes; refused unless every line is one this reader knows."""
    lines, body_start = _header_lines(data, path)
    file_format, elements = None, []  # elements: [name, count, [properties]]
    for line in lines:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) == 3 and words[1] in FORMATS and words[2] == "1.0":
            file_format = words[1]
        elif words[0] == "element" and len(words) == 3:
            elements.append((words[1], _count(words[2], line, path), []))
        elif words[0] == "property" and elements:
            elements[-1][2].append(_property(words, line, path))
        else:
            raise DataError(f"{path}: PLY header line '{line}' is not one this reader knows")
    if file_format is None:
        raise DataError(f"{path}: PLY header has no 'format ascii|binary_little_endian|binary_big_endian 1.0'")
    return Header(file_format, tuple(Element(n, c, tuple(p)) for n, c, p in elements), body_start)


def vertex_element(header: Header, path: Path) -> tuple[int, Element]:
    """(position among the elements, element) of the vertices; refused unless scalar x, y, z and no lists."""
    found = [(i, e) for i, e in enumerate(header.elements) if e.name == "vertex"]
    if len(found) != 1:
        raise DataError(f"{path}: PLY header declares {len(found)} 'vertex' elements, expected one")
    position, vertex = found[0]
    names = [p.name for p in vertex.properties]
    if not vertex.fixed_size or any(names.count(c) != 1 for c in COORDINATES) or len(set(names)) != len(names):
        raise DataError(f"{path}: PLY vertex properties {names}: expected scalar x, y and z, once each, "
                        "and no lists")
    return position, vertex


def _ascii_vertices(body: bytes, header: Header, position: int, vertex: Element, path: Path,
                    properties: tuple[str, ...]) -> np.ndarray:
    declared = sum(e.count for e in header.elements)
    stripped = body.rstrip()
    held = stripped.count(b"\n") + 1 if stripped else 0
    if held != declared:
        counts = ", ".join(f"{e.count:,} {e.name}" for e in header.elements)
        raise DataError(f"{path}: PLY header declares {counts} ({declared:,} lines), but the file holds "
                        f"{held:,} lines after its header")
    if vertex.count == 0:
        return np.zeros((0, len(properties)))
    columns = [next(i for i, p in enumerate(vertex.properties) if p.name == c) for c in properties]
    skipped = sum(e.count for e in header.elements[:position])
    try:
        rows = np.loadtxt(io.BytesIO(stripped), dtype=np.float64, skiprows=skipped, max_rows=vertex.count,
                          ndmin=2, comments=None)
    except ValueError as error:
        raise DataError(f"{path}: PLY vertex lines are not {len(vertex.properties)} numbers each ({error})") from None
    if rows.shape != (vertex.count, len(vertex.properties)):
        raise DataError(f"{path}: PLY vertex lines hold {rows.shape[1]} numbers each, the header declares "
                        f"{len(vertex.properties)} properties")
    return rows[:, columns]


def _uniform_list_bytes(body: memoryview, start: int, element: Element, order: str) -> int | None:
    """Bytes of a binary block of ``element`` records (scalars, then one list) whose lists all have the
    length of the first one (a triangle mesh's faces), checked on the records the body reaches; None
    where they differ."""
    *scalars, last = element.properties
    if any(p.count_dtype for p in scalars) or last.count_dtype is None:
        return None
    prefix = sum(np.dtype(p.dtype).itemsize for p in scalars)
    count_dtype = np.dtype(order + last.count_dtype)
    if element.count == 0 or start + prefix + count_dtype.itemsize > len(body):
        return 0 if element.count == 0 else None
    length = int(np.frombuffer(body, count_dtype, 1, start + prefix)[0])
    record = prefix + count_dtype.itemsize + length * np.dtype(last.dtype).itemsize
    if length < 0:
        return None
    reached = min(element.count, (len(body) - start - prefix - count_dtype.itemsize) // record + 1)
    counts = np.ndarray((reached,), count_dtype, buffer=body, offset=start + prefix, strides=(record,))
    return element.count * record if np.all(counts == length) else None


def _block_bytes(body: memoryview, start: int, element: Element, order: str) -> tuple[int, bool]:
    """(bytes, exact) of a binary element block at ``start``: exact for fixed-size records and for lists
    of one length, else the least the block can take (every list empty)."""
    if not element.fixed_size:
        uniform = _uniform_list_bytes(body, start, element, order)
        if uniform is not None:
            return uniform, True
    return element.count * element.min_record_bytes(), element.fixed_size


def _binary_vertices(body: memoryview, header: Header, position: int, vertex: Element, path: Path,
                     properties: tuple[str, ...]) -> np.ndarray:
    order = FORMATS[header.format]
    before = header.elements[:position]
    if not all(e.fixed_size for e in before):
        raise DataError(f"{path}: PLY elements with lists before the vertices, which this reader does not read")
    offset = sum(e.count * e.min_record_bytes() for e in before)
    dtype = np.dtype([(p.name, order + p.dtype) for p in vertex.properties])
    end = offset + vertex.count * dtype.itemsize
    if end > len(body):
        raise DataError(f"{path}: PLY header declares {vertex.count:,} vertices ({end:,} bytes with the "
                        f"elements before them), but the file holds {len(body):,} bytes after its header")
    records = np.frombuffer(body, dtype=dtype, count=vertex.count, offset=offset)
    exact = True
    for element in header.elements[position + 1:]:
        size, exact = _block_bytes(body, end, element, order) if exact else (
            element.count * element.min_record_bytes(), False)
        end += size
    if end > len(body) or (exact and end != len(body)):
        counts = ", ".join(f"{e.count:,} {e.name}" for e in header.elements)
        amount = f"{end:,}" if exact else f"at least {end:,}"
        raise DataError(f"{path}: PLY header declares {counts} ({amount} bytes), but the file holds "
                        f"{len(body):,} bytes after its header")
    columns = [records[c].astype(np.float64) for c in properties]
    return np.stack(columns, axis=1).reshape(vertex.count, len(properties))


def _read_bytes(path: Path, size: int = -1) -> bytes:
    """The first ``size`` bytes of a file (all for -1); a DataError naming a missing file."""
    try:
        with open(path, "rb") as stream:
            return stream.read(size)
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None


def read_ply_header(path: str | os.PathLike) -> Header:
    """The header of a PLY file, read from its first ``MAX_HEADER_BYTES`` only (module docstring)."""
    path = Path(path)
    return parse_header(_read_bytes(path, MAX_HEADER_BYTES + 2), path)


def read_ply_vertices(path: str | os.PathLike, properties: tuple[str, ...] = COORDINATES) -> np.ndarray:
    """(N, P) float64 vertex ``properties`` (default x, y, z) of every vertex of a PLY file; a DataError
    naming the file where its header and content disagree or a property is missing (module docstring)."""
    path = Path(path)
    data = _read_bytes(path)
    header = parse_header(data, path)
    position, vertex = vertex_element(header, path)
    missing = [name for name in properties if name not in {p.name for p in vertex.properties}]
    if missing:
        raise DataError(f"{path}: PLY vertices have no property {', '.join(repr(m) for m in missing)} "
                        f"(they have {', '.join(p.name for p in vertex.properties)})")
    if header.format == "ascii":
        return _ascii_vertices(data[header.body_start:], header, position, vertex, path, properties)
    return _binary_vertices(memoryview(data)[header.body_start:], header, position, vertex, path, properties)
