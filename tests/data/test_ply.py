"""The PLY reader of observed points: the vertices it returns are the ones written, and a header that
declares more than the file holds is refused, naming the file (never read as the rows that happen to be there).
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest

from ssd_jax.data import DataError
from ssd_jax.data.ply import read_ply_header, read_ply_vertices

POINTS = np.array([[0.5, -0.25, 1.0], [-1.0, 0.0, 0.125], [0.0, 0.75, -0.5]])


def ascii_ply(path: Path, vertices: np.ndarray, declared: int | None = None, faces: list[list[int]] = ()) -> Path:
    header = ["ply", "format ascii 1.0", "comment by hand", f"element vertex {declared or len(vertices)}",
              "property float x", "property float y", "property float z"]
    if faces:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    rows = [" ".join(repr(float(v)) for v in row) for row in vertices]
    rows += [" ".join(map(str, [len(face), *face])) for face in faces]
    path.write_text("\n".join(header + ["end_header"] + rows) + "\n")
    return path


def binary_ply(path: Path, vertices: np.ndarray, declared: int | None = None, faces: list[list[int]] = (),
               order: str = "<") -> Path:
    name = {"<": "binary_little_endian", ">": "binary_big_endian"}[order]
    header = ["ply", f"format {name} 1.0", f"element vertex {declared or len(vertices)}",
              "property double x", "property double y", "property double z", "property uchar quality"]
    if faces:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    body = b"".join(struct.pack(order + "dddB", *row, 7) for row in vertices)
    body += b"".join(struct.pack(f"{order}B{len(face)}i", len(face), *face) for face in faces)
    path.write_bytes(("\n".join(header + ["end_header"]) + "\n").encode() + body)
    return path


def assert_refused(path: Path, message: str) -> None:
    with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: {message}") as error:
        read_ply_vertices(path)
    assert "\n" not in str(error.value)


@pytest.mark.parametrize("write", [ascii_ply, binary_ply], ids=["ascii", "binary"])
def test_vertices_are_the_points_written(tmp_path, write):
    vertices = read_ply_vertices(write(tmp_path / "points.ply", POINTS))
    assert vertices.dtype == np.float64 and np.array_equal(vertices, POINTS)


@pytest.mark.parametrize("write", [ascii_ply, binary_ply], ids=["ascii", "binary"])
def test_a_mesh_gives_its_vertices(tmp_path, write):
    path = write(tmp_path / "mesh.ply", POINTS, faces=[[0, 1, 2], [2, 1, 0]])
    assert np.array_equal(read_ply_vertices(path), POINTS)


def test_big_endian_vertices_are_the_points_written(tmp_path):
    path = binary_ply(tmp_path / "big.ply", POINTS, faces=[[0, 1, 2]], order=">")
    assert np.array_equal(read_ply_vertices(path), POINTS)


def test_ascii_header_declaring_5e7_vertices_over_2_rows_is_refused(tmp_path):
    path = ascii_ply(tmp_path / "lying.ply", POINTS[:2], declared=50_000_000)
    assert_refused(path, re.escape("PLY header declares 50,000,000 vertex (50,000,000 lines), but the file holds "
                                   "2 lines after its header"))


def test_binary_header_declaring_5e7_vertices_over_2_records_is_refused(tmp_path):
    path = binary_ply(tmp_path / "lying.ply", POINTS[:2], declared=50_000_000)
    record = 3 * 8 + 1
    assert_refused(path, re.escape(f"PLY header declares 50,000,000 vertices ({50_000_000 * record:,} bytes "
                                   f"with the elements before them), but the file holds {2 * record} bytes "
                                   "after its header"))


def test_binary_mesh_with_its_last_face_cut_is_refused(tmp_path):
    path = binary_ply(tmp_path / "cut.ply", POINTS, faces=[[0, 1, 2], [2, 1, 0]])
    path.write_bytes(path.read_bytes()[:-4])
    needed = 3 * 25 + 2 * 13
    assert_refused(path, re.escape(f"PLY header declares 3 vertex, 2 face ({needed} bytes), but the file holds "
                                   f"{needed - 4} bytes after its header"))


def test_ascii_rows_after_the_declared_elements_are_refused(tmp_path):
    path = ascii_ply(tmp_path / "extra.ply", POINTS, declared=2)
    assert_refused(path, re.escape("PLY header declares 2 vertex (2 lines), but the file holds 3 lines"))


def test_ascii_vertex_row_with_a_missing_coordinate_is_refused(tmp_path):
    path = ascii_ply(tmp_path / "short.ply", POINTS)
    path.write_text(path.read_text().replace("0.5 -0.25 1.0", "0.5 -0.25"))
    assert_refused(path, "PLY vertex lines are not 3 numbers each")


@pytest.mark.parametrize("header, message", [
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n0 0\n",
     "PLY vertex properties"),
    ("ply\nformat ascii 2.0\nelement vertex 0\nend_header\n", "PLY header line 'format ascii 2.0'"),
    ("ply\nformat ascii 1.0\nelement vertex -1\nend_header\n", "PLY header line 'element vertex -1'"),
    ("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "PLY header without 'end_header'"),
    ("solid cube\n", "not a PLY file"),
], ids=["no z", "version", "negative count", "no end", "not ply"])
def test_malformed_headers_are_refused(tmp_path, header, message):
    path = tmp_path / "bad.ply"
    path.write_text(header)
    assert_refused(path, re.escape(message))


def test_named_vertex_properties_are_read_and_a_missing_one_is_refused(tmp_path):
    path = binary_ply(tmp_path / "quality.ply", POINTS, faces=[[0, 1, 2]])
    np.testing.assert_array_equal(read_ply_vertices(path, ("z", "quality")), np.column_stack([POINTS[:, 2],
                                                                                             np.full(3, 7.0)]))
    with pytest.raises(DataError, match=r"quality.ply: PLY vertices have no property 'nx', 'ny', 'nz'"):
        read_ply_vertices(path, ("x", "y", "z", "nx", "ny", "nz"))


def test_the_header_alone_is_read_from_the_start_of_the_file(tmp_path):
    header = read_ply_header(ascii_ply(tmp_path / "mesh.ply", POINTS, faces=[[0, 1, 2]]))
    assert [(e.name, e.count) for e in header.elements] == [("vertex", 3), ("face", 1)]
