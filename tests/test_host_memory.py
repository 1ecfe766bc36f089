"""glibc's malloc settings on import (``ssd_jax.host_memory``), checked in fresh processes.

Each case runs a child Python that imports ssd_jax, allocates a 64 MiB array
and reads glibc's own accounting (``mallinfo2``): with the settings, the
block comes from the heap (no mmap'd bytes) and stays there after it is
freed; with ``SSD_JAX_HOST_ALLOCATOR=system``, glibc maps it and unmaps it.
"""

import json
import os
import subprocess
import sys

import pytest

CHILD = r"""
import ctypes, json
import numpy as np
import ssd_jax
from ssd_jax import host_memory

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                 "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
before = libc.mallinfo2()
block = np.ones(16 * 2**20, np.float32)  # 64 MiB
during = libc.mallinfo2()
del block
after = libc.mallinfo2()
print(json.dumps({"state": host_memory.state(), "mapped_during": during.hblkhd - before.hblkhd,
                  "heap_during": during.arena, "heap_after": after.arena}))
"""
MIB = 2**20


def run_child(allocator: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "SSD_JAX_HOST_ALLOCATOR"}
    if allocator is not None:
        env["SSD_JAX_HOST_ALLOCATOR"] = allocator
    return subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=120)


pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")


def test_import_keeps_large_blocks_on_the_heap_after_they_are_freed():
    result = run_child(None)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["state"] == "retained"
    assert report["mapped_during"] == 0  # the block was not served by mmap
    assert report["heap_during"] >= 64 * MIB
    assert report["heap_after"] >= 64 * MIB  # the freed block was not given back


def test_system_setting_leaves_glibc_mapping_large_blocks():
    result = run_child("system")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["state"] == "system"
    assert report["mapped_during"] >= 64 * MIB
    assert report["heap_after"] < 64 * MIB


def test_unknown_setting_is_refused_naming_the_variable():
    result = run_child("jemalloc")
    assert result.returncode != 0
    assert "SSD_JAX_HOST_ALLOCATOR" in result.stderr and "jemalloc" in result.stderr
