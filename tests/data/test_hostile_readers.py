"""Hostile and careless files for the two dataset readers (VIRDO pickle, native .npz): each one a clean
DataError.

Every test builds its file in a tmp dir, asserts the message names the file and
what is wrong, that the refusal is fast, and that the file is left as it was.
"""

import collections
import io
import pickle
import re
import struct
import subprocess
import sys
import time
import warnings
import zipfile

import numpy as np
import pytest

from ssd_jax.data import DataError, load, save
from ssd_jax.data import npz as npz_format
from ssd_jax.data import virdo_pickle
from tests.helpers import make_dataset

torch = pytest.importorskip("torch")

FAST_SECONDS = 5.0


def assert_refused(path, message: str, seconds: float = FAST_SECONDS) -> DataError:
    """Loads ``path``, expecting a DataError matching ``path: ... message`` within ``seconds``."""
    before = path.read_bytes()
    start = time.perf_counter()
    with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: .*{message}") as error:
        load(path)
    elapsed = time.perf_counter() - start
    assert elapsed < seconds, f"refused after {elapsed:.1f} s"
    assert path.read_bytes() == before
    return error.value


# VIRDO pickle


def tensor_scene(coords, gt, normals) -> dict:
    return {"coords": coords, "gt": gt, "normals": normals, "scale": 0.25}


def valid_scene(num_points: int = 40, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    gt = np.zeros((1, num_points, 1))
    gt[0, num_points // 2:, 0] = 0.1
    return tensor_scene(
        torch.from_numpy(rng.uniform(-1, 1, (1, num_points, 3))),
        torch.from_numpy(gt),
        torch.from_numpy(rng.normal(size=(1, num_points, 3))),
    )


def write_pickle(path, data, protocol=pickle.DEFAULT_PROTOCOL):
    with open(path, "wb") as stream:
        pickle.dump(data, stream, protocol=protocol)
    return path


def nested_tuple_key_pickle(depth: int, level: str) -> bytes:
    """A pickle of {'train': {0: {'nominal': {}}}} with a key ``depth`` tuples deep.

    ``level`` 'top' puts it beside 'train', 'object' among the object ids,
    'deformation' among one object's deformation keys. One byte per level (TUPLE1).
    """
    deep = b")" + b"\x85" * depth
    text = lambda s: b"X" + struct.pack("<I", len(s)) + s.encode()  # noqa: E731 - BINUNICODE
    scenes = b"}(" + text("nominal") + b"}" + (deep + b"}" if level == "deformation" else b"") + b"u"
    objects = b"}(K\x00" + scenes + (deep + b"}" if level == "object" else b"") + b"u"
    return b"\x80\x02}(" + text("train") + objects + (deep + b"}" if level == "top" else b"") + b"u."


def test_tuple_key_nested_a_million_deep_in_a_1_mb_file_is_refused_without_a_crash(tmp_path):
    path = tmp_path / "deep.pickle"
    path.write_bytes(nested_tuple_key_pickle(10**6, "top"))
    assert path.stat().st_size > 10**6
    program = (
        "import sys\nfrom ssd_jax.data import DataError, load\n"
        "try:\n    load(sys.argv[1])\nexcept DataError as error:\n    print(error)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", program, str(path)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.startswith(f"{path}: containers nested deeper than {virdo_pickle.MAX_DEPTH} levels")


def test_tuple_key_nested_1e5_deep_is_refused_without_recursion_error(tmp_path):
    path = tmp_path / "deep.pickle"
    path.write_bytes(nested_tuple_key_pickle(10**5, "deformation"))
    assert_refused(path, f"containers nested deeper than {virdo_pickle.MAX_DEPTH} levels")


def test_object_key_3000_deep_is_refused_without_recursion_error(tmp_path):
    path = tmp_path / "deep.pickle"
    path.write_bytes(nested_tuple_key_pickle(3000, "object"))
    assert_refused(path, f"containers nested deeper than {virdo_pickle.MAX_DEPTH} levels")


def test_shallow_tuple_key_is_refused_as_a_key_type(tmp_path):
    path = tmp_path / "tuple_key.pickle"
    path.write_bytes(nested_tuple_key_pickle(3, "object"))
    assert_refused(path, "refused to unpickle a dict key of type tuple")


def test_stride_0_tensor_of_2e5_identical_on_surface_points_is_refused_fast(tmp_path):
    count = 200_000
    one_point = lambda columns: torch.zeros(1, 1, columns, dtype=torch.float64).expand(1, count, columns)  # noqa: E731
    scene = tensor_scene(one_point(3), one_point(1), one_point(3))
    path = write_pickle(tmp_path / "stride0.pickle", {"train": {0: {"nominal": scene}}})
    assert path.stat().st_size < 10**5
    assert_refused(path, rf"a tensor of size \(1, {count}, 3\) with stride 0 on a dimension of {count} elements")


def test_1e12_point_stride_0_tensor_is_refused_without_memory_error(tmp_path):
    scene = valid_scene()
    scene["coords"] = torch.zeros(1, 1, 3).expand(1, 10**12, 3)
    path = write_pickle(tmp_path / "huge.pickle", {"train": {0: {"nominal": scene}}})
    assert_refused(path, r"a tensor of size \(1, 1000000000000, 3\) with stride 0")


def test_memo_billion_laughs_is_refused_while_reading(tmp_path):
    scene = valid_scene(num_points=1000)
    objects = {o: {"nominal": scene, **{d: scene for d in range(100 * o, 100 * o + 100)}} for o in range(100)}
    path = write_pickle(tmp_path / "laughs.pickle", {"train": objects, "test": objects})
    file_size = path.stat().st_size
    assert file_size < 200_000  # one scene stored, referenced 2 x 10,100 times
    limit = virdo_pickle.MAX_EXPANSION * file_size + virdo_pickle.EXPANSION_ALLOWANCE
    assert_refused(path, f"memo references expand the data past {limit} bytes")


def test_own_file_with_train_and_test_sharing_scenes_stays_within_the_expansion_limit(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=3)
    path = save(dataset, tmp_path / "own.pickle")
    with_test = virdo_pickle.load_virdo(path, include_test=True)
    assert [s.points.shape[0] for s in with_test] == [2 * s.points.shape[0] for s in dataset]


class SetsStateOnTensor:
    """Pickles as _rebuild_tensor_v2 of a 2-element storage followed by BUILD (Tensor.__setstate__)."""

    def __reduce__(self):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # TypedStorage deprecation
            storage = torch.zeros(2, dtype=torch.float64).storage()
        arguments = (storage, 0, (2,), (1,), False, collections.OrderedDict())
        state = (0, (1, 1500, 3), (4500, 3, 1))
        return (torch._utils._rebuild_tensor_v2, arguments, state)


def test_build_setstate_on_a_rebuilt_tensor_is_refused(tmp_path):
    scene = valid_scene()
    scene["coords"] = SetsStateOnTensor()
    path = write_pickle(tmp_path / "setstate.pickle", {"train": {0: {"nominal": scene}}})
    assert b"b" in path.read_bytes()  # BUILD opcode
    assert_refused(path, r"refused to unpickle BUILD \(__setstate__\) on a Tensor")


def test_overlapping_tensor_view_is_refused(tmp_path):
    scene = valid_scene()
    scene["coords"] = torch.as_strided(torch.zeros(42, dtype=torch.float64), (1, 40, 3), (120, 1, 1))
    path = write_pickle(tmp_path / "overlap.pickle", {"train": {0: {"nominal": scene}}})
    assert_refused(path, r"a tensor of size \(1, 40, 3\) with stride \(120, 1, 1\), whose elements overlap")


def test_length_field_beyond_the_file_is_refused_without_allocating(tmp_path):
    path = tmp_path / "bytes8.pickle"
    path.write_bytes(b"\x80\x04\x8e" + struct.pack("<Q", 2**40) + b"only a few bytes")
    assert_refused(path, f"not a readable pickle .*expected {2**40} bytes in a bytes8")


def storage_stream(values: np.ndarray) -> bytes:
    """The legacy torch.save stream pickle writes for a float64 storage of ``values``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # TypedStorage deprecation
        storage = torch.from_numpy(values).storage()
    return storage.__reduce__()[1][0]


class StorageFromStream:
    def __init__(self, stream: bytes):
        self.stream = stream

    def __reduce__(self):
        return (torch.storage._load_from_bytes, (self.stream,))


class TensorOfStorage:
    def __init__(self, stream: bytes, size: tuple):
        self.stream, self.size = stream, size

    def __reduce__(self):
        stride = (self.size[1] * 3, 3, 1)
        arguments = (StorageFromStream(self.stream), 0, self.size, stride, False, collections.OrderedDict())
        return (torch._utils._rebuild_tensor_v2, arguments)


def test_storage_declaring_more_elements_than_its_stream_holds_is_refused(tmp_path):
    stream = storage_stream(np.zeros(120))
    declared = b"Kx" + b"N" + b"t"  # BININT1 120, view metadata None, TUPLE: the persistent id's numel
    assert stream.count(declared) == 1
    lying = stream.replace(declared, b"J" + struct.pack("<i", 10**9) + b"Nt")
    scene = valid_scene()
    scene["coords"] = TensorOfStorage(lying, (1, 40, 3))
    path = write_pickle(tmp_path / "numel.pickle", {"train": {0: {"nominal": scene}}})
    assert_refused(path, "storage '[0-9]+' declares 1000000000 elements, more than the [0-9]+ bytes left")


def test_view_past_its_storage_is_refused(tmp_path):
    scene = valid_scene()
    scene["coords"] = TensorOfStorage(storage_stream(np.zeros(60)), (1, 40, 3))
    path = write_pickle(tmp_path / "past.pickle", {"train": {0: {"nominal": scene}}})
    assert_refused(path, r"a tensor of size \(1, 40, 3\) with stride .* outside its storage of 60 elements")


def test_torch_save_zip_record_smaller_than_its_storage_is_refused(tmp_path):
    source = tmp_path / "source.pkl"
    torch.save({"train": {0: {"nominal": valid_scene()}}}, source)
    path = tmp_path / "short_record.pkl"
    with zipfile.ZipFile(source) as original, zipfile.ZipFile(path, "w") as copy:
        for info in original.infolist():
            content = original.read(info)
            copy.writestr(info, content[:-8] if info.filename.endswith("/data/0") else content)
    assert_refused(path, r"zip record 'source/data/0' holds 952 bytes, its storage declares 120 DoubleStorage")


def with_packed_size(data: bytes, name: str, packed: int) -> bytes:
    """A zip's bytes with the central directory's packed size of record ``name`` replaced."""
    for record in re.finditer(rb"PK\x01\x02", data):
        start = record.start()
        name_length = struct.unpack_from("<H", data, start + 28)[0]
        if data[start + 46:start + 46 + name_length] == name.encode():
            return data[:start + 20] + struct.pack("<I", packed) + data[start + 24:]
    raise AssertionError(f"no record {name}")


def test_torch_save_zip_record_declaring_more_packed_bytes_than_the_file_is_refused(tmp_path):
    source = tmp_path / "source.pkl"
    torch.save({"train": {0: {"nominal": valid_scene()}}}, source)
    path = tmp_path / "packed.pkl"
    path.write_bytes(with_packed_size(source.read_bytes(), "source/data/1", 2**31 - 1))
    assert_refused(path, f"zip record 'source/data/1' declares {2**31 - 1} bytes, more than the file's")


def test_torch_save_zip_of_small_records_unpacking_to_many_storages_is_refused(tmp_path):
    source = tmp_path / "source.pkl"
    rng = np.random.default_rng(0)
    padding = torch.from_numpy(rng.normal(size=2**16))  # 512 KiB that do not compress
    zeros = [torch.zeros(2**16, dtype=torch.float64) for _ in range(64)]  # 512 KiB each, a few hundred packed
    torch.save({"train": {0: {"nominal": valid_scene()}}, "padding": padding, "zeros": zeros}, source)
    path = tmp_path / "many_records.pkl"
    with zipfile.ZipFile(source) as original, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as packed:
        for info in original.infolist():
            packed.writestr(info.filename, original.read(info))
    limit = virdo_pickle.MAX_EXPANSION * path.stat().st_size + virdo_pickle.EXPANSION_ALLOWANCE
    assert 64 * 2**19 > limit
    assert_refused(path, f"storage records unpack to more than {limit} bytes")


# npz


def rewrite_npz(source, target, change):
    """Copies an .npz with ``change(entries)`` applied to its dict of arrays."""
    with np.load(source) as archive:
        entries = {key: archive[key] for key in archive.files}
    change(entries)
    np.savez_compressed(target, **entries)
    return target


@pytest.fixture
def npz_file(tmp_path):
    """A valid .npz of 10 scenes (2 objects x nominal + 4 deformations)."""
    return save(make_dataset(num_objects=2, num_deformations=4), tmp_path / "valid.npz")


def test_object_id_0_9_is_refused_not_read_as_0(npz_file, tmp_path):
    path = rewrite_npz(npz_file, tmp_path / "float_id.npz", lambda e: e.update({"scene0/object_id": np.asarray(0.9)}))
    assert_refused(path, "field 'scene0/object_id' has dtype float64, expected an integer")


def test_num_scenes_3_of_10_is_refused_not_truncated(npz_file, tmp_path):
    path = rewrite_npz(npz_file, tmp_path / "three.npz", lambda e: e.update(num_scenes=np.asarray(3)))
    assert_refused(path, "field 'num_scenes' is 3, but the file holds 10 scenes, scene0 to scene9")


def test_num_scenes_beyond_the_scene_entries_is_a_missing_field(npz_file, tmp_path):
    path = rewrite_npz(npz_file, tmp_path / "eleven.npz", lambda e: e.update(num_scenes=np.asarray(11)))
    assert_refused(path, "missing field 'scene10/object_id'")


def test_vector_object_id_is_refused_without_type_error(npz_file, tmp_path):
    path = rewrite_npz(npz_file, tmp_path / "vector_id.npz", lambda e: e.update({"scene0/object_id": np.array([0, 1])}))
    assert_refused(path, r"field 'scene0/object_id' has shape \(2,\), expected \(\)")


def test_0_byte_npz_is_refused_without_eof_error(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    assert_refused(path, r"empty file \(0 bytes\), not a .npz archive")


def npy_declaring(shape: tuple, dtype: str, data: bytes) -> bytes:
    """An npy stream whose header declares ``shape`` and ``dtype`` followed by ``data``."""
    stream = io.BytesIO()
    header = {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_1_0(stream, header)
    return stream.getvalue() + data


def replace_entries(source, target, replacements: dict[str, bytes]):
    """Copies a zip, replacing the named records' bytes."""
    with zipfile.ZipFile(source) as original, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as copy:
        for info in original.infolist():
            copy.writestr(info.filename, replacements.get(info.filename, original.read(info)))
    return target


def test_npy_header_declaring_3e11_floats_is_refused_without_memory_error(npz_file, tmp_path):
    shape = (10**11, 3)
    header = npy_declaring(shape, "<f4", bytes(12 * 129))
    path = replace_entries(npz_file, tmp_path / "huge_header.npz", {"scene0/points.npy": header})
    limit = npz_format.MAX_UNPACKED_BYTES
    assert_refused(
        path,
        re.escape(f"field 'scene0/points' declares shape {shape} of float32, {12 * 10**11} bytes, "
                  f"more than the loader's limit of {limit}"),
    )


def test_npy_header_disagreeing_with_its_entry_is_refused(npz_file, tmp_path):
    header = npy_declaring((130, 3), "<f4", bytes(12 * 129))
    path = replace_entries(npz_file, tmp_path / "short.npz", {"scene0/points.npy": header})
    assert_refused(path, re.escape("field 'scene0/points' declares shape (130, 3) of float32 (1560 bytes), "
                                   "but its entry holds 1548 bytes"))


def test_1_mb_zip_bomb_unpacking_to_2e7_points_is_refused(npz_file, tmp_path):
    path = tmp_path / "bomb.npz"
    with (
        zipfile.ZipFile(npz_file) as original,
        zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as bomb,
    ):
        for info in original.infolist():
            if info.filename != "scene0/points.npy":
                bomb.writestr(info.filename, original.read(info))
        with bomb.open("scene0/points.npy", "w", force_zip64=True) as stream:
            np.lib.format.write_array(stream, np.broadcast_to(np.float32(0), (20_000_000, 3)))
    assert path.stat().st_size < 2 * 2**20
    assert_refused(path, f"unpacks to [0-9]+ bytes from {path.stat().st_size}, more than "
                         f"{npz_format.MAX_UNPACK_RATIO} times its size")


def test_complex_values_are_refused_not_cut_to_their_real_part(npz_file, tmp_path):
    def make_complex(entries):
        entries["scene0/points"] = entries["scene0/points"] + 1j

    path = rewrite_npz(npz_file, tmp_path / "complex.npz", make_complex)
    assert_refused(path, "field 'scene0/points' has dtype complex64, expected real numbers")


def test_unexpected_and_duplicate_entries_are_refused(npz_file, tmp_path):
    extra = rewrite_npz(npz_file, tmp_path / "extra.npz", lambda e: e.update(notes=np.asarray(1)))
    assert_refused(extra, "unexpected entry 'notes.npy'")
    twice = tmp_path / "twice.npz"
    with zipfile.ZipFile(npz_file) as original, zipfile.ZipFile(twice, "w") as copy:
        for info in original.infolist():
            copy.writestr(info.filename, original.read(info))
        with pytest.warns(UserWarning, match="Duplicate name"):
            copy.writestr("scene1/sdf.npy", original.read("scene1/sdf.npy"))
    assert_refused(twice, "entry 'scene1/sdf.npy' appears twice")


def test_deform_id_below_minus_1_is_refused_not_read_as_nominal(npz_file, tmp_path):
    path = rewrite_npz(npz_file, tmp_path / "negative.npz", lambda e: e.update({"scene1/deform_id": np.asarray(-5)}))
    assert_refused(path, r"field 'scene1/deform_id' is -5, expected -1 \(nominal\) or >= 0")


def test_negative_object_id_names_its_scene(npz_file, tmp_path):
    path = rewrite_npz(npz_file, tmp_path / "negative.npz", lambda e: e.update({"scene3/object_id": np.asarray(-1)}))
    assert_refused(path, "field 'scene3/object_id' is -1, expected >= 0")


def test_npz_entry_declaring_more_packed_bytes_than_the_file_is_refused(npz_file, tmp_path):
    path = tmp_path / "packed.npz"
    path.write_bytes(with_packed_size(npz_file.read_bytes(), "scene2/sdf.npy", 2**31 - 1))
    assert_refused(path, f"entry 'scene2/sdf.npy' declares {2**31 - 1} packed bytes, more than the file's")
