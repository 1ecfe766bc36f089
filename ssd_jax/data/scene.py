"""The dataset schema: one ``Scene`` per (object, deformation), a ``Dataset`` of scenes.

A scene is one shape: an object either in its nominal (undeformed) state,
``deform_id is None``, or pressed by a contact force. Every array is float32
and checked on construction, so a scene that exists is a valid one. Errors are
``DataError`` (a ``ValueError``) and name the object, deformation and field;
readers prefix the file name.

Coordinates are normalised into [-1, 1]^3 (``scale`` maps them back to
metres: metres = normalised * scale + offset, the object's offset in
``Dataset.object_offsets`` where the data records it; ``ssd_jax.data.transform``).
Field shapes (DESIGN.md, "Scene"):

    points  (M, 3)  query points, on- and off-surface
    sdf     (M,)    signed distance, exactly 0 on on-surface points
    normals (M, 3)  surface normal (meaningful on on-surface points)
    closest (M, 3)  closest surface point of each query point
    surface (S, 3)  dense ground-truth surface cloud for evaluation
    contact (C, 3)  contact-patch points, C = 0 for a nominal scene
    force   (3,)    reaction force in newtons, zero for a nominal scene, |force| at most
                    MAX_FORCE_NEWTONS (1e6 N: a contact force of a tonne is ~1e4 N, a
                    larger one is a unit mistake or a damaged file)
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from typing import Callable, Iterable

import numpy as np

POINT_FIELDS = ("points", "sdf", "normals", "closest")
ARRAY_FIELDS = ("points", "sdf", "normals", "closest", "surface", "contact", "force")
MAX_FORCE_NEWTONS = 1e6


class DataError(ValueError):
    """A dataset, scene or file that breaks the schema; the message names what and where."""


def scene_label(object_id: int, deform_id: int | None) -> str:
    """Human-readable name of a scene for error messages, e.g. 'object 2, deformation 48'."""
    deformation = "nominal" if deform_id is None else f"deformation {deform_id}"
    return f"object {object_id}, {deformation}"


def _as_float32(label: str, name: str, value, shape: tuple) -> np.ndarray:
    """Converts ``value`` to float32 and checks its shape (None = any length) and finiteness."""
    try:
        with np.errstate(over="ignore"):  # a value beyond float32 becomes inf, refused below
            array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as error:
        raise DataError(f"{label}: field '{name}' is not numeric: {error}") from None
    wrong_rank = array.ndim != len(shape)
    if wrong_rank or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise DataError(
            f"{label}: field '{name}' has shape {array.shape}, expected {expected}"
        )
    if not np.all(np.isfinite(array)):
        bad = int(np.size(array) - np.count_nonzero(np.isfinite(array)))
        raise DataError(f"{label}: field '{name}' holds {bad} NaN/inf value(s)")
    return array


def check_force(label: str, force: np.ndarray) -> None:
    """Refuses a (3,) finite force whose magnitude exceeds ``MAX_FORCE_NEWTONS``."""
    magnitude = float(np.linalg.norm(force.astype(np.float64)))
    if magnitude > MAX_FORCE_NEWTONS:
        values = ", ".join(f"{v:.4g}" for v in force.tolist())
        raise DataError(f"{label}: field 'force' is ({values}), |force| {magnitude:.4g} N, more than "
                        f"{MAX_FORCE_NEWTONS:.0e} N")


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """One object in one deformation state; validated and converted to float32 on construction."""

    object_id: int
    deform_id: int | None
    points: np.ndarray
    sdf: np.ndarray
    normals: np.ndarray
    closest: np.ndarray
    surface: np.ndarray
    contact: np.ndarray
    force: np.ndarray
    scale: float

    def __post_init__(self):
        if isinstance(self.object_id, bool) or not isinstance(self.object_id, (int, np.integer)):
            raise DataError(f"scene: field 'object_id' must be an int, got {self.object_id!r}")
        if self.object_id < 0:
            raise DataError(f"scene: field 'object_id' must be >= 0, got {self.object_id}")
        if self.deform_id is not None and (
            isinstance(self.deform_id, bool) or not isinstance(self.deform_id, (int, np.integer))
        ):
            raise DataError(
                f"object {self.object_id}: field 'deform_id' must be an int or None, "
                f"got {self.deform_id!r}"
            )
        set_field = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        set_field("object_id", int(self.object_id))
        if self.deform_id is not None:
            set_field("deform_id", int(self.deform_id))
        label = self.label
        points = _as_float32(label, "points", self.points, (None, 3))
        num_points = points.shape[0]
        if num_points == 0:
            raise DataError(f"{label}: field 'points' is empty")
        set_field("points", points)
        set_field("sdf", _as_float32(label, "sdf", self.sdf, (num_points,)))
        set_field("normals", _as_float32(label, "normals", self.normals, (num_points, 3)))
        set_field("closest", _as_float32(label, "closest", self.closest, (num_points, 3)))
        set_field("surface", _as_float32(label, "surface", self.surface, (None, 3)))
        set_field("contact", _as_float32(label, "contact", self.contact, (None, 3)))
        set_field("force", _as_float32(label, "force", self.force, (3,)))
        check_force(label, self.force)
        try:
            scale = float(self.scale)
        except (TypeError, ValueError):
            raise DataError(f"{label}: field 'scale' must be a number, got {self.scale!r}") from None
        if not np.isfinite(scale) or scale <= 0:
            raise DataError(f"{label}: field 'scale' must be finite and > 0, got {scale}")
        set_field("scale", scale)
        self._check_content()

    def _check_content(self) -> None:
        label = self.label
        if not np.any(self.sdf == 0.0):
            raise DataError(f"{label}: field 'sdf' has no on-surface points (sdf == 0)")
        if self.surface.shape[0] == 0:
            raise DataError(f"{label}: field 'surface' is empty")
        if self.is_nominal:
            if np.any(self.force != 0.0):
                raise DataError(
                    f"{label}: field 'force' is {self.force.tolist()}, a nominal scene must have "
                    "zero force"
                )
        elif self.contact.shape[0] == 0:
            raise DataError(f"{label}: field 'contact' is empty, a deformed scene needs contact points")

    @property
    def label(self) -> str:
        """'object I, deformation J' or 'object I, nominal'."""
        return scene_label(self.object_id, self.deform_id)

    @property
    def key(self) -> tuple[int, int | None]:
        """(object_id, deform_id): unique within a dataset."""
        return (self.object_id, self.deform_id)

    @property
    def is_nominal(self) -> bool:
        return self.deform_id is None

    @property
    def on_surface(self) -> np.ndarray:
        """(M,) bool, True for on-surface query points (sdf == 0)."""
        return self.sdf == 0.0

    def replace(self, **changes) -> "Scene":
        """A copy with some fields changed, validated again."""
        return dataclasses.replace(self, **changes)


def _as_offsets(value) -> np.ndarray:
    """(n, 3) float64 object offsets in metres, (0, 3) for none; refused unless finite and of that shape."""
    try:
        offsets = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise DataError(f"dataset: field 'object_offsets' is not numeric: {error}") from None
    if offsets.size == 0:
        return np.zeros((0, 3))
    if offsets.ndim != 2 or offsets.shape[1] != 3:
        raise DataError(f"dataset: field 'object_offsets' has shape {offsets.shape}, expected (n, 3)")
    if not np.all(np.isfinite(offsets)):
        raise DataError("dataset: field 'object_offsets' holds NaN/inf values")
    return offsets


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """An ordered, validated collection of scenes.

    Keys (object_id, deform_id) are unique, every deformation id is used by a
    single object (VIRDO numbers deformations across objects), and each
    object has at most one nominal scene. ``object_names`` optionally names the
    objects (index = object_id). ``object_offsets`` optionally records where
    each object's normalised origin lies in metres, (n, 3) float64 (index =
    object_id; metres = normalised * scale + offset, ``ssd_jax.data.transform``);
    empty when the data does not record it.
    """

    scenes: tuple[Scene, ...]
    object_names: tuple[str, ...] = ()
    object_offsets: np.ndarray = ()

    def __post_init__(self):
        scenes = tuple(self.scenes)
        for position, scene in enumerate(scenes):
            if not isinstance(scene, Scene):
                raise DataError(f"dataset: entry {position} is a {type(scene).__name__}, not a Scene")
        object.__setattr__(self, "scenes", scenes)
        object.__setattr__(self, "object_names", tuple(str(n) for n in self.object_names))
        duplicate_keys = [k for k, n in Counter(s.key for s in scenes).items() if n > 1]
        if duplicate_keys:
            raise DataError(
                "dataset: duplicate scene ids: "
                + ", ".join(scene_label(*key) for key in duplicate_keys)
            )
        owners: dict[int, int] = {}
        for scene in scenes:
            if scene.deform_id is None:
                continue
            owner = owners.setdefault(scene.deform_id, scene.object_id)
            if owner != scene.object_id:
                raise DataError(
                    f"dataset: duplicate deformation id {scene.deform_id}, used by object "
                    f"{owner} and object {scene.object_id}"
                )
        if self.object_names and max(self.object_ids, default=-1) >= len(self.object_names):
            raise DataError(
                f"dataset: {len(self.object_names)} object names for object ids "
                f"{list(self.object_ids)}"
            )
        offsets = _as_offsets(self.object_offsets)
        object.__setattr__(self, "object_offsets", offsets)
        if len(offsets) and max(self.object_ids, default=-1) >= len(offsets):
            raise DataError(
                f"dataset: {len(offsets)} object offsets for object ids {list(self.object_ids)}"
            )

    def __len__(self) -> int:
        return len(self.scenes)

    def __iter__(self):
        return iter(self.scenes)

    @property
    def object_ids(self) -> tuple[int, ...]:
        """Sorted distinct object ids."""
        return tuple(sorted({scene.object_id for scene in self.scenes}))

    @property
    def num_objects(self) -> int:
        """Number of object codes a model needs: one more than the largest object id."""
        return max(self.object_ids, default=-1) + 1

    def scene(self, object_id: int, deform_id: int | None) -> Scene:
        """The scene with this key; KeyError naming it if absent."""
        for scene in self.scenes:
            if scene.key == (object_id, deform_id):
                return scene
        raise KeyError(scene_label(object_id, deform_id))

    def nominal(self, object_id: int) -> Scene:
        """The nominal scene of an object."""
        return self.scene(object_id, None)

    def deformed(self, object_id: int | None = None) -> tuple[Scene, ...]:
        """Deformed scenes, of one object or of all."""
        return tuple(
            s for s in self.scenes
            if not s.is_nominal and (object_id is None or s.object_id == object_id)
        )

    def select(self, keep: Callable[[Scene], bool]) -> "Dataset":
        """The scenes for which ``keep`` is true, in order, with the same object names and offsets."""
        return Dataset(tuple(s for s in self.scenes if keep(s)), self.object_names, self.object_offsets)

    def with_scenes(self, scenes: Iterable[Scene]) -> "Dataset":
        """A dataset of other scenes with the same object names and offsets."""
        return Dataset(tuple(scenes), self.object_names, self.object_offsets)
