"""Fuzz test of the dataset readers: every mutant of a valid file loads to a valid Dataset or is refused.

Seeds are small valid files made from the simulator's ``tiny`` data (3 scenes,
48 query points each): ``.npz`` compressed and stored, VIRDO pickles of
protocol 2 and 4, and torch.save files in zip and legacy format. A mutant is a
seed with one to three random mutations: bit flips, truncation, byte runs
deleted or repeated, integers written over length and size fields (pickle
opcode arguments, zip headers, npy headers), and field swaps (two names of the
same length exchanged everywhere, e.g. 'object_id' and 'deform_id').

Mutants are loaded in a worker subprocess (tests/data/fuzz_worker.py) with its
address space capped at its size after imports plus ``HEADROOM_BYTES``; each
load must take at most ``SECONDS_PER_MUTANT`` of CPU and end as ``ok`` or
``refused``, and the worker must finish within its wall-clock budget.
A crash, a hang, a MemoryError or any exception other than a DataError naming
the file fails the test and names the mutant (seed, mutations) and its file.

The default run loads ``DEFAULT_MUTANTS``; ``test_many_mutants`` is marked
``slow`` (run it with ``python -m pytest -m slow tests/data/test_fuzz_readers.py``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import pickletools
import re
import subprocess
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from ssd_jax.data import Dataset, load, save
from ssd_jax.sim import simulate

torch = pytest.importorskip("torch")

DEFAULT_MUTANTS = 300
SLOW_MUTANTS = 6000
SLOW_BATCH = 500
SECONDS_PER_MUTANT = 5.0
STARTUP_SECONDS = 60.0
HEADROOM_BYTES = 1 << 30
REPO_ROOT = Path(__file__).resolve().parents[2]

INTERESTING_INTS = (0, 1, 2, 0x7F, 0x80, 0xFF, 0x7FFF, 0xFFFF, 2**31 - 1, 2**31, 2**32 - 1, 2**40, 2**63 - 1, 2**64 - 1)
SWAPPABLE_NAMES = (  # names of equal length that mean different things
    (b"object_id", b"deform_id"),
    (b"surface", b"contact", b"normals", b"closest", b"nominal"),
    (b"scene0/", b"scene1/", b"scene2/"),
    (b"train", b"scale", b"tests"),
    (b"'<f4'", b"'<c8'", b"'<i4'", b"'>f4'", b"'<f8'", b"'|b1'", b"'<U1'"),
)
PICKLE_SIZE_OPCODES = {  # opcode -> width of the integer argument that follows it
    "BININT": 4, "BININT1": 1, "BININT2": 2, "LONG1": 1, "LONG4": 4, "BINGET": 1, "LONG_BINGET": 4,
    "BINPUT": 1, "LONG_BINPUT": 4, "BINBYTES": 4, "SHORT_BINBYTES": 1, "BINBYTES8": 8,
    "BINUNICODE": 4, "SHORT_BINUNICODE": 1, "BINUNICODE8": 8, "FRAME": 8,
}
ZIP_SIZE_FIELDS = {  # zip record signature -> (offset, width) of its size, count and offset fields
    b"PK\x03\x04": ((14, 4), (18, 4), (22, 4), (26, 2), (28, 2)),
    b"PK\x01\x02": ((16, 4), (20, 4), (24, 4), (28, 2), (30, 2), (32, 2), (42, 4)),
    b"PK\x05\x06": ((8, 2), (10, 2), (12, 4), (16, 4)),
    b"PK\x06\x06": ((24, 8), (32, 8), (40, 8), (48, 8)),
}


def small_tiny_dataset() -> Dataset:
    """Three scenes of the simulator's tiny data, 48 query points (24 on the surface) and 32 surface points."""
    dataset, _ = simulate("tiny", seed=0, progress=False)
    scenes = []
    for scene in (dataset.nominal(0), dataset.deformed(0)[0], dataset.nominal(1)):
        on, off = np.flatnonzero(scene.on_surface)[:24], np.flatnonzero(~scene.on_surface)[:24]
        keep = np.concatenate([on, off])
        scenes.append(scene.replace(
            points=scene.points[keep], sdf=scene.sdf[keep], normals=scene.normals[keep],
            closest=scene.closest[keep], surface=scene.surface[:32], contact=scene.contact[:6],
        ))
    return dataset.with_scenes(scenes)


def write_seeds(directory: Path) -> dict[str, bytes]:
    """The seed files' bytes by name (the name's suffix picks the reader)."""
    dataset = small_tiny_dataset()
    compressed = save(dataset, directory / "seed.npz")
    stored = directory / "stored.npz"
    with np.load(compressed) as archive:
        np.savez(stored, **{key: archive[key] for key in archive.files})
    pickle4 = save(dataset, directory / "seed.pickle")
    with open(pickle4, "rb") as stream:
        layout = pickle.load(stream)  # our own file
    pickle2 = directory / "protocol2.pickle"
    with open(pickle2, "wb") as stream:
        pickle.dump(layout, stream, protocol=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        torch.save(layout, directory / "torch_zip.pkl")
        torch.save(layout, directory / "torch_legacy.pkl", _use_new_zipfile_serialization=False)
    names = ("seed.npz", "stored.npz", "seed.pickle", "protocol2.pickle", "torch_zip.pkl", "torch_legacy.pkl")
    return {name: (directory / name).read_bytes() for name in names}


# mutations: (bytes, rng) -> bytes, each a pure function of its inputs


def flip_bits(data: bytes, rng: np.random.Generator) -> bytes:
    out = bytearray(data)
    for bit in rng.integers(0, 8 * len(out), rng.integers(1, 9)):
        out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


def truncate(data: bytes, rng: np.random.Generator) -> bytes:
    return data[: rng.integers(0, len(data))]


def delete_run(data: bytes, rng: np.random.Generator) -> bytes:
    start = rng.integers(0, len(data))
    return data[:start] + data[start + rng.integers(1, 65):]


def repeat_run(data: bytes, rng: np.random.Generator) -> bytes:
    start = rng.integers(0, len(data))
    run = data[start:start + rng.integers(1, 65)]
    return data[:start] + run * int(rng.integers(2, 5)) + data[start:]


def write_int(data: bytes, position: int, width: int, rng: np.random.Generator) -> bytes:
    """``data`` with an interesting or random integer of ``width`` bytes (little-endian) at ``position``."""
    if rng.random() < 0.7:
        value = int(rng.choice(INTERESTING_INTS)) % 256**width
    else:
        value = int(rng.integers(0, 256**min(width, 7)))
    return data[:position] + value.to_bytes(width, "little") + data[position + width:]


def int_anywhere(data: bytes, rng: np.random.Generator) -> bytes:
    width = int(rng.choice((1, 2, 4, 8)))
    return write_int(data, int(rng.integers(0, max(1, len(data) - width))), width, rng)


def pickle_size_fields(data: bytes) -> list[tuple[int, int]]:
    """(position, width) of the integer arguments of the pickles found in ``data`` (nested ones too)."""
    fields = []
    for start in (m.start() for m in re.finditer(rb"\x80[\x02-\x05]", data)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # invalid escapes in text opcodes
            try:
                for opcode, _, position in pickletools.genops(data[start:]):
                    if opcode.name in PICKLE_SIZE_OPCODES:
                        fields.append((start + position + 1, PICKLE_SIZE_OPCODES[opcode.name]))
            except ValueError:  # the rest of a damaged pickle
                pass
    return fields


def zip_size_fields(data: bytes) -> list[tuple[int, int]]:
    """(position, width) of the size, count and offset fields of the zip records in ``data``."""
    return [
        (m.start() + offset, width)
        for signature, fields in ZIP_SIZE_FIELDS.items()
        for m in re.finditer(re.escape(signature), data)
        for offset, width in fields
    ]


def npy_shape_digits(data: bytes) -> list[tuple[int, int]]:
    """(position, 1) of each digit in the visible npy headers' shapes (stored npz entries)."""
    return [
        (m.start(1) + i, 1)
        for m in re.finditer(rb"'shape': \(([0-9, ]*)\)", data)
        for i, char in enumerate(m.group(1)) if chr(char).isdigit()
    ]


def size_field(data: bytes, rng: np.random.Generator) -> bytes:
    """An integer written over a pickle argument, a zip header field, or a digit of an npy shape."""
    fields = pickle_size_fields(data) + zip_size_fields(data)
    digits = npy_shape_digits(data)
    if digits and rng.random() < 0.3:
        position, _ = digits[rng.integers(0, len(digits))]
        return data[:position] + str(rng.integers(0, 10)).encode() + data[position + 1:]
    if not fields:
        return int_anywhere(data, rng)
    position, width = fields[rng.integers(0, len(fields))]
    return write_int(data, position, width, rng)


def swap_fields(data: bytes, rng: np.random.Generator) -> bytes:
    """Two names of the same length present in ``data`` exchanged at every occurrence."""
    groups = [[name for name in group if name in data] for group in SWAPPABLE_NAMES]
    groups = [group for group in groups if len(group) >= 2]
    if not groups:
        return flip_bits(data, rng)
    group = groups[rng.integers(0, len(groups))]
    first, second = (group[i] for i in rng.choice(len(group), 2, replace=False))
    pattern = re.compile(re.escape(first) + b"|" + re.escape(second))
    return pattern.sub(lambda m: second if m.group() == first else first, data)


MUTATIONS: dict[str, Callable[[bytes, np.random.Generator], bytes]] = {
    "flip_bits": flip_bits, "truncate": truncate, "delete_run": delete_run, "repeat_run": repeat_run,
    "int_anywhere": int_anywhere, "size_field": size_field, "swap_fields": swap_fields,
}


@dataclasses.dataclass(frozen=True)
class Mutant:
    """A seed with mutations applied in order; reproducible from (seed, number)."""

    seed: str
    number: int
    mutations: tuple[str, ...]
    data: bytes

    @property
    def file_name(self) -> str:
        stem, suffix = self.seed.rsplit(".", 1)
        return f"{stem}_{self.number}.{suffix}"


def make_mutant(seeds: dict[str, bytes], number: int) -> Mutant:
    rng = np.random.default_rng(number)
    seed = sorted(seeds)[number % len(seeds)]
    data, applied = seeds[seed], []
    for name in rng.choice(sorted(MUTATIONS), rng.integers(1, 4)):
        if data:
            data = MUTATIONS[name](data, rng)
            applied.append(str(name))
    return Mutant(seed, number, tuple(applied), data)


def run_worker(mutants: list[Mutant], directory: Path) -> list[dict]:
    """Loads ``mutants`` in one worker subprocess; asserts it ends cleanly and in time; returns its reports."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for mutant in mutants:
        path = directory / mutant.file_name
        path.write_bytes(mutant.data)
        paths.append(str(path))
    manifest = directory / "manifest.json"
    manifest.write_text(json.dumps(paths))
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1", "JAX_PLATFORMS": "cpu"}
    command = [sys.executable, "-m", "tests.data.fuzz_worker", str(manifest), str(HEADROOM_BYTES)]
    budget = STARTUP_SECONDS + SECONDS_PER_MUTANT * len(mutants)
    try:
        done = subprocess.run(command, cwd=REPO_ROOT, env=environment, capture_output=True, text=True,
                              timeout=budget)
        output, problem = done.stdout, None if done.returncode == 0 else f"exit status {done.returncode}"
        stderr = done.stderr
    except subprocess.TimeoutExpired as timeout:
        output = timeout.stdout.decode() if isinstance(timeout.stdout, bytes) else timeout.stdout or ""
        stderr = timeout.stderr.decode() if isinstance(timeout.stderr, bytes) else timeout.stderr or ""
        problem = f"no end after {budget:.0f} s"
    lines = [json.loads(line) for line in output.splitlines() if line.startswith("{")]
    reports = [line for line in lines if "outcome" in line]
    if problem:
        started = [line["start"] for line in lines if "start" in line]
        culprit = mutants[started[-1]] if started else None
        where = f"while loading {paths[started[-1]]} ({culprit.seed}, {culprit.mutations})" if culprit else ""
        pytest.fail(f"fuzz worker: {problem} {where}\n{stderr[-3000:]}")
    assert len(reports) == len(mutants)
    return reports


def check_reports(mutants: list[Mutant], reports: list[dict], directory: Path) -> dict[str, int]:
    """Fails on any mutant that neither loaded nor was refused, or was slow; returns counts by outcome."""
    findings = [
        f"{directory / m.file_name} ({m.seed}, {m.mutations}): {r['outcome']} after {r['seconds']:.2f} s CPU: "
        f"{r['detail']}"
        for m, r in zip(mutants, reports)
        if r["outcome"] not in ("ok", "refused") or r["seconds"] > SECONDS_PER_MUTANT
    ]
    assert not findings, "\n".join(findings[:10])
    return {kind: sum(r["outcome"] == kind for r in reports) for kind in ("ok", "refused")}


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> dict[str, bytes]:
    return write_seeds(tmp_path_factory.mktemp("fuzz_seeds"))


def test_seeds_are_valid_files_of_every_reader(seeds, tmp_path):
    reference = small_tiny_dataset()
    for name, data in seeds.items():
        path = tmp_path / name
        path.write_bytes(data)
        loaded = load(path)
        assert [s.key for s in loaded] == [s.key for s in reference], name
        for original, copy in zip(reference, loaded):
            np.testing.assert_array_equal(copy.points, original.points)
            np.testing.assert_array_equal(copy.sdf, original.sdf)


def test_mutants_differ_from_their_seeds_cover_every_mutation_and_are_reproducible(seeds):
    mutants = [make_mutant(seeds, number) for number in range(60)]
    assert sum(m.data != seeds[m.seed] for m in mutants) >= 55
    assert {name for m in mutants for name in m.mutations} == set(MUTATIONS)
    assert {m.seed for m in mutants} == set(seeds)
    assert [make_mutant(seeds, m.number) for m in mutants] == mutants


def test_every_mutant_loads_or_is_refused(seeds, tmp_path):
    mutants = [make_mutant(seeds, number) for number in range(DEFAULT_MUTANTS)]
    counts = check_reports(mutants, run_worker(mutants, tmp_path), tmp_path)
    assert counts["ok"] > 0 and counts["refused"] > DEFAULT_MUTANTS // 2, counts


@pytest.mark.slow
def test_many_mutants(seeds, tmp_path):
    numbers = range(DEFAULT_MUTANTS, DEFAULT_MUTANTS + SLOW_MUTANTS)
    batches = [[make_mutant(seeds, n) for n in numbers[i:i + SLOW_BATCH]] for i in range(0, SLOW_MUTANTS, SLOW_BATCH)]
    with ThreadPoolExecutor(max_workers=2) as pool:
        reports = list(pool.map(lambda item: run_worker(item[1], tmp_path / f"batch{item[0]}"), enumerate(batches)))
    counts = [check_reports(b, r, tmp_path / f"batch{i}") for i, (b, r) in enumerate(zip(batches, reports))]
    assert sum(c["ok"] for c in counts) > 0 and sum(c["refused"] for c in counts) > SLOW_MUTANTS // 2
