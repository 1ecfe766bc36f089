"""The pickle interpreter's stack and memo are bounded: bombs of one-byte opcodes are refused fast, in
little memory, measured in a subprocess whose address space is capped (tests/data/capped_load.py).
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import pytest

from ssd_jax.data import DataError
from ssd_jax.data import virdo_pickle
from ssd_jax.data.restricted_pickle import RestrictedUnpickler

REPO_ROOT = Path(__file__).resolve().parents[2]
HEADROOM_BYTES = 200 << 20
MAX_CPU_SECONDS = 1.0
STARTUP_SECONDS = 120


BOMBS = {  # name -> the file's bytes
    "s.pickle": b"\x80\x02" + b"]" * 8_000_000 + b".",  # EMPTY_LIST 8e6 times
    "marks.pickle": b"\x80\x02" + b"(" * 8_000_000 + b"N.",  # MARK 8e6 times
    "memo.pickle": b"\x80\x04" + b"]\x940" * 300_000 + b"N.",  # EMPTY_LIST, MEMOIZE, POP 3e5 times
}


@pytest.fixture(scope="module")
def reports(tmp_path_factory) -> dict[str, dict]:
    """Name -> the report of loading that bomb in one subprocess capped at HEADROOM_BYTES more memory."""
    directory = tmp_path_factory.mktemp("bombs")
    paths = [directory / name for name in BOMBS]
    for path in paths:
        path.write_bytes(BOMBS[path.name])
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "TQDM_DISABLE": "1", "JAX_PLATFORMS": "cpu"}
    command = [sys.executable, "-m", "tests.data.capped_load", str(HEADROOM_BYTES), *map(str, paths)]
    done = subprocess.run(command, cwd=REPO_ROOT, env=environment, capture_output=True, text=True,
                          timeout=STARTUP_SECONDS)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    return {Path(line["path"]).name: line for line in lines}


def assert_cheap(report: dict, cpu_seconds: float = MAX_CPU_SECONDS) -> None:
    assert report["outcome"] == "refused", report
    assert report["cpu_seconds"] < cpu_seconds, report
    assert report["rss_growth_bytes"] < HEADROOM_BYTES, report


def test_stack_bomb_of_8e6_empty_lists_is_refused_in_under_1_s_and_200_mb(reports):
    report = reports["s.pickle"]
    assert_cheap(report)
    # PROTO takes bytes 0-1, the k-th EMPTY_LIST (k from 0) is at byte 2 + k: the first one past the limit
    limit = virdo_pickle.MAX_STACK
    assert report["message"] == (f"{report['path']}: more than {limit} values on the pickle's stack at once, "
                                 f"the limit for this file (at byte {2 + limit})")


def test_8e6_marks_are_refused_by_the_same_stack_limit(reports):
    report = reports["marks.pickle"]
    assert_cheap(report)
    assert report["message"].startswith(f"{report['path']}: more than {virdo_pickle.MAX_STACK} values on the "
                                        "pickle's stack")


def test_memo_bomb_of_memoized_and_popped_lists_is_refused_at_its_memo_limit(reports):
    """EMPTY_LIST, MEMOIZE, POP: three bytes keep one list alive each; the memo is charged against the
    file's expansion budget."""
    report = reports["memo.pickle"]
    size = len(BOMBS["memo.pickle"])
    limit = (virdo_pickle.MAX_EXPANSION * size + virdo_pickle.EXPANSION_ALLOWANCE) // virdo_pickle.MEMO_ENTRY_WEIGHT
    assert limit < 300_000
    assert_cheap(report, cpu_seconds=20 * MAX_CPU_SECONDS)  # three opcodes per entry, 3 * limit in all
    # entry k's MEMOIZE is at byte 2 + 3k + 1: entry `limit` is the first one refused
    assert report["message"] == (f"{report['path']}: more than {limit} memo entries, the limit for this file "
                                 f"(at byte {2 + 3 * limit + 1})")


def nested_full_batches(levels: int, batch: int) -> dict:
    """``levels`` dicts, each of ``batch`` pairs whose last value is the next dict: pickle writes each
    level's batch onto the stack before the last value inside it is closed."""
    inner: dict = {}
    for _ in range(levels):
        inner = {**{key: key for key in range(batch - 1)}, batch - 1: inner}
    return inner


def unpickler(path: Path, max_stack: int) -> RestrictedUnpickler:
    refuse = lambda what: DataError(f"{path}: refused {what}")  # noqa: E731

    def find_global(module, name):
        raise refuse(f"global {module}.{name}")

    return RestrictedUnpickler(path, find_global, refuse, max_depth=virdo_pickle.MAX_DEPTH,
                               max_weight=1 << 30, max_stack=max_stack, max_memo=1 << 20)


def test_the_layouts_nesting_with_full_batches_at_every_level_is_within_the_stack_limit(tmp_path):
    data = nested_full_batches(virdo_pickle.LAYOUT_DICTS, virdo_pickle.PICKLE_BATCH)
    stream = pickle.dumps(data, protocol=4)
    path = tmp_path / "nested.pickle"
    assert unpickler(path, virdo_pickle.MAX_STACK).load(io.BytesIO(stream)) == data
    # the file does fill the stack: each level holds its batch's 2 * 1000 values, its mark and its dict
    needed = virdo_pickle.LAYOUT_DICTS * (2 * virdo_pickle.PICKLE_BATCH) - 100
    with pytest.raises(DataError, match=re.escape(f"more than {needed} values on the pickle's stack")):
        unpickler(path, needed).load(io.BytesIO(stream))
