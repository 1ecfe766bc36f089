"""Folders of scans into datasets and back (``ssd_jax.data.folder``, ``python -m ssd_jax.data``): the simulator's
tiny dataset through a folder and back, scans against analytic shapes, and each refusal naming its file and field
with nothing written."""

import json

import numpy as np
import pytest
import trimesh

from ssd_jax.data import Dataset, load, save
from ssd_jax.data import __main__ as data_cli
from ssd_jax.data import folder as folder_module
from ssd_jax.data.folder import export_folder, import_folder
from ssd_jax.data.scans import Sampling
from ssd_jax.data.transform import NORMALISED_EXTENT
from ssd_jax.sim import generate
from tests import bent_beam
from tests.helpers import make_dataset
from tests.helpers_files import digests

SMALL = Sampling(on_surface=300, near=300, uniform=200, surface=500)
SMALL_OPTIONS = ["--on-surface", "300", "--near", "300", "--uniform", "200", "--surface", "500"]
ARRAYS = ("points", "sdf", "normals", "closest", "surface", "contact", "force")


@pytest.fixture(scope="module")
def tiny():
    return generate("tiny", seed=0, progress=False)


def assert_identical(expected: Dataset, got: Dataset) -> None:
    """Scene by scene: ids, scale, force and every array exactly equal, names and offsets too."""
    assert got.object_names == expected.object_names
    np.testing.assert_array_equal(got.object_offsets, expected.object_offsets)
    assert [s.key for s in got] == [s.key for s in expected]
    for want, have in zip(expected, got):
        assert have.scale == want.scale
        for field in ARRAYS:
            np.testing.assert_array_equal(getattr(have, field), getattr(want, field), err_msg=f"{want.label} {field}")


def test_the_simulators_tiny_dataset_exported_and_imported_is_the_same_dataset(tiny, tmp_path):
    save(tiny, tmp_path / "tiny.npz")
    data_cli.main(["export", str(tmp_path / "tiny.npz"), str(tmp_path / "folder")])
    data_cli.main(["import", str(tmp_path / "folder"), "--out", str(tmp_path / "back.npz")])
    assert_identical(tiny, load(tmp_path / "back.npz"))
    record = json.loads((tmp_path / "folder" / "object1" / "deformation5.json").read_text())
    assert record["object"] == "deep_spoon" and record["units"] == "m" and "offset" not in record


def test_object_offsets_round_trip_through_a_folder(tiny, tmp_path):
    placed = Dataset(tiny.scenes, tiny.object_names, [[0.25, -0.5, 1.125], [3.0, 0.0, -2.0]])
    assert_identical(placed, import_folder(export_folder(placed, tmp_path / "folder")))


def test_a_dataset_without_names_exports_objects_by_id(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=2)
    unnamed = Dataset(dataset.scenes)
    assert import_folder(export_folder(unnamed, tmp_path / "folder")).object_names == ("object0", "object1")


def test_export_refuses_a_folder_that_holds_files(tiny, tmp_path):
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="exists and is not an empty folder"):
        export_folder(tiny, tmp_path / "folder")
    assert digests(tmp_path) == {"folder/notes.txt": digests(tmp_path)["folder/notes.txt"]}


def test_an_export_that_fails_half_way_leaves_nothing(tiny, tmp_path, monkeypatch):
    written = []

    def failing(document, path, **options):
        if len(written) == 3:
            raise OSError("disk full")
        written.append(path)

    monkeypatch.setattr(folder_module, "write_json", failing)
    with pytest.raises(OSError, match="disk full"):
        export_folder(tiny, tmp_path / "folder")
    assert list(tmp_path.iterdir()) == []


def box_sdf(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(N,) exact signed distance of (N, 3) points to the axis-aligned box [low, high]."""
    centre, half = (low + high) / 2, (high - low) / 2
    q = np.abs(points - centre) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


POSE = np.array([[0.0, 0.0, 1.0, 500.0], [0.0, 1.0, 0.0, -20.0], [-1.0, 0.0, 0.0, 300.0], [0, 0, 0, 1]])  # mm


def write_box_scene(folder, stem: str, low_mm, high_mm, **record) -> None:
    """A box scan in millimetres, written in the frame ``POSE`` takes the object's frame to."""
    box = trimesh.creation.box(bounds=np.array([low_mm, high_mm], float))
    box.apply_transform(POSE)
    box.export(folder / f"{stem}.stl")
    document = {"object": "block", "units": "mm", "surface": f"{stem}.stl", "pose": POSE.tolist(), **record}
    (folder / f"{stem}.json").write_text(json.dumps(document))


def test_a_posed_box_in_millimetres_gets_its_analytic_transform_sdf_and_contact(tmp_path):
    write_box_scene(tmp_path, "rest", [-20, -5, 0], [20, 5, 200], nominal=True)
    contact_mm = np.array([0.0, -5.0, 180.0, 1.0])
    write_box_scene(tmp_path, "pulled", [-20, -5, 0], [20, 5, 220], force=[0.0, 1.5, -0.25],
                    contact=[(POSE @ contact_mm)[:3].tolist()])
    dataset = import_folder(tmp_path, SMALL)
    scale = 0.11 / NORMALISED_EXTENT  # the largest half-extent over both states, 110 mm, maps to 0.9
    np.testing.assert_allclose(dataset.object_offsets, [[0.0, 0.0, 0.11]], atol=1e-7)
    for scene, high_z in zip(dataset, (0.2, 0.22)):
        assert scene.scale == pytest.approx(scale, rel=1e-6)
        metres = lambda p: p * scene.scale + dataset.object_offsets[0]  # noqa: E731
        low, high = np.array([-0.02, -0.005, 0.0]), np.array([0.02, 0.005, high_z])
        np.testing.assert_allclose(scene.sdf * scene.scale, box_sdf(metres(scene.points), low, high), atol=1e-6)
        np.testing.assert_allclose(box_sdf(metres(scene.closest), low, high), 0.0, atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(scene.points - scene.closest, axis=1), np.abs(scene.sdf),
                                   atol=1e-5)
    pulled = dataset.scene(0, 0)
    np.testing.assert_array_equal(pulled.force, np.float32([0.0, 1.5, -0.25]))
    np.testing.assert_allclose(metres(pulled.contact), [[0.0, -0.005, 0.18]], atol=1e-7)


def write_cloud(path, points: np.ndarray, normals: np.ndarray) -> None:
    """An ascii PLY point cloud with vertex normals."""
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(points)}\n"
              + "".join(f"property float {name}\n" for name in ("x", "y", "z", "nx", "ny", "nz")) + "end_header\n")
    np.savetxt(path, np.hstack([points, normals]), header=header.rstrip("\n"), comments="")


def sphere_cloud(radius: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) points of a sphere about the origin, metres (a Fibonacci lattice), and their normals."""
    k = np.arange(count) + 0.5
    polar, azimuth = np.arccos(1 - 2 * k / count), np.pi * (1 + 5**0.5) * k
    normals = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)
    return radius * normals, normals


def test_a_point_cloud_with_normals_gets_its_sdf_within_the_clouds_spacing(tmp_path):
    for stem, radius, record in (("rest", 0.05, {"nominal": True}),
                                 ("pressed", 0.055, {"force": [0, 0, 1], "contact": [[0, 0, -0.055]]})):
        write_cloud(tmp_path / f"{stem}.ply", *sphere_cloud(radius, 4000))
        (tmp_path / f"{stem}.json").write_text(json.dumps({"object": "ball", "units": "m", "surface": f"{stem}.ply",
                                                            **record}))
    dataset = import_folder(tmp_path, SMALL)
    spacing = np.sqrt(4 * np.pi * 0.055**2 / 4000)  # metres between neighbouring cloud points
    for scene, radius in zip(dataset, (0.05, 0.055)):
        metres = scene.points * scene.scale + dataset.object_offsets[0]
        truth = np.linalg.norm(metres, axis=1) - radius
        assert np.max(np.abs(scene.sdf * scene.scale - truth)) < spacing
        away = np.abs(truth) > spacing
        assert np.all(np.sign(scene.sdf[away]) == np.sign(truth[away]))


@pytest.fixture
def beam_folder(tmp_path):
    return bent_beam.write_folder(tmp_path / "scans")


def test_the_bent_beam_imports_with_its_records_ids_and_forces(beam_folder, tmp_path):
    data_cli.main(["import", str(beam_folder), "--out", str(tmp_path / "beam.npz"), *SMALL_OPTIONS])
    dataset = load(tmp_path / "beam.npz")
    assert dataset.object_names == ("beam",) and [s.deform_id for s in dataset] == [None, 0, 1, 2, 3]
    for scene in dataset.deformed():
        force_y = bent_beam.FORCES[scene.deform_id]
        assert scene.force.tolist() == [0.0, force_y, 0.0]
        metres = scene.surface * scene.scale + dataset.object_offsets[0]
        low, high = bent_beam.bounds(force_y)
        assert np.all(metres >= low - 1e-6) and np.all(metres <= high + 1e-6)


def replace_surface(folder, stem: str, name: str, data: bytes) -> None:
    """Replaces a press's STL by the file ``name`` holding ``data``, its record naming it."""
    (folder / "beam" / f"{stem}.stl").unlink()
    (folder / "beam" / name).write_bytes(data)
    edit_record(folder, stem, surface=name)


def edit_record(folder, stem: str, **changes) -> None:
    path = folder / "beam" / f"{stem}.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def open_mesh(folder) -> str:
    mesh = bent_beam.bent_beam(1.0)
    mesh.apply_scale(1000.0)
    trimesh.Trimesh(mesh.vertices, mesh.faces[:-1]).export(folder / "beam" / "press_2.stl")
    return "press_2.stl: field 'surface': an open mesh (3 boundary edges"


def missing_json(folder) -> str:
    (folder / "beam" / "press_1.json").unlink()
    return "press_1.stl: no JSON record names this file"


def two_forces(folder) -> str:
    edit_record(folder, "press_0", force=[0.0, 2.0])
    return "press_0.json: field 'force' has 2 values, expected 3"


def mixed_units(folder) -> str:
    edit_record(folder, "press_3", units="m")
    return "press_3.json: field 'units' is 'm', but"


def empty_cloud(folder) -> str:
    header = "ply\nformat ascii 1.0\nelement vertex 0\n" + "".join(
        f"property float {n}\n" for n in ("x", "y", "z", "nx", "ny", "nz")) + "end_header\n"
    replace_surface(folder, "press_1", "press_1.ply", header.encode())
    return "press_1.ply: field 'surface': an empty point cloud (0 vertices)"


def declared_two_gigabytes(folder) -> str:
    header = b"ply\nformat binary_little_endian 1.0\nelement vertex 178956971\nproperty float x\n" \
             b"property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    replace_surface(folder, "press_1", "press_1.ply", header + bytes(100))
    return "press_1.ply: PLY header declares 178,956,971 vertices (2,147,483,652 bytes"


def no_nominal(folder) -> str:
    (folder / "beam" / "nominal.json").unlink()
    (folder / "beam" / "nominal.stl").unlink()
    return "object 'beam' needs exactly one nominal scene"


def no_contact(folder) -> str:
    path = folder / "beam" / "press_2.json"
    record = json.loads(path.read_text())
    del record["contact"]
    path.write_text(json.dumps(record))
    return "press_2.json: field 'contact' missing"


@pytest.mark.parametrize("breaks", [missing_json, two_forces, open_mesh, mixed_units, empty_cloud,
                                    declared_two_gigabytes, no_nominal, no_contact])
def test_a_bad_folder_is_refused_in_one_line_naming_the_file_and_field_and_writes_nothing(beam_folder, tmp_path,
                                                                                          breaks):
    expected = breaks(beam_folder)
    out = tmp_path / "out" / "data.npz"
    out.parent.mkdir()
    out.write_bytes(b"the previous dataset")
    before = digests(out.parent)
    with pytest.raises(SystemExit) as refusal:
        data_cli.main(["import", str(beam_folder), "--out", str(out), *SMALL_OPTIONS])
    message = str(refusal.value)
    assert message.startswith("error: ") and "\n" not in message
    assert expected in message, message
    assert digests(out.parent) == before


def test_import_writes_only_npz_which_records_the_transform(beam_folder, tmp_path, capsys):
    with pytest.raises(SystemExit) as refusal:
        data_cli.main(["import", str(beam_folder), "--out", str(tmp_path / "data.pickle")])
    assert refusal.value.code == 2 and "written as .npz" in capsys.readouterr().err
