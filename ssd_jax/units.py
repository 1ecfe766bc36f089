"""Lengths in and out of the commands and the viewer (``--units``): the data's normalised frame, or metres.

    transform = run_transform("metric", record, object_id)   # a run's record (cli.json); IDENTITY for "normalised"
    transform = units_transform("metric", dataset, data_path, object_id)   # the same from a loaded dataset
    contact = transform.to_normalised(contact_in_metres)                   # (C, 3) into the models' frame
    written = in_units(shape, transform)                                    # a mesh or cloud back in metres
    sequence = sequence_to_normalised(read_sequence(path), transform)       # a sequence given in metres

``normalised`` (the default) is the data's frame [-1, 1]^3; ``metric`` is
metres in the object's frame, by the transform the data records of the
object (``ssd_jax.data.transform``: its scenes' scale and its offset, which
``python -m ssd_jax.data import`` records). Data without offsets (the
simulator's) give metres about the object's normalisation centre, with a
warning on stderr. Forces are newtons in either.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
import trimesh

from ssd_jax.data import Dataset
from ssd_jax.data.sequence import FrameSequence
from ssd_jax.data.transform import IDENTITY, ObjectTransform, object_transform
from ssd_jax.methods import SurfacePoints

NORMALISED, METRIC = "normalised", "metric"
UNITS = (NORMALISED, METRIC)
UNITS_HELP = ("lengths in and out: normalised (the data's frame [-1, 1]^3) or metric (metres in the object's frame, "
              "by the transform the run's data records)")


def add_option(parser) -> None:
    """Adds ``--units normalised|metric`` (default normalised) to an argparse parser."""
    parser.add_argument("--units", choices=UNITS, default=NORMALISED, help=UNITS_HELP)


def load_data(data: str | None) -> tuple[Dataset, str]:
    """(dataset, resolved path) of a dataset path (None: the simulator's cached ``paper`` dataset)."""
    from ssd_jax.data import load

    if data is None:
        from ssd_jax.sim import default_dataset_path

        data = str(default_dataset_path("paper"))
    return load(data), str(Path(data).resolve())


def units_transforms(units: str, dataset: Dataset, data_path: str | Path,
                     object_ids: Sequence[int]) -> dict[int, ObjectTransform]:
    """Object id -> the map between ``units`` and its normalised frame: the identity for ``normalised``;
    for ``metric``, the transform ``dataset`` records (one warning where it records no offsets)."""
    if units == NORMALISED:
        return {object_id: IDENTITY for object_id in object_ids}
    if units != METRIC:
        raise ValueError(f"units {units!r}: give one of {', '.join(UNITS)}")
    if not len(dataset.object_offsets):
        print(f"warning: {data_path} records no object offsets (not imported by python -m ssd_jax.data import): "
              f"metres are about the normalisation centre of object(s) {', '.join(map(str, object_ids))}",
              file=sys.stderr)
    return {object_id: object_transform(dataset, object_id) for object_id in object_ids}


def units_transform(units: str, dataset: Dataset, data_path: str | Path, object_id: int) -> ObjectTransform:
    """The map between ``units`` and the normalised frame of one object (``units_transforms``)."""
    return units_transforms(units, dataset, data_path, [object_id])[object_id]


def run_transform(units: str, record: dict, object_id: int) -> ObjectTransform:
    """``units_transform`` of the data a run's record (``cli.json``) names, read only for ``metric``."""
    if units == NORMALISED:
        return IDENTITY
    return units_transform(units, *load_data(record["data"]), object_id)


def in_units(shape, transform: ObjectTransform) -> trimesh.Trimesh | trimesh.PointCloud:
    """A shape in the normalised frame (a mesh or ``methods.SurfacePoints``) as a trimesh object mapped
    by ``transform`` (metres for a metric one)."""
    if isinstance(shape, SurfacePoints):
        return trimesh.PointCloud(transform.to_metres(shape.points))
    return trimesh.Trimesh(transform.to_metres(shape.vertices), shape.faces, process=False)


def sequence_to_normalised(sequence: FrameSequence, transform: ObjectTransform) -> FrameSequence:
    """``sequence`` with its lengths given in ``transform``'s units mapped into the normalised frame: each
    frame's observed points (N_t, 3), the cameras (T, 3), the rest vertices (V, 3) and their displacement
    (V, 3, scaled only); forces and the rest as they are. The identity gives ``sequence`` itself."""
    if transform == IDENTITY:
        return sequence
    return dataclasses.replace(
        sequence, observed=tuple(transform.to_normalised(points).astype(np.float32) for points in sequence.observed),
        camera=transform.to_normalised(sequence.camera).astype(np.float32),
        rest_vertices=transform.to_normalised(sequence.rest_vertices).astype(np.float32),
        displacement=(np.asarray(sequence.displacement, np.float64) / transform.scale).astype(np.float32))
