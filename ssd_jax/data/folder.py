"""A folder of scans, one JSON record per scene, read into a dataset, and a dataset written back as one.

    dataset = import_folder("scans/", Sampling(), seed=0)    # python -m ssd_jax.data import scans/ --out data.npz
    export_folder(dataset, "folder/")                        # python -m ssd_jax.data export data.npz folder/

Every ``*.json`` file below the folder (sub-folders included) is one scene's
record; the files it names are relative to the record's own folder and must
lie inside the imported folder. Fields:

    object      the object's name (text); one object = the records of one name
    units       "m", "cm" or "mm": of every length in the record and its files; one unit per folder
    nominal     true for the object's undeformed scene (exactly one per object); default false
    force       [fx, fy, fz], newtons, in the object's frame; a deformed scene's, required
    surface     the scan: a closed mesh (.ply, .obj, .stl) or a .ply point cloud with normals
                (``ssd_jax.data.scans``)
    contact     a deformed scene's contact points: [[x, y, z], ...] or a .ply file of them (its vertices)
    pose        optional 4 x 4 rigid transform (rows) from the object's frame to the frame of the
                surface and contact, whose inverse the importer applies; default the identity
    object_id   optional ids (in every record or in none; a nominal record has no deform_id);
    deform_id   without them objects are numbered in the order of their names, and deformations
                object by object, in the order of the records' paths

A record may give, instead of ``surface`` and ``contact``, ``samples``: an
``.npz`` of the scene's arrays already sampled in the normalised frame
(``points``, ``sdf``, ``normals``, ``closest``, ``surface``, ``contact``,
float32, as ``ssd_jax.data.Scene``), with ``scale`` (units per normalised
unit) and optionally ``offset`` ([x, y, z], units) of the object's transform
(``ssd_jax.data.transform``). That is what ``export_folder`` writes (units
"m", both ids, the transform when the dataset records offsets), and what
``import_folder`` takes as given, so a dataset exported and imported again
is the same dataset, array for array, by construction. An object's records
are either all scans or all samples.

Importing a scanned object: each surface and contact is brought into the
object's frame in metres (units, then the pose's inverse); the object is
normalised once over all its states' points (``normalising_transform``, the
simulator's rule), its offset and scale recorded (``Dataset.object_offsets``,
``Scene.scale``); each scene is sampled (``scans.sample_scan``) from the
random stream (seed, object id, 0 for the nominal scene, deform id + 1).
Scenes come in the order of object id, nominal first, then by deformation id.

Every refusal is a ``DataError`` on one line naming the file and the field:
a folder without records, a scan file (``.ply``, ``.obj``, ``.stl``, ``.npz``)
that no record names (its JSON is missing), a field unknown or of the wrong
type or shape (a force of 2 values), units that differ between records, an
object with no or two nominal scenes, an open mesh (its signed distance is
undefined), an empty cloud, a PLY whose header declares more than it holds
(``ssd_jax.data.ply``), and whatever ``Scene`` and ``Dataset`` refuse.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ssd_jax.data.checked_npz import REAL, ArraySpec, read_arrays
from ssd_jax.data.ply import read_ply_vertices
from ssd_jax.data.scans import MESH_SUFFIXES, Sampling, read_surface, sample_scan
from ssd_jax.data.scene import DataError, Dataset, Scene
from ssd_jax.data.transform import ObjectTransform, normalising_transform
from ssd_jax.io import read_json, write_json

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # metres per unit
COMMON_FIELDS = {"object", "units", "nominal", "force", "object_id", "deform_id"}
SCAN_FIELDS = COMMON_FIELDS | {"surface", "contact", "pose"}
SAMPLES_FIELDS = COMMON_FIELDS | {"samples", "scale", "offset"}
SCAN_FILE_SUFFIXES = MESH_SUFFIXES + (".npz",)
MAX_RECORD_BYTES = 16 << 20
MAX_CONTACT_POINTS = 100_000
RIGID_TOLERANCE = 1e-6
SAMPLES_LAYOUT = {
    "points": ArraySpec(REAL, ("m", 3)), "sdf": ArraySpec(REAL, ("m",)), "normals": ArraySpec(REAL, ("m", 3)),
    "closest": ArraySpec(REAL, ("m", 3)), "surface": ArraySpec(REAL, (None, 3)),
    "contact": ArraySpec(REAL, (None, 3)),
}


@dataclasses.dataclass(frozen=True)
class Record:
    """One scene's record, its fields checked (module docstring); lengths still in ``units``.

    surface, samples, contact_file: the files it names (None where absent); contact: (C, 3) points,
    from the record or ``contact_file`` (None for a samples record or a nominal scene); pose: (4, 4);
    force: (3,) newtons; scale, offset: a samples record's transform.
    """

    path: Path
    object: str
    units: str
    nominal: bool
    force: np.ndarray
    object_id: int | None = None
    deform_id: int | None = None
    surface: Path | None = None
    contact: np.ndarray | None = None
    contact_file: Path | None = None
    pose: np.ndarray | None = None
    samples: Path | None = None
    scale: float | None = None
    offset: np.ndarray | None = None

    @property
    def files(self) -> tuple[Path, ...]:
        """The files the record names."""
        return tuple(p for p in (self.surface, self.contact_file, self.samples) if p is not None)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _numbers(value, path: Path, field: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """A record's field as a float64 array of ``shape`` (None: any length, 1 or 2 dimensions); refused
    unless a (nested) list of finite numbers of that shape."""
    rows = value if len(shape) == 2 and isinstance(value, list) else [value]
    if not all(isinstance(row, list) and all(_is_number(v) for v in row) for row in rows):
        kind = "a list of numbers" if len(shape) == 1 else "a list of lists of numbers"
        raise DataError(f"{path}: field '{field}' must be {kind}, got {str(value)[:60]}")
    try:
        array = np.asarray(value, np.float64)
    except (ValueError, OverflowError):
        raise DataError(f"{path}: field '{field}' has rows of different lengths") from None
    if len(shape) == 1 and shape[0] is not None and array.shape != shape:
        raise DataError(f"{path}: field '{field}' has {len(array)} values, expected {shape[0]}")
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        expected = "(" + ", ".join("N" if n is None else str(n) for n in shape) + ")"
        raise DataError(f"{path}: field '{field}' has shape {array.shape}, expected {expected}")
    if not np.all(np.isfinite(array)):
        raise DataError(f"{path}: field '{field}' holds NaN/inf values")
    return array


def _named_file(document: dict, field: str, path: Path, root: Path) -> Path | None:
    """The file a field names, relative to the record's folder; refused unless inside ``root`` and present."""
    if field not in document:
        return None
    name = document[field]
    if not isinstance(name, str) or not name:
        raise DataError(f"{path}: field '{field}' must name a file, got {name!r}")
    named = (path.parent / name).resolve()
    if not named.is_relative_to(root):
        raise DataError(f"{path}: field '{field}' names {name}, outside the folder {root}")
    if not named.is_file():
        raise DataError(f"{path}: field '{field}' names {name}, but there is no such file")
    return named


def _rigid_pose(value, path: Path) -> np.ndarray:
    """(4, 4) pose of a record; refused unless a rotation and a translation above the row (0, 0, 0, 1)."""
    pose = _numbers(value, path, "pose", (4, 4))
    rotation = pose[:3, :3]
    rigid = np.allclose(rotation @ rotation.T, np.eye(3), atol=RIGID_TOLERANCE) and np.linalg.det(rotation) > 0
    if not rigid or not np.array_equal(pose[3], [0.0, 0.0, 0.0, 1.0]):
        raise DataError(f"{path}: field 'pose' is not a rigid transform (a rotation, a translation, and the last "
                        "row 0 0 0 1)")
    return pose


def _id(document: dict, field: str, path: Path) -> int | None:
    value = document.get(field)
    if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 0):
        raise DataError(f"{path}: field '{field}' must be a whole number >= 0, got {value!r}")
    return value


def _contact(document: dict, path: Path, root: Path) -> tuple[np.ndarray | None, Path | None]:
    """(points (C, 3), the file they came from) of a scan record's ``contact``: a list or a .ply file."""
    if "contact" not in document:
        return None, None
    if isinstance(document["contact"], str):
        named = _named_file(document, "contact", path, root)
        if named.suffix.lower() != ".ply":
            raise DataError(f"{path}: field 'contact' names {named.name}; a contact file is a .ply of points")
        points = read_ply_vertices(named)
    else:
        named, points = None, _numbers(document["contact"], path, "contact", (None, 3))
    if len(points) == 0 or len(points) > MAX_CONTACT_POINTS:
        raise DataError(f"{path}: field 'contact' holds {len(points)} points, expected 1 to {MAX_CONTACT_POINTS:,}")
    if not np.all(np.isfinite(points)):
        raise DataError(f"{path}: field 'contact' holds NaN/inf values")
    return points, named


def read_record(path: Path, root: Path) -> Record:
    """The scene record at ``path`` (a file below ``root``), its fields checked (module docstring)."""
    if path.stat().st_size > MAX_RECORD_BYTES:
        raise DataError(f"{path}: {path.stat().st_size:,} bytes, more than the {MAX_RECORD_BYTES:,} a record may "
                        "have (give many contact points as a .ply file)")
    try:
        document = read_json(path)
    except ValueError as error:
        raise DataError(str(error)) from None
    if not isinstance(document, dict):
        raise DataError(f"{path}: a scene record must be a JSON object of fields, got {type(document).__name__}")
    kind, allowed = ("samples", SAMPLES_FIELDS) if "samples" in document else ("scan", SCAN_FIELDS)
    unknown = sorted(set(document) - allowed)
    if unknown:
        raise DataError(f"{path}: field '{unknown[0]}' is not one of a {kind} record's: {', '.join(sorted(allowed))}")
    for field in ("object", "units") + (("samples", "scale") if kind == "samples" else ("surface",)):
        if field not in document:
            raise DataError(f"{path}: field '{field}' missing")
    name, units, nominal = document["object"], document["units"], document.get("nominal", False)
    if not isinstance(name, str) or not name.strip():
        raise DataError(f"{path}: field 'object' must be the object's name, got {name!r}")
    if units not in UNITS:
        raise DataError(f"{path}: field 'units' is {units!r}, expected one of {', '.join(UNITS)}")
    if not isinstance(nominal, bool):
        raise DataError(f"{path}: field 'nominal' must be true or false, got {nominal!r}")
    if nominal:
        for field in ("contact", "deform_id"):
            if field in document:
                raise DataError(f"{path}: field '{field}' given for a nominal scene, which has none")
        force = _numbers(document.get("force", [0.0, 0.0, 0.0]), path, "force", (3,))
    elif "force" not in document:
        raise DataError(f"{path}: field 'force' missing (a deformed scene's force, newtons; or mark the "
                        "undeformed scene \"nominal\": true)")
    else:
        force = _numbers(document["force"], path, "force", (3,))
    if "samples" in document:
        scale = document["scale"]
        if not _is_number(scale) or not np.isfinite(scale) or scale <= 0:
            raise DataError(f"{path}: field 'scale' must be a number > 0 ({units} per normalised unit), got {scale!r}")
        offset = _numbers(document["offset"], path, "offset", (3,)) if "offset" in document else None
        return Record(path, name, units, nominal, force, _id(document, "object_id", path),
                      _id(document, "deform_id", path), samples=_named_file(document, "samples", path, root),
                      scale=float(scale), offset=offset)
    contact, contact_file = _contact(document, path, root)
    if contact is None and not nominal:
        raise DataError(f"{path}: field 'contact' missing (a deformed scene's contact points)")
    pose = _rigid_pose(document["pose"], path) if "pose" in document else None
    return Record(path, name, units, nominal, force, _id(document, "object_id", path), _id(document, "deform_id", path),
                  surface=_named_file(document, "surface", path, root), contact=contact, contact_file=contact_file,
                  pose=pose)


def _check_folder(records: list[Record], root: Path) -> None:
    """Refuses mixed units, a scan file no record names, ids in some records only, an object's records
    mixing scans and samples, and an object without exactly one nominal scene."""
    first = records[0]
    for record in records:
        if record.units != first.units:
            raise DataError(f"{record.path}: field 'units' is '{record.units}', but {first.path} says "
                            f"'{first.units}'; one folder has one unit")
    named = {file for record in records for file in record.files}
    for path in sorted(root.rglob("*")):
        if path.suffix.lower() in SCAN_FILE_SUFFIXES and path.is_file() and path.resolve() not in named:
            raise DataError(f"{path}: no JSON record names this file (its scene needs a record, e.g. "
                            f"{path.with_suffix('.json').name}, with \"surface\": \"{path.name}\")")
    for field in ("object_id", "deform_id"):
        owners = [r for r in records if not (field == "deform_id" and r.nominal)]
        given = [getattr(r, field) is not None for r in owners]
        if any(given) and not all(given):
            lacking = owners[given.index(False)]
            raise DataError(f"{lacking.path}: field '{field}' missing, but other records give theirs (in every "
                            "record or in none)")
    for name in sorted({r.object for r in records}):
        mine = [r for r in records if r.object == name]
        if len({r.samples is None for r in mine}) > 1:
            raise DataError(f"{mine[0].path}: object '{name}' has scan records and samples records; one or the other")
        nominal = [r for r in mine if r.nominal]
        if len(nominal) != 1:
            found = ", ".join(str(r.path) for r in nominal) if nominal else "none"
            raise DataError(f"{mine[0].path}: object '{name}' needs exactly one nominal scene (a record with "
                            f"\"nominal\": true), found {found}")


def _ids(records: list[Record]) -> tuple[dict[str, int], list[int | None]]:
    """(object name -> id, each record's deformation id): as given, else numbered (module docstring)."""
    if records[0].object_id is not None:
        object_ids: dict[str, int] = {}
        for record in records:
            if object_ids.setdefault(record.object, record.object_id) != record.object_id:
                raise DataError(f"{record.path}: field 'object_id' is {record.object_id}, but other records of "
                                f"'{record.object}' give {object_ids[record.object]}")
        owners = {}
        for name, object_id in object_ids.items():
            if owners.setdefault(object_id, name) != name:
                raise DataError(f"field 'object_id' {object_id} names two objects, '{owners[object_id]}' and '{name}'")
    else:
        object_ids = {name: index for index, name in enumerate(sorted({r.object for r in records}))}
    if any(r.deform_id is not None for r in records):
        return object_ids, [r.deform_id for r in records]
    deformed = sorted((object_ids[r.object], position) for position, r in enumerate(records) if not r.nominal)
    deform_ids: list[int | None] = [None] * len(records)
    for deform_id, (_, position) in enumerate(deformed):
        deform_ids[position] = deform_id
    return object_ids, deform_ids


def _object_frame(record: Record) -> tuple[np.ndarray, np.ndarray, float]:
    """(rotation (3, 3), translation (3,), factor) taking a point x of the record's files to metres in the
    object's frame, (x @ rotation.T + translation) * factor: the pose's inverse, then the units."""
    if record.pose is None:
        return np.eye(3), np.zeros(3), UNITS[record.units]
    rotation, translation = record.pose[:3, :3], record.pose[:3, 3]
    return rotation.T, -rotation.T @ translation, UNITS[record.units]


def _scanned_object(records: list[Record], object_id: int, deform_ids: list[int | None], sampling: Sampling,
                    seed: int) -> tuple[list[Scene], ObjectTransform]:
    """The scenes of one scanned object (its records, and their deformation ids) and its transform."""
    surfaces = [read_surface(record.surface).mapped(*_object_frame(record)) for record in records]
    transform = normalising_transform(np.concatenate([s.vertices for s in surfaces]))
    scenes = []
    for record, deform_id, surface in zip(records, deform_ids, surfaces):
        rng = np.random.default_rng([seed, object_id, 0 if deform_id is None else deform_id + 1])
        normalised = dataclasses.replace(surface, vertices=transform.to_normalised(surface.vertices))
        try:
            query, dense = sample_scan(normalised, sampling, rng)
        except DataError as error:
            raise DataError(f"{record.surface}: {error}") from None
        rotation, translation, factor = _object_frame(record)
        contact = np.zeros((0, 3)) if record.contact is None else transform.to_normalised(
            (record.contact @ rotation.T + translation) * factor)
        scenes.append(_scene(record, object_id, deform_id, transform.scale, points=query.points, sdf=query.sdf,
                             normals=query.normals, closest=query.closest, surface=dense, contact=contact))
    return scenes, transform


def _sampled_object(records: list[Record], object_id: int,
                    deform_ids: list[int | None]) -> tuple[list[Scene], ObjectTransform | None]:
    """The scenes of one object given as samples, and its transform (None: no offset given)."""
    first = records[0]
    for record in records:
        same_offset = (record.offset is None) == (first.offset is None) and (
            record.offset is None or np.array_equal(record.offset, first.offset))
        if record.scale != first.scale or not same_offset:
            raise DataError(f"{record.path}: fields 'scale', 'offset' differ from {first.path}'s; one transform "
                            "per object")
    factor = UNITS[first.units]
    scenes = []
    for record, deform_id in zip(records, deform_ids):
        arrays = read_arrays(record.samples, SAMPLES_LAYOUT, kind="samples file")
        scenes.append(_scene(record, object_id, deform_id, first.scale * factor, **arrays))
    if first.offset is None:
        return scenes, None
    return scenes, ObjectTransform(first.scale * factor, tuple(float(v) for v in first.offset * factor))


def _scene(record: Record, object_id: int, deform_id: int | None, scale: float, **arrays) -> Scene:
    """A validated scene of a record; ``Scene``'s refusal named by the record's file."""
    try:
        return Scene(object_id=object_id, deform_id=deform_id, force=record.force, scale=scale, **arrays)
    except DataError as error:
        raise DataError(f"{record.path}: {error}") from None


def import_folder(folder: str | os.PathLike, sampling: Sampling = Sampling(), seed: int = 0) -> Dataset:
    """The dataset of a folder of scene records (module docstring); a DataError naming the file and field."""
    root = Path(folder).resolve()
    if not root.is_dir():
        raise DataError(f"{folder}: no such folder")
    paths = sorted(root.rglob("*.json"))
    if not paths:
        raise DataError(f"{folder}: no scene records (*.json files) in the folder or below it")
    records = [read_record(path, root) for path in paths]
    _check_folder(records, root)
    object_ids, deform_ids = _ids(records)
    scenes, transforms = [], {}
    for name, object_id in sorted(object_ids.items(), key=lambda item: item[1]):
        mine = [(r, d) for r, d in zip(records, deform_ids) if r.object == name]
        mine.sort(key=lambda pair: -1 if pair[1] is None else pair[1])
        chosen, chosen_ids = [r for r, _ in mine], [d for _, d in mine]
        if chosen[0].samples is None:
            object_scenes, transform = _scanned_object(chosen, object_id, chosen_ids, sampling, seed)
        else:
            object_scenes, transform = _sampled_object(chosen, object_id, chosen_ids)
        scenes += object_scenes
        transforms[object_id] = transform
    names = [""] * (max(object_ids.values()) + 1)
    for name, object_id in object_ids.items():
        names[object_id] = name
    offsets = _offsets(transforms, len(names), records)
    try:
        return Dataset(tuple(scenes), tuple(names), offsets)
    except DataError as error:
        raise DataError(f"{folder}: {error}") from None


def _offsets(transforms: dict[int, ObjectTransform | None], count: int, records: list[Record]) -> np.ndarray:
    """(count, 3) offsets of every object, or (0, 3) where none has one; refused where some have."""
    known = [t is not None for t in transforms.values()]
    if not any(known):
        return np.zeros((0, 3))
    if not all(known):
        lacking = next(r for r in records if r.samples is not None and r.offset is None)
        raise DataError(f"{lacking.path}: field 'offset' missing, but other objects of the folder have theirs "
                        "(every object or none)")
    offsets = np.zeros((count, 3))
    for object_id, transform in transforms.items():
        offsets[object_id] = transform.offset
    return offsets


def _scene_record(dataset: Dataset, scene: Scene, samples_name: str) -> dict:
    """The samples record ``export_folder`` writes for a scene."""
    names = dataset.object_names
    name = names[scene.object_id] if scene.object_id < len(names) and names[scene.object_id] else (
        f"object{scene.object_id}")
    record = {"object": name, "object_id": scene.object_id, "units": "m"}
    if scene.is_nominal:
        record["nominal"] = True
    else:
        record.update(deform_id=scene.deform_id, force=[float(v) for v in scene.force])
    record.update(samples=samples_name, scale=scene.scale)
    if len(dataset.object_offsets):
        record["offset"] = [float(v) for v in dataset.object_offsets[scene.object_id]]
    return record


def export_folder(dataset: Dataset, folder: str | os.PathLike) -> Path:
    """Writes ``dataset`` as a folder of samples records (module docstring), ``object{id}/nominal.json`` and
    ``object{id}/deformation{id}.json`` with their ``.npz``: into a new folder beside ``folder``, renamed
    into place when complete (``folder`` must be absent or empty). Returns the folder."""
    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise DataError(f"{folder}: exists and is not an empty folder; export into a new one")
    folder.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=folder.name + ".", suffix=".tmp", dir=folder.parent))
    try:
        for scene in dataset:
            stem = "nominal" if scene.is_nominal else f"deformation{scene.deform_id}"
            directory = temporary / f"object{scene.object_id}"
            directory.mkdir(exist_ok=True)
            np.savez_compressed(directory / f"{stem}.npz", **{field: getattr(scene, field) for field in SAMPLES_LAYOUT})
            write_json(_scene_record(dataset, scene, f"{stem}.npz"), directory / f"{stem}.json")
        os.chmod(temporary, 0o777 & ~_umask())
        os.replace(temporary, folder)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    return folder


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask
