"""VIRDO pickle: round trip, dtypes VIRDO's code accepts, hand-made files, and refusal of code."""

import builtins
import os
import pickle
import re
import sys

import numpy as np
import pytest

from ssd_jax.data import DataError, load, save, virdo_pickle
from tests.helpers import make_dataset

torch = pytest.importorskip("torch")

EXACT_FIELDS = ("points", "sdf", "normals", "contact", "force")


def brute_nearest(points: np.ndarray, surface: np.ndarray) -> np.ndarray:
    sq_dist = ((points[:, None].astype(np.float64) - surface[None]) ** 2).sum(-1)
    return surface[sq_dist.argmin(1)]


def test_round_trip_through_writer(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=3)
    loaded = load(save(dataset, tmp_path / "virdo.pickle"))
    assert [s.key for s in loaded] == [s.key for s in dataset]
    for original, copy in zip(dataset, loaded):
        assert copy.scale == original.scale
        for field in EXACT_FIELDS:
            assert np.array_equal(getattr(copy, field), getattr(original, field)), field
        on = original.on_surface
        np.testing.assert_array_equal(copy.surface, original.points[on])
        np.testing.assert_array_equal(copy.closest[on], original.points[on])
        np.testing.assert_array_equal(copy.closest, brute_nearest(copy.points, copy.surface))


def test_written_tensors_have_the_dtypes_virdo_accepts(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=2)
    path = save(dataset, tmp_path / "virdo.pkl")
    with open(path, "rb") as stream:
        data = pickle.load(stream)  # our own file, trusted
    assert set(data) == {"train", "test"}
    for split in ("train", "test"):
        assert set(data[split]) == {0, 1}
        assert set(data[split][1]) == {"nominal", 2, 3}
    nominal, deformed = data["train"][0]["nominal"], data["train"][0][1]
    num_points = dataset.nominal(0).points.shape[0]
    assert set(nominal) == {"coords", "normals", "gt", "scale"}
    assert set(deformed) == {"coords", "normals", "gt", "scale", "contact", "reaction"}
    assert nominal["coords"].dtype == torch.float32
    assert tuple(nominal["coords"].shape) == (1, num_points, 3)
    assert nominal["normals"].dtype == torch.float64
    assert nominal["gt"].dtype == torch.float64 and tuple(nominal["gt"].shape) == (1, num_points, 1)
    assert isinstance(nominal["scale"], float)
    assert deformed["contact"].dtype == torch.float64 and deformed["contact"].shape[0] == 1
    assert deformed["reaction"].dtype == torch.float64 and tuple(deformed["reaction"].shape) == (
        1,
        3,
    )
    np.testing.assert_array_equal(deformed["reaction"].numpy()[0], dataset.scene(0, 1).force)


def virdo_scene(rng, num_on: int, num_off: int, deformed: bool) -> dict:
    """A scene as VIRDO's readme describes it: float64 tensors, gt of shape (1, M, 3)."""
    coords = rng.uniform(-1, 1, (1, num_on + num_off, 3))
    gt = np.zeros((1, num_on + num_off, 3))
    gt[0, num_on:, 0] = rng.uniform(0.05, 0.5, num_off)
    gt[0, :, 1:] = rng.uniform(-1, 1, (num_on + num_off, 2))  # later columns are ignored
    scene = {
        "coords": torch.from_numpy(coords),
        "normals": torch.from_numpy(rng.normal(size=(1, num_on + num_off, 3))),
        "gt": torch.from_numpy(gt),
        "scale": np.float64(0.25),
    }
    if deformed:
        scene["contact"] = torch.from_numpy(coords[:, :4].copy())
        scene["reaction"] = torch.from_numpy(np.array([[1.0, -2.0, 0.5]]))
    return scene


def virdo_data(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        split: {
            0: {"nominal": virdo_scene(rng, 30, 20, False), 5: virdo_scene(rng, 30, 20, True)},
            1: {"nominal": virdo_scene(rng, 25, 10, False), 48: virdo_scene(rng, 25, 10, True)},
        }
        for split in ("train", "test")
    }


@pytest.mark.parametrize("protocol", (2, pickle.DEFAULT_PROTOCOL))
def test_reads_hand_made_virdo_pickle(tmp_path, protocol):
    data = virdo_data()
    path = tmp_path / "virdo_simul_dataset.pickle"
    with open(path, "wb") as stream:
        pickle.dump(data, stream, protocol=protocol)
    dataset = virdo_pickle.load_virdo(path)
    assert [s.key for s in dataset] == [(0, None), (0, 5), (1, None), (1, 48)]
    scene, raw = dataset.scene(1, 48), data["train"][1][48]
    np.testing.assert_array_equal(scene.points, raw["coords"].numpy()[0].astype(np.float32))
    np.testing.assert_array_equal(scene.sdf, raw["gt"].numpy()[0, :, 0].astype(np.float32))
    np.testing.assert_array_equal(scene.force, [1.0, -2.0, 0.5])
    assert scene.contact.shape == (4, 3) and scene.scale == 0.25
    assert scene.surface.shape == (25, 3)
    assert dataset.nominal(0).contact.shape == (0, 3) and not np.any(dataset.nominal(0).force)
    with_test = virdo_pickle.load_virdo(path, include_test=True)
    test_points = data["test"][1][48]["coords"].numpy()[0].astype(np.float32)
    np.testing.assert_array_equal(
        with_test.scene(1, 48).points, np.concatenate([scene.points, test_points])
    )
    assert with_test.scene(1, 48).surface.shape == (50, 3)


def test_reads_torch_save_files(tmp_path):
    path = tmp_path / "virdo.pkl"
    torch.save(virdo_data(), path)
    assert len(virdo_pickle.load_virdo(path)) == 4


class WritesMarker:
    """Unpickling this runs ``os.system('touch marker')``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class Evaluates:
    """Unpickling this runs ``eval`` of Python that creates ``marker``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (builtins.eval, (f"open({self.marker!r}, 'w').close()",))


class LoadsNestedStorage:
    """A tensor storage whose nested stream is a malicious pickle: torch's own
    ``_load_from_bytes`` would run it with ``weights_only=False``."""

    def __init__(self, payload: bytes):
        self.payload = payload

    def __reduce__(self):
        return (torch.storage._load_from_bytes, (self.payload,))


def smuggled(marker, kind: str) -> object:
    if kind == "os.system":
        return WritesMarker(marker)
    if kind == "builtins.eval":
        return Evaluates(marker)
    return LoadsNestedStorage(pickle.dumps(WritesMarker(marker)))


@pytest.mark.parametrize("kind", ("os.system", "builtins.eval", "nested storage"))
def test_malicious_pickle_is_refused_and_runs_nothing(tmp_path, kind):
    marker = tmp_path / "marker"
    data = virdo_data()
    data["train"][0][5]["contact"] = smuggled(marker, kind)
    path = tmp_path / "evil.pickle"
    with open(path, "wb") as stream:
        pickle.dump(data, stream)
    with pytest.raises(DataError, match=rf"{re.escape(str(path))}: refused to unpickle") as error:
        load(path)
    if kind != "nested storage":
        assert kind.split(".")[1] in str(error.value)
    assert not marker.exists()


def test_malicious_torch_save_file_is_refused(tmp_path):
    marker = tmp_path / "marker"
    path = tmp_path / "evil.pkl"
    torch.save({"train": {0: {"nominal": WritesMarker(marker)}}}, path)
    with pytest.raises(DataError, match="refused to unpickle"):
        load(path)
    assert not marker.exists()


def write_pickle(path, data):
    with open(path, "wb") as stream:
        pickle.dump(data, stream)
    return path


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda d: d["train"][1][48].pop("reaction"),
            r"train, object 1, deformation 48: missing field 'reaction'",
        ),
        (
            lambda d: d["train"][0]["nominal"].pop("gt"),
            r"train, object 0, nominal: missing field 'gt'",
        ),
        (
            lambda d: d["train"][0][5].update(coords=torch.zeros(1, 50, 2)),
            r"train, object 0, deformation 5: field 'coords' has shape \(50, 2\)",
        ),
        (
            lambda d: d["train"][0][5].update(gt=torch.ones(1, 50, 1)),
            r"train, object 0, deformation 5: field 'gt' has no on-surface points",
        ),
        (
            lambda d: d["train"][0][5]["normals"][0, 3, 1].fill_(float("nan")),
            r"train, object 0, deformation 5: field 'normals' holds 1 NaN/inf",
        ),
        (lambda d: d["train"][1].update({"bad": {}}), r"train, object 1: deformation key 'bad'"),
        (lambda d: d.pop("train"), r"expected a dict with keys \['train'\]"),
    ],
)
def test_errors_name_file_object_deformation_and_field(tmp_path, change, message):
    data = virdo_data()
    change(data)
    path = write_pickle(tmp_path / "broken.pickle", data)
    with pytest.raises(DataError, match=rf"{re.escape(str(path))}: {message}"):
        load(path)


def test_missing_test_scene_with_include_test(tmp_path):
    data = virdo_data()
    del data["test"][1][48]
    path = write_pickle(tmp_path / "partial.pickle", data)
    with pytest.raises(DataError, match=r"test: missing scene object 1, deformation 48"):
        virdo_pickle.load_virdo(path, include_test=True)


def test_truncated_and_garbage_files(tmp_path):
    path = write_pickle(tmp_path / "virdo.pickle", virdo_data())
    content = path.read_bytes()
    path.write_bytes(content[: len(content) // 2])
    with pytest.raises(DataError, match=rf"{re.escape(str(path))}: not a readable pickle"):
        load(path)
    path.write_bytes(b"this is not a pickle")
    with pytest.raises(DataError, match=re.escape(str(path))):
        load(path)


def test_missing_torch_says_how_to_install(tmp_path, monkeypatch):
    path = write_pickle(tmp_path / "virdo.pickle", {"train": {}})
    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(DataError, match=re.escape("pip install -e '.[virdo]'")):
        load(path)


def test_failed_save_keeps_existing_file(tmp_path, monkeypatch):
    path = save(make_dataset(1, 1), tmp_path / "virdo.pickle")
    before = path.read_bytes()

    def fail_halfway(data, stream, protocol):
        stream.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(virdo_pickle.pickle, "dump", fail_halfway)
    with pytest.raises(OSError, match="disk full"):
        save(make_dataset(2, 2), path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["virdo.pickle"]


def test_saved_file_has_ordinary_permissions(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    path = save(make_dataset(1, 1), tmp_path / "virdo.pkl")
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
