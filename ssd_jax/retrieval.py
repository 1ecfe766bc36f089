"""Retrieval of training scenes: the record of the scenes a run remembers, its file, and the two lookups
a method may answer with or start from (DESIGN.md, "Methods (contract)").

    records = build_records(scenes, surface_points=10_000, seed=0)    # each scene's own contact points
    records = build_records(scenes, 10_000, seed, contacts=sets)      # or the contact sets a method keeps
    save_records(records, path); records = load_records(path)
    records = joined(first, second)                                    # a new object's rows added
    row = best_fit(records, object_id, observed, force)                # partial points: the state estimate's
    row = nearest_by_features(records, object_id, force, contact, rule)  # known contact: the lookup's

``best_fit`` is the rule of the state estimate: among the scenes of the object, the one whose kept
surface is nearest the observed points by one-way Chamfer (the mean squared distance from each
observation to that surface); where several fit within ``tolerance`` (relative) of the best, they
explain what is seen about as well, and the one whose force is nearest the measured one wins
(docs/results/state_estimation.md, section 9, chose the 5 %). ``nearest_by_features`` answers a
scene whose contact is known: the scene of the object nearest in (force, contact centroid), each
distance weighted and optionally scaled by its spread over the deformed scenes (``FeatureRule``).

Arrays of a record of n scenes: object_id (n,) int64; deform_id (n,) int64, ``NOMINAL`` for a nominal
scene; surface and normals (n, P, 3) float32, P points of each scene's ground-truth surface with
their normals (``ssd_jax.data.kept_surface``: the same points for the same seed whoever keeps them);
force (n, 3) float32; contact (n, C, 3) float32 with contact_mask (n, C) bool, the zero-padded contact
set kept for the scene (a nominal scene's may be empty).
"""

from __future__ import annotations

import dataclasses
import functools
import io
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ssd_jax.data import DataError, Scene, checked_npz
from ssd_jax.data.checked_npz import BOOL, REAL, ArraySpec
from ssd_jax.data.kept_surface import KEPT_ROW_FIELDS, NOMINAL, kept_rows
from ssd_jax.data.packing import pad_rows, row_mask
from ssd_jax.io import write_atomically

RECORDS_FILE = "scene_memory.npz"  # the record's file in a run directory
FIELDS = ("object_id", "deform_id", "surface", "normals", "force", "contact", "contact_mask")
FIT_TOLERANCE = 0.05  # relative fit within which the measured force breaks the tie (section 9)
OBSERVED_POINTS = 2048  # observations drawn (with replacement) into a best fit: bounds its time


@dataclasses.dataclass(frozen=True)
class SceneRecords:
    """The scenes a run remembers (the module docstring's arrays)."""

    object_id: np.ndarray
    deform_id: np.ndarray
    surface: np.ndarray
    normals: np.ndarray
    force: np.ndarray
    contact: np.ndarray
    contact_mask: np.ndarray

    def __len__(self) -> int:
        return len(self.object_id)

    @functools.cached_property
    def _trees(self) -> dict[int, cKDTree]:
        """Row -> k-d tree of its surface, filled as rows are first searched."""
        return {}

    def tree(self, row: int) -> cKDTree:
        """The k-d tree of a row's surface in float64 (built once)."""
        if row not in self._trees:
            self._trees[row] = cKDTree(np.asarray(self.surface[row], np.float64))
        return self._trees[row]


@dataclasses.dataclass(frozen=True)
class FeatureRule:
    """How ``nearest_by_features`` measures a scene against the query.

    distance^2 = |(f - f_i) / s_f|^2 + contact_weight^2 |(c - c_i) / s_c|^2, with f the force, c
    the contact centroid, and s_f, s_c (3,) each component's standard deviation over the record's
    deformed scenes where ``standardised`` (1 where it is 0), else 1, between deformed scenes. A
    nominal scene (zero force, no contact: a zero force at any contact leaves the nominal shape)
    answers only where ``nominal_in_pool`` and it is nearer in force, |f / s_f|, than every deformed
    scene of the object, |(f - f_i) / s_f|.
    """

    contact_weight: float = 1.0
    standardised: bool = False
    nominal_in_pool: bool = True

    def __post_init__(self):
        if not (np.isfinite(self.contact_weight) and self.contact_weight >= 0):
            raise ValueError(f"FeatureRule.contact_weight must be finite and >= 0, got {self.contact_weight!r}")


def build_records(scenes: Sequence[Scene], surface_points: int, seed: int,
                  contacts: Sequence[np.ndarray] | None = None) -> SceneRecords:
    """The records of ``scenes``, ``surface_points`` kept per scene (drawn by ``seed``); ``contacts``
    (one (C_k, 3) set per scene) are kept instead of the scenes' own contact points where given."""
    scenes = list(scenes)
    if not scenes:
        raise DataError("no scenes to keep")
    contacts = [s.contact for s in scenes] if contacts is None else list(contacts)
    if len(contacts) != len(scenes):
        raise ValueError(f"{len(contacts)} contact sets for {len(scenes)} scenes")
    width = max(1, max(len(c) for c in contacts))
    return SceneRecords(**kept_rows(scenes, surface_points, seed),
                        force=np.stack([s.force for s in scenes]).astype(np.float32),
                        contact=pad_rows([np.reshape(c, (-1, 3)) for c in contacts], width),
                        contact_mask=row_mask([len(c) for c in contacts], width))


def joined(first: SceneRecords, second: SceneRecords) -> SceneRecords:
    """``first``'s rows, then ``second``'s, the contact sets padded to the larger width; records keeping
    different numbers of points per scene are refused."""
    if first.surface.shape[1] != second.surface.shape[1]:
        raise DataError(f"records keep {first.surface.shape[1]} and {second.surface.shape[1]} points per "
                        "scene; they cannot be joined")
    width = max(first.contact.shape[1], second.contact.shape[1])

    def padded(array: np.ndarray) -> np.ndarray:
        return np.pad(array, [(0, 0), (0, width - array.shape[1])] + [(0, 0)] * (array.ndim - 2))

    return SceneRecords(**{name: np.concatenate([getattr(first, name), getattr(second, name)])
                           for name in FIELDS if not name.startswith("contact")},
                        contact=np.concatenate([padded(first.contact), padded(second.contact)]),
                        contact_mask=np.concatenate([padded(first.contact_mask), padded(second.contact_mask)]))


def save_records(records: SceneRecords, path: str | Path) -> None:
    """Writes the records as one npz, atomically."""
    buffer = io.BytesIO()
    np.savez(buffer, **{name: getattr(records, name) for name in FIELDS})
    write_atomically(path, lambda stream: stream.write(buffer.getvalue()))


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array of the record file at ``path``, checked by ``ssd_jax.data.checked_npz`` (npy headers
    first, sizes capped, real or integer dtypes, shapes agreeing on the scene count, finite values)."""
    return checked_npz.read_arrays(path, {**KEPT_ROW_FIELDS, "force": ArraySpec(REAL, ("n", 3)),
                                          "contact": ArraySpec(REAL, ("n", "C", 3)),
                                          "contact_mask": ArraySpec(BOOL, ("n", "C"))}, kind="scene record")


def load_records(path: str | Path) -> SceneRecords:
    """The records written by ``save_records``. A missing file is a FileNotFoundError; one that is not
    such a record (not an npz, a field missing, shapes that disagree) a DataError naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (the run's remembered training scenes)")
    arrays = read_arrays(path)
    missing = [name for name in FIELDS if name not in arrays]
    if missing:
        raise DataError(f"{path}: field(s) {', '.join(missing)} missing")
    records = SceneRecords(**{name: arrays[name] for name in FIELDS})
    check_shapes(records, path)
    return records


def check_shapes(records: SceneRecords, path: Path) -> None:
    """Refuses records whose arrays disagree on the number of scenes or have the wrong shapes, or a
    deformed scene without a contact point."""
    n = len(records.object_id)
    expected = {"object_id": (n,), "deform_id": (n,), "surface": (n, None, 3), "normals": records.surface.shape,
                "force": (n, 3), "contact": (n, None, 3), "contact_mask": records.contact.shape[:2]}
    for name, shape in expected.items():
        actual = getattr(records, name).shape
        if len(actual) != len(shape) or any(want is not None and want != got for want, got in zip(shape, actual)):
            raise DataError(f"{path}: field '{name}' has shape {actual}, expected {shape} for {n} scenes")
    if n and not records.surface.shape[1]:
        raise DataError(f"{path}: every scene needs surface points")
    if not records.contact_mask[records.deform_id != NOMINAL].any(axis=1).all():
        raise DataError(f"{path}: every deformed scene needs at least one contact point")


def observation_draw(observed: np.ndarray, count: int = OBSERVED_POINTS, seed: int = 0) -> np.ndarray:
    """(count, 3) float64: a fixed draw, with replacement, of the (N, 3) observations."""
    observed = np.asarray(observed, np.float64)
    return observed[np.random.default_rng(seed).integers(0, len(observed), count)]


def one_way_fits(records: SceneRecords, rows: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(len(rows),) the mean squared distance from the (M, 3) observations to each row's kept surface."""
    observed = np.asarray(observed, np.float64)
    return np.array([np.mean(records.tree(int(row)).query(observed)[0] ** 2) for row in rows])


def best_fit(records: SceneRecords, object_id: int, observed: np.ndarray, force: np.ndarray | None = None,
             tolerance: float = FIT_TOLERANCE, points: int = OBSERVED_POINTS, seed: int = 0) -> int | None:
    """The row of ``object_id`` that best explains the (N, 3) observations (``points`` of them drawn by
    ``seed``), its force (3,) breaking near-ties (the module docstring); None where the records have
    no scene of the object. With no force or a tolerance of 0 the best fit wins."""
    rows = np.flatnonzero(records.object_id == object_id)
    if len(rows) == 0:
        return None
    fits = one_way_fits(records, rows, observation_draw(observed, points, seed))
    if force is None or tolerance == 0:
        return int(rows[np.argmin(fits)])
    plausible = rows[fits <= (1 + tolerance) * fits.min()]
    distances = np.linalg.norm(records.force[plausible].astype(np.float64) - np.asarray(force, np.float64), axis=1)
    return int(plausible[np.argmin(distances)])


def contact_centroids(records: SceneRecords) -> np.ndarray:
    """(n, 3) float64 the mean of each row's kept contact points (NaN for a row without any)."""
    mask = records.contact_mask[..., None]
    counts = mask.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, np.sum(records.contact * mask, axis=1, dtype=np.float64) / counts, np.nan)


def feature_scales(records: SceneRecords, standardised: bool) -> tuple[np.ndarray, np.ndarray]:
    """(force scale (3,), contact centroid scale (3,)): their standard deviations over the deformed
    rows (1 where 0 or where there is none), or ones unless ``standardised``."""
    deformed = records.deform_id != NOMINAL
    if not standardised or not deformed.any():
        return np.ones(3), np.ones(3)
    spread = lambda values: np.where(values.std(axis=0) > 0, values.std(axis=0), 1.0)  # noqa: E731
    return spread(records.force[deformed].astype(np.float64)), spread(contact_centroids(records)[deformed])


def feature_distances(records: SceneRecords, rows: np.ndarray, force: np.ndarray, contact: np.ndarray,
                      rule: FeatureRule) -> tuple[np.ndarray, np.ndarray]:
    """(force distances (len(rows),), the rule's distances (len(rows),)) from the query (force (3,),
    contact points (C, 3), C >= 1) to each of the deformed ``rows``."""
    contact = np.asarray(contact, np.float64)
    if contact.ndim != 2 or contact.shape[1] != 3 or len(contact) == 0:
        raise ValueError(f"contact points must be a non-empty (C, 3) array, got {contact.shape}")
    force_scale, contact_scale = feature_scales(records, rule.standardised)
    forces = np.sum(((records.force[rows].astype(np.float64) - np.asarray(force, np.float64)) / force_scale) ** 2, 1)
    centroids = np.sum(((contact_centroids(records)[rows] - contact.mean(axis=0)) / contact_scale) ** 2, axis=1)
    return np.sqrt(forces), np.sqrt(forces + rule.contact_weight**2 * centroids)


def nominal_row(records: SceneRecords, object_id: int) -> int | str:
    """The object's nominal row, or why there is none."""
    of_object = records.object_id == object_id
    if not of_object.any():
        return f"object {object_id} has no training scene"
    nominal = np.flatnonzero(of_object & (records.deform_id == NOMINAL))
    return int(nominal[0]) if len(nominal) else f"object {object_id} has no nominal training scene"


def nearest_by_features(records: SceneRecords, object_id: int, force: np.ndarray | None,
                        contact: np.ndarray | None, rule: FeatureRule = FeatureRule()) -> int | str:
    """The row answering (object, force (3,), contact (C, 3)) by the rule, or the reason there is none.

    ``force``/``contact`` None (a nominal query), an object without deformed rows, or a query nearer
    zero force than every deformed row (where the rule pools the nominal scenes) asks for the nominal
    row; a query whose distances overflow (a force of 1e200, say) has none.
    """
    of_object = records.object_id == object_id
    rows = np.flatnonzero(of_object & (records.deform_id != NOMINAL))
    if force is None or len(rows) == 0:
        return nominal_row(records, object_id)
    with np.errstate(over="ignore", invalid="ignore"):
        by_force, distances = feature_distances(records, rows, force, contact, rule)
        to_zero = np.linalg.norm(np.asarray(force, np.float64) / feature_scales(records, rule.standardised)[0])
    if not (np.all(np.isfinite(distances)) and np.isfinite(to_zero)):
        return "the query's (force, contact centroid) distance is not finite"
    if rule.nominal_in_pool and to_zero < by_force.min() and (records.deform_id[of_object] == NOMINAL).any():
        return nominal_row(records, object_id)
    return int(rows[np.argmin(distances)])
