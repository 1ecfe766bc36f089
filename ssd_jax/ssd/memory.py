"""SSD's scene memory: each training scene's ground-truth surface, kept with the contact set and
force that deformed it, for the anchored state estimate (``ssd_jax.ssd.estimate``).

A run writes it when training starts, as ``scene_memory.npz`` (about 0.24 MB per scene: 10,000
points and normals in float32); runs written before it existed have none (``load_memory`` gives
None) and estimate with the template alone.

    memory = build_memory(train, trivial_patches, config)
    save_memory(memory, run_dir)
    memory = load_memory(run_dir)                  # or None
    memory = joined(memory, build_memory(new_scenes, patches, config))   # a new object's rows added
    row = memory.best_fitting_row(object_id, observed_draw)   # or None: no scene of that object

Arrays (n scenes): object_id (n,) int64; deform_id (n,) int64, ``kept_surface.NOMINAL`` for a nominal scene; surface
and normals (n, P, 3) float32, P = ``scoring.EVAL_SURFACE_POINTS`` points drawn with the run's seed
as the ``nearest`` lookup draws them (``ssd_jax.data.kept_surface``); contact (n, C, 3) float32 and
contact_mask (n, C) bool, the padded contact set the force encoder saw in training (a nominal
scene's: its object's trivial patch); force (n, 3) float32.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import zipfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ssd_jax.data import DataError, Dataset
from ssd_jax.data.kept_surface import kept_rows
from ssd_jax.data.packing import pad_contacts
from ssd_jax.io import write_atomically
from ssd_jax.scoring import EVAL_SURFACE_POINTS
from ssd_jax.ssd.config import SSDConfig
from ssd_jax.ssd.reconstruct import contact_points

MEMORY_FILE = "scene_memory.npz"
FIELDS = ("object_id", "deform_id", "surface", "normals", "contact", "contact_mask", "force")


@dataclasses.dataclass(frozen=True)
class SceneMemory:
    """The training scenes an anchored estimate can start from (the module docstring's arrays)."""

    object_id: np.ndarray
    deform_id: np.ndarray
    surface: np.ndarray
    normals: np.ndarray
    contact: np.ndarray
    contact_mask: np.ndarray
    force: np.ndarray

    @functools.cached_property
    def _trees(self) -> dict[int, cKDTree]:
        """Row -> k-d tree of its surface, filled as rows are first searched."""
        return {}

    def tree(self, row: int) -> cKDTree:
        """The k-d tree of a row's surface (built once)."""
        if row not in self._trees:
            self._trees[row] = cKDTree(np.asarray(self.surface[row], np.float64))
        return self._trees[row]

    def best_fitting_row(self, object_id: int, observed: np.ndarray, force: np.ndarray | None = None,
                         fit_tolerance: float = 0.0) -> int | None:
        """The row of ``object_id`` that best explains the (M, 3) observations, or None where the memory
        has no scene of it.

        Each row's fit is the one-way Chamfer from the observations to its surface (the ``nearest``
        lookup's rule). Rows within ``fit_tolerance`` (relative) of the best fit explain what is
        seen about as well, and among them the one whose force is nearest ``force`` (3,) wins; with
        no force or a tolerance of 0 the best fit wins.
        """
        rows = np.flatnonzero(self.object_id == object_id)
        if len(rows) == 0:
            return None
        observed = np.asarray(observed, np.float64)
        fits = np.array([np.mean(self.tree(row).query(observed)[0] ** 2) for row in rows])
        if force is None or fit_tolerance == 0:
            return int(rows[np.argmin(fits)])
        plausible = rows[fits <= (1 + fit_tolerance) * fits.min()]
        return int(plausible[np.argmin(np.linalg.norm(self.force[plausible] - np.asarray(force), axis=1))])


def joined(first: SceneMemory, second: SceneMemory) -> SceneMemory:
    """``first``'s rows, then ``second``'s, their contact sets padded to the larger size; memories
    keeping different numbers of points per scene are refused."""
    if first.surface.shape[1] != second.surface.shape[1]:
        raise DataError(f"memories keep {first.surface.shape[1]} and {second.surface.shape[1]} points per "
                        "scene; they cannot be joined")
    size = max(first.contact.shape[1], second.contact.shape[1])

    def padded(array: np.ndarray) -> np.ndarray:
        missing = size - array.shape[1]
        return np.concatenate([array, np.zeros((len(array), missing, *array.shape[2:]), array.dtype)], axis=1)

    rows = {name: np.concatenate([getattr(first, name), getattr(second, name)]) for name in FIELDS
            if name not in ("contact", "contact_mask")}
    return SceneMemory(**rows, contact=np.concatenate([padded(first.contact), padded(second.contact)]),
                       contact_mask=np.concatenate([padded(first.contact_mask), padded(second.contact_mask)]))


def build_memory(train: Dataset, trivial_patches: dict[int, np.ndarray], config: SSDConfig) -> SceneMemory:
    """The memory of every scene of ``train``, its points drawn with ``config.seed``."""
    if len(train) == 0:
        raise DataError("training set has no scenes")
    contacts, masks = pad_contacts([contact_points(s, trivial_patches, config.max_contact_points) for s in train])
    return SceneMemory(
        **kept_rows(list(train), EVAL_SURFACE_POINTS, config.seed), contact=contacts, contact_mask=masks,
        force=np.stack([s.force for s in train]).astype(np.float32),
    )


def save_memory(memory: SceneMemory, run_dir: Path) -> None:
    """Writes the memory into the run, atomically."""
    buffer = io.BytesIO()
    np.savez(buffer, **{name: getattr(memory, name) for name in FIELDS})
    write_atomically(Path(run_dir) / MEMORY_FILE, lambda stream: stream.write(buffer.getvalue()))


def load_memory(run_dir: str | Path) -> SceneMemory | None:
    """The run's memory; None for a run written without one. A file that is not such a memory (not
    an npz, a field missing, shapes that disagree) is refused with a DataError naming it."""
    path = Path(run_dir) / MEMORY_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as stored:
            missing = [name for name in FIELDS if name not in stored.files]
            if missing:
                raise DataError(f"{path}: field(s) {', '.join(missing)} missing")
            memory = SceneMemory(**{name: stored[name] for name in FIELDS})
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as error:
        if isinstance(error, DataError):
            raise
        raise DataError(f"{path}: not a readable scene memory ({error})") from error
    check_shapes(memory, path)
    return memory


def check_shapes(memory: SceneMemory, path: Path) -> None:
    """Refuses a memory whose arrays disagree on the number of scenes or have the wrong shapes."""
    n = len(memory.object_id)
    expected = {"object_id": (n,), "deform_id": (n,), "surface": (n, None, 3),
                "normals": memory.surface.shape, "contact": (n, None, 3),
                "contact_mask": memory.contact.shape[:2], "force": (n, 3)}
    for name, shape in expected.items():
        actual = getattr(memory, name).shape
        if len(actual) != len(shape) or any(want is not None and want != got for want, got in zip(shape, actual)):
            raise DataError(f"{path}: field '{name}' has shape {actual}, expected {shape} for {n} scenes")
    if n and not (memory.surface.shape[1] and memory.contact_mask.any(axis=1).all()):
        raise DataError(f"{path}: every scene needs surface points and at least one contact point")
