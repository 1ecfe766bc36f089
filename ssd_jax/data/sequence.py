"""A tracking sequence: frames of one object under a load that ramps at one contact patch, as one file.

Every frame holds what a robot measures, the camera's observed points and the
wrist's force, and what it is scored against, the frame's whole ground-truth
surface. The ground truth is linear in the load: frame t's surface vertices
are ``rest_vertices + fraction[t] * displacement`` (``displacement`` solved at
the scene's full force), so the file keeps one mesh and one displacement, not
a mesh per frame. Its ground-truth cloud is a fixed draw of points on that
mesh (``surface_faces``, ``surface_weights``: a triangle and barycentric
weights each), which moves with the surface.

    sequence = read_sequence("seq.npz")        # a FrameSequence, every field checked
    write_sequence(sequence, "seq.npz")        # atomically
    points, force = sequence.observed[t], sequence.force[t]
    truth = sequence.surface(t)                # (P, 3) ground-truth cloud of frame t
    normals = sequence.surface_normals(t)      # (P, 3) its unit normals
    mesh = sequence.mesh(t)                    # the frame's ground-truth mesh

The file is an ``.npz`` read by ``ssd_jax.data.checked_npz`` (npy headers
before data, sizes capped, dtypes and shapes checked, finite values), with
the arrays (T frames, M observed points in all, V vertices, F faces, P
ground-truth points):

    format_version ()        int, FORMAT_VERSION
    object_id, deform_id ()  int, the object and the scene whose force ramps
    fraction (T,)            load fraction of each frame, the scene's force times it is the frame's
    force (T, 3)             the measured force of each frame, newtons
    camera (T, 3)            the camera centre of each frame, normalised frame
    counts (T,)              observed points of each frame (0: an empty frame)
    points (M, 3)            the observed points, frame after frame
    rest_vertices (V, 3)     the unloaded surface mesh's vertices, normalised frame
    displacement (V, 3)      their displacement at fraction 1
    faces (F, 3)             the mesh's triangles, outward
    surface_faces (P,)       the triangle of each ground-truth point
    surface_weights (P, 3)   its barycentric weights
    noise_std, outlier_fraction ()   the observation's Gaussian noise and outlier share
    seed ()                  the observation seed
    scale ()                 metres per normalised unit

Beyond the checked reader, counts must sum to M and every index must name a
vertex or triangle; a refusal is a ``DataError`` naming the file and field.
"""

from __future__ import annotations

import dataclasses
import io
import os
from pathlib import Path

import numpy as np
import trimesh

from ssd_jax.data import checked_npz
from ssd_jax.data.checked_npz import INTEGER, REAL, ArraySpec
from ssd_jax.data.scene import DataError
from ssd_jax.io import write_atomically

FORMAT_VERSION = 1
FIELDS = {
    "format_version": ArraySpec(INTEGER, ()),
    "object_id": ArraySpec(INTEGER, (), minimum=0),
    "deform_id": ArraySpec(INTEGER, (), minimum=0),
    "fraction": ArraySpec(REAL, ("T",)),
    "force": ArraySpec(REAL, ("T", 3)),
    "camera": ArraySpec(REAL, ("T", 3)),
    "counts": ArraySpec(INTEGER, ("T",), minimum=0),
    "points": ArraySpec(REAL, ("M", 3)),
    "rest_vertices": ArraySpec(REAL, ("V", 3)),
    "displacement": ArraySpec(REAL, ("V", 3)),
    "faces": ArraySpec(INTEGER, ("F", 3), minimum=0),
    "surface_faces": ArraySpec(INTEGER, ("P",), minimum=0),
    "surface_weights": ArraySpec(REAL, ("P", 3)),
    "noise_std": ArraySpec(REAL, ()),
    "outlier_fraction": ArraySpec(REAL, ()),
    "seed": ArraySpec(INTEGER, (), minimum=0),
    "scale": ArraySpec(REAL, ()),
}
MAX_FILE_BYTES = 256 << 20  # a sequence file unpacking to more than this is refused


@dataclasses.dataclass(frozen=True)
class FrameSequence:
    """One sequence's frames (the module docstring's fields; ``observed`` holds frame t's (N_t, 3) points)."""

    object_id: int
    deform_id: int
    fraction: np.ndarray
    force: np.ndarray
    camera: np.ndarray
    observed: tuple[np.ndarray, ...]
    rest_vertices: np.ndarray
    displacement: np.ndarray
    faces: np.ndarray
    surface_faces: np.ndarray
    surface_weights: np.ndarray
    noise_std: float
    outlier_fraction: float
    seed: int
    scale: float

    def __len__(self) -> int:
        return len(self.fraction)

    def vertices(self, frame: int) -> np.ndarray:
        """(V, 3) float64 ground-truth vertices of ``frame``: rest + fraction * displacement."""
        return np.asarray(self.rest_vertices, np.float64) + float(self.fraction[frame]) * np.asarray(
            self.displacement, np.float64)

    def mesh(self, frame: int) -> trimesh.Trimesh:
        """The ground-truth mesh of ``frame``."""
        return trimesh.Trimesh(self.vertices(frame), np.asarray(self.faces), process=False)

    def surface(self, frame: int) -> np.ndarray:
        """(P, 3) float32 ground-truth cloud of ``frame``: the fixed draw of points on its mesh."""
        corners = self.vertices(frame)[np.asarray(self.faces)[self.surface_faces]]  # (P, 3, 3)
        return np.einsum("pk,pkd->pd", np.asarray(self.surface_weights, np.float64), corners).astype(np.float32)

    def surface_normals(self, frame: int) -> np.ndarray:
        """(P, 3) float32 unit normals of the ground-truth cloud of ``frame``: its triangles' normals."""
        corners = self.vertices(frame)[np.asarray(self.faces)[self.surface_faces]]
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        return (normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _arrays(sequence: FrameSequence) -> dict[str, np.ndarray]:
    counts = np.array([len(points) for points in sequence.observed], np.int64)
    points = np.concatenate([np.reshape(p, (-1, 3)) for p in sequence.observed]).astype(np.float32) \
        if len(sequence.observed) else np.zeros((0, 3), np.float32)
    return {
        "format_version": np.int64(FORMAT_VERSION), "object_id": np.int64(sequence.object_id),
        "deform_id": np.int64(sequence.deform_id), "fraction": np.asarray(sequence.fraction, np.float64),
        "force": np.asarray(sequence.force, np.float32), "camera": np.asarray(sequence.camera, np.float32),
        "counts": counts, "points": points, "rest_vertices": np.asarray(sequence.rest_vertices, np.float32),
        "displacement": np.asarray(sequence.displacement, np.float32),
        "faces": np.asarray(sequence.faces, np.int64), "surface_faces": np.asarray(sequence.surface_faces, np.int64),
        "surface_weights": np.asarray(sequence.surface_weights, np.float32),
        "noise_std": np.float64(sequence.noise_std), "outlier_fraction": np.float64(sequence.outlier_fraction),
        "seed": np.int64(sequence.seed), "scale": np.float64(sequence.scale),
    }


def write_sequence(sequence: FrameSequence, path: str | os.PathLike) -> Path:
    """Writes ``sequence`` as the module docstring's ``.npz``, atomically; returns the path."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **_arrays(sequence))
    return write_atomically(path, lambda stream: stream.write(buffer.getvalue()))


def check_indices(arrays: dict[str, np.ndarray], path: Path) -> None:
    """Refuses a file whose counts do not add up to its points or whose indices leave their arrays."""
    if arrays["format_version"] != FORMAT_VERSION:
        raise DataError(f"{path}: field 'format_version' is {int(arrays['format_version'])}, this reader "
                        f"reads {FORMAT_VERSION}")
    if len(arrays["fraction"]) == 0:
        raise DataError(f"{path}: field 'fraction' holds no frame")
    if int(arrays["counts"].sum()) != len(arrays["points"]):
        raise DataError(f"{path}: field 'counts' adds up to {int(arrays['counts'].sum())} points, field "
                        f"'points' holds {len(arrays['points'])}")
    for name, target in (("faces", "rest_vertices"), ("surface_faces", "faces")):
        if arrays[name].size and arrays[name].max() >= len(arrays[target]):
            raise DataError(f"{path}: field '{name}' holds {int(arrays[name].max())}, but '{target}' has "
                            f"{len(arrays[target])} rows")


def read_sequence(path: str | os.PathLike) -> FrameSequence:
    """The sequence written by ``write_sequence``; a DataError naming the file and field otherwise."""
    path = Path(path)
    arrays = checked_npz.read_arrays(path, FIELDS, max_bytes=MAX_FILE_BYTES, kind="tracking sequence")
    check_indices(arrays, path)
    ends = np.cumsum(arrays["counts"])
    observed = tuple(arrays["points"][end - count:end].astype(np.float32)
                     for end, count in zip(ends, arrays["counts"]))
    return FrameSequence(
        object_id=int(arrays["object_id"]), deform_id=int(arrays["deform_id"]), fraction=arrays["fraction"],
        force=arrays["force"].astype(np.float32), camera=arrays["camera"].astype(np.float32), observed=observed,
        rest_vertices=arrays["rest_vertices"], displacement=arrays["displacement"], faces=arrays["faces"],
        surface_faces=arrays["surface_faces"], surface_weights=arrays["surface_weights"],
        noise_std=float(arrays["noise_std"]), outlier_fraction=float(arrays["outlier_fraction"]),
        seed=int(arrays["seed"]), scale=float(arrays["scale"]))
