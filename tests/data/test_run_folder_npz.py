"""A run folder's own .npz files (the scene records ``scene_memory.npz``, ``trivial_contacts.npz``) are read
through the checked reader: each hostile or damaged file is one DataError naming the file and the field,
refused before anything it declares is allocated or unpacked, and left as it was.
"""

from __future__ import annotations

import io
import re
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from ssd_jax import retrieval
from ssd_jax.data import DataError
from ssd_jax.data.checked_npz import MAX_UNPACK_RATIO, MAX_UNPACKED_BYTES
from ssd_jax.ssd.train import TRIVIAL_CONTACTS_FILE, load_trivial_contacts, save_trivial_contacts
from tests.helpers import make_dataset

FAST_SECONDS = 2.0
ZERO_CHUNK = 1 << 20
STORED, DEFLATED = 0, 8  # zip compression methods
POINTS_PER_CHUNKS = 32_768  # 8 x 32,768 x 3 float32 are 3 chunks of zeros: (8, P, 3) fills whole chunks


def npy_bytes(array: np.ndarray) -> bytes:
    stream = io.BytesIO()
    np.lib.format.write_array(stream, array, allow_pickle=False)
    return stream.getvalue()


def npy_header(shape: tuple, dtype: str) -> bytes:
    """An npy header declaring ``shape`` and ``dtype``, no data."""
    stream = io.BytesIO()
    np.lib.format.write_array_header_1_0(stream, {"descr": np.dtype(dtype).str, "fortran_order": False,
                                                  "shape": shape})
    return stream.getvalue()


class Zeros:
    """An entry of ``prefix`` then ``count`` zero bytes, deflated (a zip bomb when ``count`` is large)."""

    def __init__(self, prefix: bytes, count: int):
        assert count % ZERO_CHUNK == 0
        self.prefix, self.count = prefix, count

    def deflated(self) -> tuple[bytes, int, int]:
        """(deflate stream, CRC-32, unpacked size), built from one compressed chunk of zeros repeated:
        after a full flush the compressor starts afresh, so equal chunks give equal bytes."""
        compressor = zlib.compressobj(9, zlib.DEFLATED, -15)
        head = compressor.compress(self.prefix) + compressor.flush(zlib.Z_FULL_FLUSH)
        zeros = bytes(ZERO_CHUNK)
        chunk = compressor.compress(zeros) + compressor.flush(zlib.Z_FULL_FLUSH)
        assert compressor.compress(zeros) + compressor.flush(zlib.Z_FULL_FLUSH) == chunk
        crc = zlib.crc32(self.prefix)
        for _ in range(self.count // ZERO_CHUNK):
            crc = zlib.crc32(zeros, crc)
        stream = head + chunk * (self.count // ZERO_CHUNK) + compressor.flush(zlib.Z_FINISH)
        return stream, crc, len(self.prefix) + self.count


def write_zip(path: Path, entries: dict[str, bytes | Zeros]) -> Path:
    """A zip of ``entries``: bytes stored as they are, ``Zeros`` deflated (no zip64: sizes under 4 GiB)."""
    local, central = bytearray(), bytearray()
    for name, entry in entries.items():
        if isinstance(entry, Zeros):
            (data, crc, size), method = entry.deflated(), DEFLATED
        else:
            data, crc, size, method = entry, zlib.crc32(entry), len(entry), STORED
        encoded = name.encode()
        offset = len(local)
        local += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0x21, crc, len(data), size,
                             len(encoded), 0) + encoded + data
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0, 0x21, crc, len(data),
                               size, len(encoded), 0, 0, 0, 0, 0, offset) + encoded
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(entries), len(entries), len(central), len(local), 0)
    path.write_bytes(bytes(local + central + end))
    return path


def assert_refused(load, path: Path, message: str) -> None:
    """``load()`` raises a DataError whose message is ``path: ...message...``, fast; the file is unchanged."""
    before = path.read_bytes()
    start = time.perf_counter()
    with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: .*{message}") as error:
        load()
    assert time.perf_counter() - start < FAST_SECONDS
    assert "\n" not in str(error.value)
    assert path.read_bytes() == before


# the scene records (SSD's scene memory, the nearest lookup's library)


@pytest.fixture
def records_arrays() -> dict[str, np.ndarray]:
    """The arrays of a valid record of 6 scenes (2 objects), 16 points kept per scene."""
    records = retrieval.build_records(make_dataset(num_objects=2, num_deformations=2).scenes, 16, 0)
    return {name: getattr(records, name) for name in retrieval.FIELDS}


def records_file(directory: Path, arrays: dict[str, np.ndarray], **replaced: bytes | Zeros) -> Path:
    """``scene_memory.npz`` in ``directory`` holding ``arrays``, with some entries' bytes replaced."""
    entries = {f"{name}.npy": npy_bytes(array) for name, array in arrays.items()}
    entries.update({f"{name}.npy": entry for name, entry in replaced.items()})
    return write_zip(directory / retrieval.RECORDS_FILE, entries)


def load_records(path: Path):
    return lambda: retrieval.load_records(path)


def test_valid_records_read_back_equal(tmp_path, records_arrays):
    path = records_file(tmp_path, records_arrays)
    records = retrieval.load_records(path)
    for name, array in records_arrays.items():
        assert np.array_equal(getattr(records, name), array) and getattr(records, name).dtype == array.dtype


def test_records_header_declaring_8_by_1e12_by_3_floats_is_refused_without_allocating(tmp_path, records_arrays):
    path = records_file(tmp_path, records_arrays, surface=npy_header((8, 10**12, 3), "<f4") + bytes(64))
    declared = 8 * 10**12 * 3 * 4
    assert_refused(load_records(path), path, re.escape(
        f"field 'surface' declares shape (8, 1000000000000, 3) of float32, {declared} bytes, more than the "
        f"loader's limit of {MAX_UNPACKED_BYTES}"))


def surface_of_zeros(points: int) -> Zeros:
    """A deflated ``surface`` entry of (8, points, 3) float32 zeros, its header true to its data."""
    assert points % POINTS_PER_CHUNKS == 0
    return Zeros(npy_header((8, points, 3), "<f4"), 8 * points * 3 * 4)


def unpacked_size(arrays: dict[str, np.ndarray], surface: Zeros) -> int:
    """What the record's entries unpack to, the surface's replaced by ``surface``."""
    others = sum(len(npy_bytes(a)) for name, a in arrays.items() if name != "surface")
    return others + len(surface.prefix) + surface.count


def test_records_zip_bomb_of_1_5_mb_unpacking_past_1_gib_is_refused_before_unpacking(tmp_path, records_arrays):
    surface = surface_of_zeros(477 * POINTS_PER_CHUNKS)  # 1.5e9 bytes
    path = records_file(tmp_path, records_arrays, surface=surface)
    assert 1.2e6 < path.stat().st_size < 1.8e6 and surface.count > 1.4e9
    assert_refused(load_records(path), path, re.escape(
        f"unpacks to {unpacked_size(records_arrays, surface)} bytes, more than the loader's limit of "
        f"{MAX_UNPACKED_BYTES} (1 GiB)"))


def test_records_zip_bomb_within_1_gib_is_refused_by_its_ratio(tmp_path, records_arrays):
    surface = surface_of_zeros(170 * POINTS_PER_CHUNKS)  # 5.3e8 bytes
    path = records_file(tmp_path, records_arrays, surface=surface)
    assert_refused(load_records(path), path, re.escape(
        f"unpacks to {unpacked_size(records_arrays, surface)} bytes from {path.stat().st_size}, more than "
        f"{MAX_UNPACK_RATIO} times its size (a zip bomb?)"))


def test_records_complex_force_is_refused_not_cut_to_its_real_part(tmp_path, records_arrays):
    path = records_file(tmp_path, {**records_arrays, "force": records_arrays["force"] + 1j})
    assert_refused(load_records(path), path, "field 'force' has dtype complex64, expected real numbers")


def test_records_nan_names_the_file_and_field(tmp_path, records_arrays):
    surface = records_arrays["surface"].copy()
    surface[1, 3, 2] = np.nan
    path = records_file(tmp_path, {**records_arrays, "surface": surface})
    assert_refused(load_records(path), path, re.escape("field 'surface' holds 1 NaN/inf value(s)"))


@pytest.mark.parametrize("ids", [np.array([0.0, 0, 0, 1, 1, 1]), np.array(["0", "0", "0", "1", "1", "1"])],
                         ids=["float", "string"])
def test_records_float_or_string_object_ids_are_refused(tmp_path, records_arrays, ids):
    path = records_file(tmp_path, {**records_arrays, "object_id": ids})
    assert_refused(load_records(path), path, re.escape(f"field 'object_id' has dtype {ids.dtype}, expected an integer"))


def test_records_negative_object_id_is_refused(tmp_path, records_arrays):
    path = records_file(tmp_path, {**records_arrays, "object_id": records_arrays["object_id"] - 1})
    assert_refused(load_records(path), path, re.escape("field 'object_id' holds -1, expected values >= 0"))


def test_records_fields_disagreeing_on_the_scene_count_are_refused(tmp_path, records_arrays):
    path = records_file(tmp_path, {**records_arrays, "force": records_arrays["force"][:5]})
    assert_refused(load_records(path), path, re.escape("field 'force' has shape (5, 3), expected (n=6, 3)"))


# trivial_contacts.npz


@pytest.fixture
def patches() -> dict[int, np.ndarray]:
    rng = np.random.default_rng(0)
    return {0: rng.uniform(-1, 1, (5, 3)).astype(np.float32), 3: rng.uniform(-1, 1, (4, 3)).astype(np.float32)}


def patches_file(directory: Path, entries: dict[str, bytes | Zeros]) -> Path:
    return write_zip(directory / TRIVIAL_CONTACTS_FILE, entries)


def test_trivial_contacts_written_by_the_run_read_back_equal(tmp_path, patches):
    save_trivial_contacts(patches, tmp_path)
    loaded = load_trivial_contacts(tmp_path)
    assert sorted(loaded) == [0, 3]
    assert all(np.array_equal(loaded[k], patches[k]) for k in patches)


def test_trivial_contacts_header_declaring_1e12_points_is_refused(tmp_path, patches):
    path = patches_file(tmp_path, {"0.npy": npy_header((10**12, 3), "<f4") + bytes(60)})
    assert_refused(lambda: load_trivial_contacts(tmp_path), path, re.escape(
        f"field '0' declares shape (1000000000000, 3) of float32, {12 * 10**12} bytes, more than the loader's "
        f"limit of {MAX_UNPACKED_BYTES}"))


def test_trivial_contacts_complex_or_nan_patch_is_refused(tmp_path, patches):
    path = patches_file(tmp_path, {"0.npy": npy_bytes(patches[0] + 1j)})
    assert_refused(lambda: load_trivial_contacts(tmp_path), path,
                   "field '0' has dtype complex64, expected real numbers")
    broken = patches[3].copy()
    broken[0, 0] = np.inf
    path = patches_file(tmp_path, {"3.npy": npy_bytes(broken)})
    assert_refused(lambda: load_trivial_contacts(tmp_path), path, re.escape("field '3' holds 1 NaN/inf value(s)"))


@pytest.mark.parametrize("name", ["0.5", "x", "-1", "01"])
def test_trivial_contacts_entry_not_named_by_an_object_id_is_refused(tmp_path, patches, name):
    path = patches_file(tmp_path, {f"{name}.npy": npy_bytes(patches[0])})
    assert_refused(lambda: load_trivial_contacts(tmp_path), path, re.escape(f"unexpected entry '{name}.npy'"))


def test_trivial_contacts_patch_of_wrong_shape_is_refused(tmp_path, patches):
    path = patches_file(tmp_path, {"0.npy": npy_bytes(patches[0][:, :2])})
    assert_refused(lambda: load_trivial_contacts(tmp_path), path,
                   re.escape("field '0' has shape (5, 2), expected (N, 3)"))
