"""What the viewer shows, without any GUI: the SSD run, its dataset, the training force range, patches, renders.

    session = load_session("runs/ssd", data=None, compare=["runs/virdo"], units="metric")
    renderer = SSDRenderer(session.model)                          # compiles its one call
    vertices = renderer.vertices(object_id, contact, force)       # (V, 3), the fast path
    contact = patch_at(samples, hit, session.patch_radius[object_id], session.patch_size[object_id])

A session is read once: the SSD run (``ssd.load``), the dataset (``--data``,
else the one recorded in the run's ``cli.json``, else the simulator's
``paper`` dataset), the run's split from ``cli.json`` (its training scenes
set the force sliders' range; without ``cli.json`` every deformed scene of
the run's objects does, and the session says so) and the comparison runs.
Anything unreadable raises ``ViewError`` with one line naming the option and
file at fault.

The session works in the data's normalised frame; ``units`` is the frame the
page shows (``ssd_jax.units``): ``transforms`` holds each object's map from
the normalised frame to it (the identity for ``normalised``, the data's
recorded transform to metres for ``metric``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import ModuleType
from typing import Sequence

import jax.numpy as jnp
import numpy as np
import trimesh

from ssd_jax import methods
from ssd_jax.data import DataError, Dataset, Scene, load, splits
from ssd_jax.data.transform import ObjectTransform
from ssd_jax.units import NORMALISED, units_transforms
from ssd_jax.data.packing import pad_contacts
from ssd_jax.ssd.reconstruct import nominal_contact, render_vertices, subsample_contact
from ssd_jax.ssd.template import pad_vertices
from ssd_jax.io import read_json

CLI_FILE = "cli.json"  # what ``python -m ssd_jax train`` records in a run: method, data, split, options


class ViewError(Exception):
    """A run, dataset, comparison run or port the viewer cannot use; the message is one line."""


@dataclasses.dataclass(frozen=True)
class ForceRange:
    """Per-component bounds of the force sliders, newtons: low (3,) <= high (3,), and where they come from."""

    low: np.ndarray
    high: np.ndarray
    source: str

    def contains(self, force: np.ndarray) -> bool:
        """Whether every component of ``force`` (3,) lies within the bounds."""
        return bool(np.all(force >= self.low) and np.all(force <= self.high))

    def clip(self, force: np.ndarray) -> np.ndarray:
        """``force`` (3,) clipped into the bounds, float32."""
        return np.clip(force, self.low, self.high).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Comparison:
    """A run of another method shown beside SSD's mesh."""

    method: str  # a registry name
    module: ModuleType  # its package (``methods.get``)
    model: methods.TrainedModel
    run_dir: Path


@dataclasses.dataclass(frozen=True)
class Session:
    """Everything a view reads from disk, once."""

    model: methods.TrainedModel  # the SSD run
    dataset: Dataset  # the scenes offered for picking (every object of the run)
    objects: tuple[int, ...]  # the run's trained objects, ascending
    object_names: dict[int, str]  # object id -> name ("object I" when the data names none)
    test_keys: frozenset  # (object, deform) keys of the run's test scenes (empty without a split)
    force_range: ForceRange
    patch_radius: dict[int, float]  # object id -> radius of a clicked contact patch (normalised units)
    patch_size: dict[int, int]  # object id -> most points of a clicked contact patch
    comparisons: tuple[Comparison, ...]
    run_dir: Path
    data_path: Path
    units: str  # what the page shows: "normalised" or "metric" (ssd_jax.units)
    transforms: dict[int, ObjectTransform]  # object id -> its map from the normalised frame to ``units``

    def scenes_of(self, object_id: int) -> tuple[Scene, ...]:
        """The dataset's scenes of one object: nominal first, then by deformation id."""
        scenes = [s for s in self.dataset if s.object_id == object_id]
        return tuple(sorted(scenes, key=lambda s: -1 if s.is_nominal else s.deform_id))


def training_force_range(scenes: Sequence[Scene], source: str) -> ForceRange:
    """Bounds of each force component over ``scenes``, zero included (nominal scenes train at zero force)."""
    forces = np.array([np.zeros(3)] + [s.force for s in scenes], np.float64)
    return ForceRange(forces.min(axis=0).astype(np.float32), forces.max(axis=0).astype(np.float32), source)


def contact_radius(contact: np.ndarray) -> float:
    """Largest distance of a contact set's (C, 3) points from their centroid."""
    return float(np.linalg.norm(contact - contact.mean(axis=0), axis=1).max())


def patch_at(samples: np.ndarray, point: np.ndarray, radius: float, max_points: int) -> np.ndarray:
    """The contact patch of a press at ``point`` (3,): the surface samples (N, 3) within ``radius`` of it.

    At most ``max_points`` of them (SSD's fixed subsampling rule), and never
    fewer than the ``min(3, N)`` nearest, so a press always has contact points.
    Returns (C, 3) float32.
    """
    distances = np.linalg.norm(samples - point, axis=1)
    inside = np.flatnonzero(distances <= radius)
    if len(inside) < 3:
        inside = np.sort(np.argsort(distances)[: min(3, len(samples))])
    return subsample_contact(samples[inside], max_points).astype(np.float32)


def first_hit(mesh: trimesh.Trimesh, origin: Sequence[float], direction: Sequence[float]) -> np.ndarray | None:
    """The (3,) point where a ray first meets ``mesh``, or None if it misses."""
    origin = np.asarray(origin, np.float64).reshape(1, 3)
    direction = np.asarray(direction, np.float64).reshape(1, 3)
    locations, _, _ = mesh.ray.intersects_location(origin, direction, multiple_hits=True)
    if len(locations) == 0:
        return None
    return locations[np.argmin(np.linalg.norm(locations - origin, axis=1))]


class SSDRenderer:
    """SSD's shapes of one run, one at a time: the templates and parameters stay on the device.

    ``vertices`` computes what ``ssd.render`` does (the same contact
    subsampling and jitted ``render_vertices``) without building a mesh. Every
    contact set is padded to one size (the masked pools ignore the padding),
    so a single compiled call, made once at construction, serves every
    change: a click never waits for a compile. Every object's template is
    padded to the longest for the same reason.
    """

    def __init__(self, model: methods.TrainedModel):
        self.templates = {o: model.extras["templates"][o] for o in model.extras["trained_objects"]}
        self._params = model.params
        width = max(len(template.vertices) for template in self.templates.values())
        self._template_rows = {o: jnp.asarray(pad_vertices(np.asarray(t.vertices, np.float32), width))
                               for o, t in self.templates.items()}
        self._max_contact_points = model.config.max_contact_points
        self._pad_size = 1 << int(np.ceil(np.log2(self._max_contact_points)))
        self._padded: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (contact, padded, mask)
        warm_up = nominal_contact(model.extras["trivial_contacts"], min(model.extras["trained_objects"]))
        self.vertices(min(model.extras["trained_objects"]), warm_up, np.zeros(3, np.float32))

    def _pad(self, contact: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(1, P, 3) padded contact and (1, P) mask, kept while the same contact array comes back."""
        if self._padded is None or self._padded[0] is not contact:
            subsampled = subsample_contact(np.asarray(contact, np.float32), self._max_contact_points)
            padded, mask = pad_contacts([subsampled], self._pad_size)
            self._padded = (contact, padded, mask)
        return self._padded[1], self._padded[2]

    def template(self, object_id: int) -> trimesh.Trimesh:
        """The object's template: its shapes have its faces."""
        return self.templates[object_id]

    def vertices(self, object_id: int, contact: np.ndarray, force: np.ndarray) -> np.ndarray:
        """(V, 3) float32 vertices of the object's template under ``contact`` (C, 3) and ``force`` (3,)."""
        padded, mask = self._pad(contact)
        forces = np.asarray(force, np.float32).reshape(1, 3)
        shapes = render_vertices(self._params, self._template_rows[object_id], np.array([object_id], np.int32),
                                 padded, mask, forces)
        return np.asarray(shapes)[0][: len(self.templates[object_id].vertices)]


def read_cli_record(run_dir: Path) -> dict | None:
    """The run's ``cli.json`` (method, data, split, options), or None if it has none."""
    path = run_dir / CLI_FILE
    if not path.exists():
        return None
    try:
        record = read_json(path)
    except (OSError, ValueError) as error:
        raise ViewError(f"{path}: unreadable ({error})") from None
    if not isinstance(record, dict) or "method" not in record:
        raise ViewError(f"{path}: not a run record (no 'method' field)")
    return record


def method_of(run_dir: Path) -> str:
    """The method of a run: its ``cli.json``'s, else its folder's name (the harness's ``runs/<method>``)."""
    if not run_dir.is_dir():
        raise ViewError(f"--compare {run_dir}: no such directory")
    record = read_cli_record(run_dir)
    if record is not None:
        return str(record["method"])
    if run_dir.name in methods.names():
        return run_dir.name
    raise ViewError(f"--compare {run_dir}: cannot tell its method (no {CLI_FILE}, and its folder name is "
                    f"none of {', '.join(methods.names())})")


def load_model(method: str, run_dir: Path, option: str) -> methods.TrainedModel:
    """``methods.get(method).load(run_dir)``; ViewError naming ``option`` and the folder if it fails."""
    if not run_dir.is_dir():
        raise ViewError(f"{option} {run_dir}: no such directory")
    try:
        module = methods.get(method)
    except methods.UnknownMethodError as error:
        raise ViewError(f"{option} {run_dir}: {error}") from None
    try:
        return module.load(run_dir)
    except Exception as error:  # a run from disk can fail in many ways; the user gets one line, never a traceback
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise ViewError(f"{option} {run_dir}: not a readable {method} run ({reason})") from None


def dataset_path(data: str | None, record: dict | None, run_dir: Path) -> tuple[Path, str]:
    """``--data``, else the run's recorded dataset, else the simulator's ``paper`` dataset; and where it
    came from (for messages)."""
    from ssd_jax.sim import default_dataset_path, resolve_data_path

    if data is not None:
        return Path(data), "--data"
    if record is not None and record.get("data"):
        return resolve_data_path(str(record["data"])), f"{run_dir / CLI_FILE} 'data'"
    return default_dataset_path("paper"), "the simulator's dataset"


def read_dataset(path: Path, option: str) -> Dataset:
    """The dataset at ``path``; ViewError naming ``option`` if it is missing or unreadable."""
    if not path.is_file():
        raise ViewError(f"{option} {path}: no such file")
    try:
        return load(path)
    except (DataError, OSError, ValueError, KeyError) as error:
        raise ViewError(f"{option} {path}: unreadable dataset ({str(error).splitlines()[0]})") from None


def _training_scenes(dataset: Dataset, record: dict | None, objects: Sequence[int],
                     run_dir: Path) -> tuple[tuple[Scene, ...], frozenset, str]:
    """The run's deformed training scenes, its test keys, and how they were found."""
    if record is None or "split" not in record:
        scenes = tuple(s for s in dataset.deformed() if s.object_id in objects)
        return scenes, frozenset(), f"every deformed scene of the run's objects ({run_dir} has no {CLI_FILE})"
    try:
        split = splits.make(record["split"], dataset, **record.get("options", {}))
    except DataError as error:
        raise ViewError(f"{run_dir / CLI_FILE}: its split does not apply to the data ({error})") from None
    source = f"the training scenes of split '{record['split']}'"
    return split.train.deformed(), frozenset(s.key for s in split.test), source


def _patch_sizes(dataset: Dataset, model: methods.TrainedModel, objects: Sequence[int]
                 ) -> tuple[dict[int, float], dict[int, int]]:
    """Per object: the median radius of its contact sets in the data (all objects' if it has none), and
    the size of its nominal patch in the run (the median contact size of training)."""
    every = [contact_radius(s.contact) for s in dataset.deformed()]
    patches = model.extras["trivial_contacts"]
    radius, size = {}, {}
    for object_id in objects:
        own = [contact_radius(s.contact) for s in dataset.deformed(object_id)]
        chosen = own or every or [contact_radius(patches[object_id])]
        radius[object_id] = float(np.median(chosen))
        size[object_id] = min(len(nominal_contact(patches, object_id)), model.config.max_contact_points)
    return radius, size


def load_ssd_run(run: str | Path) -> tuple[Path, dict | None, methods.TrainedModel]:
    """(folder, its ``cli.json`` or None, the model) of ``--run``; ViewError unless a readable SSD run."""
    run_dir = Path(run)
    record = read_cli_record(run_dir) if run_dir.is_dir() else None
    if record is not None and record["method"] != "ssd":
        raise ViewError(f"--run {run_dir}: a {record['method']} run; the viewer renders SSD runs "
                        "(give it with --compare)")
    return run_dir, record, load_model("ssd", run_dir, "--run")


def shown_transforms(units: str, dataset: Dataset, data_path: Path, objects: Sequence[int],
                     option: str) -> dict[int, ObjectTransform]:
    """``ssd_jax.units.units_transforms`` of the objects in ``dataset``; ViewError naming ``option`` and
    the data where it cannot give one."""
    try:
        return units_transforms(units, dataset, data_path, objects)
    except DataError as error:
        raise ViewError(f"{option} {data_path}: no transform to {units} units ({error})") from None


def load_session(run: str | Path, data: str | None = None, compare: Sequence[str | Path] = (),
                 units: str = NORMALISED) -> Session:
    """Reads the SSD run, its dataset and the comparison runs, shown in ``units``; ViewError with one line
    if any is unusable."""
    run_dir, record, model = load_ssd_run(run)
    data_path, data_source = dataset_path(data, record, run_dir)
    dataset = read_dataset(data_path, data_source)
    objects = tuple(sorted(model.extras["trained_objects"]))
    missing = sorted(set(objects) - set(dataset.object_ids))
    if missing:
        raise ViewError(f"{data_source} {data_path}: no scene of the run's object(s) {', '.join(map(str, missing))}")
    trained, test_keys, source = _training_scenes(dataset, record, objects, run_dir)
    radius, size = _patch_sizes(dataset, model, objects)
    names = {i: dataset.object_names[i] if i < len(dataset.object_names) else f"object {i}" for i in objects}
    comparisons = tuple(
        Comparison(method, methods.get(method), load_model(method, Path(path), "--compare"), Path(path))
        for path in compare for method in [method_of(Path(path))]
    )
    return Session(
        model=model, dataset=dataset.select(lambda s: s.object_id in objects), objects=objects,
        object_names=names, test_keys=test_keys, force_range=training_force_range(trained, source),
        patch_radius=radius, patch_size=size, comparisons=comparisons, run_dir=run_dir, data_path=data_path,
        units=units, transforms=shown_transforms(units, dataset, data_path, objects, data_source),
    )
