"""Writing files the project owns: atomic writes, JSON documents and markdown tables; reading JSON back.

An existing file is either left as it was (the write failed or was
interrupted) or replaced whole; it is never half-written. A new file gets the
ordinary permissions of a newly created file (0666 minus the umask), not the
private 0600 of a temporary file.

    write_atomically(path, lambda stream: stream.write(b"..."))
    write_json(document, path)        # indented, strict JSON (NaN refused), atomic
    write_text(text, path)            # atomic
    read_json(path)                   # the document; ValueError naming the file if it is not JSON
                                      # or nests deeper than the parser follows
    markdown_table(header, rows)      # GitHub-flavoured; floats to 4 significant digits
    export_mesh(mesh, path)           # binary PLY, marked as this program's; written_by_export_mesh(path)
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO


def _default_file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def write_atomically(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> Path:
    """Calls ``write(stream)`` on a temporary file, then renames it to ``path``; returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, _default_file_mode())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def write_text(text: str, path: str | os.PathLike) -> Path:
    """Writes ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    return write_atomically(path, lambda stream: stream.write(text.encode()))


def write_json(document: Any, path: str | os.PathLike, sort_keys: bool = False) -> Path:
    """Writes ``document`` as indented strict JSON (a NaN or inf raises ValueError), atomically."""
    text = json.dumps(document, indent=2, allow_nan=False, sort_keys=sort_keys) + "\n"
    return write_text(text, path)


def read_json(path: str | os.PathLike) -> Any:
    """The JSON document in ``path``; ValueError naming the file, line and column when it is not
    valid UTF-8 JSON (a hand-edited record, say) or cannot be parsed (nested deeper than Python's
    parser follows, a number too long), OSError when it cannot be read."""
    path = Path(path)
    data = path.read_bytes()
    try:
        return json.loads(data.decode("utf-8"))
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error.msg} at line {error.lineno}, "
                         f"column {error.colno})") from None
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: not valid JSON (not UTF-8 text: {error.reason} at byte "
                         f"{error.start})") from None
    except RecursionError:
        raise ValueError(f"{path}: not a readable JSON record (arrays or objects nested deeper than the "
                         f"parser's limit of about {sys.getrecursionlimit()} levels)") from None
    except ValueError as error:  # e.g. an integer of more digits than int() converts
        raise ValueError(f"{path}: not a readable JSON record ({error})") from None


def format_cell(value: Any) -> str:
    """A table cell: floats to 4 significant digits, anything else as ``str``."""
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def markdown_table(header: list[str], rows: list[list[Any]]) -> str:
    """A GitHub-flavoured markdown table ending in a newline."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(format_cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


PLY_MARK = b"comment written by ssd_jax\n"  # the header line by which export_mesh's files are known
PLY_HEADER_BYTES = 4096  # how much of a file written_by_export_mesh reads


def export_mesh(mesh, path: str | os.PathLike) -> Path:
    """Writes a ``trimesh.Trimesh`` (or point cloud) as binary PLY with ``PLY_MARK`` in its header,
    atomically; returns the path."""
    magic, format_line, body = mesh.export(file_type="ply").split(b"\n", 2)
    data = b"\n".join((magic, format_line, PLY_MARK + body))
    return write_atomically(path, lambda stream: stream.write(data))


def written_by_export_mesh(path: str | os.PathLike) -> bool:
    """Whether the file at ``path`` is a PLY whose header holds ``PLY_MARK`` (one ``export_mesh`` wrote)."""
    with open(path, "rb") as stream:
        head = stream.read(PLY_HEADER_BYTES)
    return head.startswith(b"ply\n") and PLY_MARK in head.split(b"end_header", 1)[0]
