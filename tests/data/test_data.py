"""Scene/Dataset validation and the native .npz format: clear errors, exact round trip, safety."""

import os
import re
import zipfile

import numpy as np
import pytest

from ssd_jax.data import DataError, Dataset, load, save
from ssd_jax.data import npz as npz_format
from tests.helpers import make_dataset, make_sphere_scene

ARRAY_FIELDS = ("points", "sdf", "normals", "closest", "surface", "contact", "force")


@pytest.fixture
def deformed_scene():
    return make_sphere_scene(1, 7, np.array([0.5, -1.0, 2.0]), np.random.default_rng(0))


@pytest.fixture
def nominal_scene():
    return make_sphere_scene(1, None, np.zeros(3), np.random.default_rng(1))


def wrong_shape(value: np.ndarray) -> np.ndarray:
    """The same data with one column or entry too many."""
    if value.ndim == 1:
        return np.concatenate([value, value[:1]])
    return np.concatenate([value, value[:, :1]], axis=1)


@pytest.mark.parametrize("field", ARRAY_FIELDS)
def test_wrong_shape_names_scene_and_field(deformed_scene, field):
    with pytest.raises(DataError, match=rf"object 1, deformation 7: field '{field}' has shape"):
        deformed_scene.replace(**{field: wrong_shape(getattr(deformed_scene, field))})


@pytest.mark.parametrize("field", ("points", "normals", "closest", "surface", "contact", "force"))
@pytest.mark.parametrize("bad_value", (np.nan, np.inf, -np.inf))
def test_non_finite_values_name_scene_and_field(deformed_scene, field, bad_value):
    value = getattr(deformed_scene, field).copy()
    value.flat[1] = bad_value
    with pytest.raises(
        DataError, match=rf"object 1, deformation 7: field '{field}' holds 1 NaN/inf"
    ):
        deformed_scene.replace(**{field: value})


def test_nan_sdf_is_refused(deformed_scene):
    sdf = deformed_scene.sdf.copy()
    sdf[-1] = np.nan
    with pytest.raises(DataError, match=r"object 1, deformation 7: field 'sdf' holds 1 NaN/inf"):
        deformed_scene.replace(sdf=sdf)


def test_no_on_surface_points(deformed_scene):
    with pytest.raises(DataError, match=r"object 1, deformation 7: field 'sdf' has no on-surface"):
        deformed_scene.replace(sdf=np.full_like(deformed_scene.sdf, 0.1))


def test_non_zero_force_on_nominal(nominal_scene):
    with pytest.raises(DataError, match=r"object 1, nominal: field 'force' .* zero force"):
        nominal_scene.replace(force=np.array([0.0, 1e-3, 0.0]))


def test_empty_contact_on_deformed(deformed_scene):
    with pytest.raises(DataError, match=r"object 1, deformation 7: field 'contact' is empty"):
        deformed_scene.replace(contact=np.zeros((0, 3)))


def test_bad_scalar_fields(deformed_scene):
    with pytest.raises(DataError, match=r"object 1, deformation 7: field 'scale'"):
        deformed_scene.replace(scale=0.0)
    with pytest.raises(DataError, match=r"object 1: field 'deform_id'"):
        deformed_scene.replace(deform_id="7")
    with pytest.raises(DataError, match=r"field 'object_id'"):
        deformed_scene.replace(object_id=-1)


def test_fields_become_float32(deformed_scene):
    scene = deformed_scene.replace(points=deformed_scene.points.astype(np.float64))
    assert all(getattr(scene, field).dtype == np.float32 for field in ARRAY_FIELDS)


def test_duplicate_scene_ids(deformed_scene, nominal_scene):
    with pytest.raises(DataError, match=r"duplicate scene ids: object 1, deformation 7"):
        Dataset((nominal_scene, deformed_scene, deformed_scene))


def test_duplicate_deformation_id_across_objects(deformed_scene):
    other_object = make_sphere_scene(2, 7, np.array([1.0, 0.0, 0.0]), np.random.default_rng(2))
    with pytest.raises(
        DataError, match=r"duplicate deformation id 7, used by object 1 and object 2"
    ):
        Dataset((deformed_scene, other_object))


def test_npz_round_trip_is_bitwise(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=3)
    loaded = load(save(dataset, tmp_path / "data.npz"))
    assert loaded.object_names == dataset.object_names
    assert [s.key for s in loaded] == [s.key for s in dataset]
    for original, copy in zip(dataset, loaded):
        assert copy.scale == original.scale
        for field in ARRAY_FIELDS:
            a, b = getattr(original, field), getattr(copy, field)
            assert a.dtype == b.dtype == np.float32 and a.shape == b.shape
            assert a.tobytes() == b.tobytes(), field


def rewrite_npz(source, target, change):
    """Copies an .npz with ``change(entries)`` applied to its dict of arrays."""
    with np.load(source) as archive:
        entries = {key: archive[key] for key in archive.files}
    change(entries)
    np.savez(target, **entries)


def test_missing_field_names_file_and_field(tmp_path):
    path = save(make_dataset(1, 2), tmp_path / "data.npz")
    broken = tmp_path / "broken.npz"
    rewrite_npz(path, broken, lambda entries: entries.pop("scene1/normals"))
    expected = rf"{re.escape(str(broken))}: missing field 'scene1/normals'"
    with pytest.raises(DataError, match=expected):
        load(broken)


def test_invalid_scene_in_file_names_file_scene_and_field(tmp_path):
    path = save(make_dataset(1, 2), tmp_path / "data.npz")
    broken = tmp_path / "broken.npz"

    def poison(entries):
        entries["scene2/points"] = entries["scene2/points"].copy()
        entries["scene2/points"][0, 0] = np.nan

    rewrite_npz(path, broken, poison)
    expected = rf"{re.escape(str(broken))}: object 0, deformation 1: field 'points' holds"
    with pytest.raises(DataError, match=expected):
        load(broken)


def test_truncated_file(tmp_path):
    path = save(make_dataset(1, 2), tmp_path / "data.npz")
    content = path.read_bytes()
    path.write_bytes(content[: len(content) // 2])
    with pytest.raises(DataError, match=re.escape(str(path))):
        load(path)


def test_not_a_zip(tmp_path):
    path = tmp_path / "data.npz"
    path.write_text("points,sdf\n0,0\n")
    with pytest.raises(DataError, match=rf"{re.escape(str(path))}: not a readable .npz"):
        load(path)


class WritesMarker:
    """Unpickling this would create ``marker``: proves whether a pickle was run."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickled_object_array_is_refused_and_not_run(tmp_path):
    path = save(make_dataset(1, 1), tmp_path / "data.npz")
    marker = tmp_path / "marker"
    broken = tmp_path / "broken.npz"

    def smuggle(entries):
        entries["scene0/points"] = np.array([WritesMarker(marker)], dtype=object)

    rewrite_npz(path, broken, smuggle)
    with pytest.raises(DataError, match=re.escape(str(broken))):
        load(broken)
    assert not marker.exists()


def test_failed_save_keeps_existing_file(tmp_path, monkeypatch):
    path = save(make_dataset(1, 1), tmp_path / "data.npz")
    before = path.read_bytes()

    def fail_halfway(stream, **entries):
        stream.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(npz_format.np, "savez_compressed", fail_halfway)
    with pytest.raises(OSError, match="disk full"):
        save(make_dataset(2, 2), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.npz"]
    with zipfile.ZipFile(path) as archive:
        assert archive.testzip() is None


def test_unknown_suffix(tmp_path):
    with pytest.raises(DataError, match="unknown dataset format"):
        load(tmp_path / "data.csv")
    with pytest.raises(DataError, match="no such file"):
        load(tmp_path / "missing.npz")


def test_saved_file_has_ordinary_permissions(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    path = save(make_dataset(1, 1), tmp_path / "data.npz")
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
