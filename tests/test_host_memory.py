"""glibc's malloc settings (``ssd_jax.host_memory``) and import-time side effects, in fresh processes.

Each case runs a child Python that imports ssd_jax, optionally applies the
settings, allocates a 64 MiB array and reads glibc's own accounting
(``mallinfo2``): with the settings, the block comes from the heap (no mmap'd
bytes) and stays there after it is freed; with glibc's defaults (a bare
import, or ``SSD_JAX_HOST_ALLOCATOR=system``) glibc maps it and unmaps it.
"""

import json
import os
import subprocess
import sys

CHILD = r"""
import ctypes, json, sys
import numpy as np
import matplotlib
import ssd_jax, ssd_jax.data, ssd_jax.sim.preview, experiments.figures
from ssd_jax import host_memory

if sys.argv[1] == "apply":
    host_memory.retain_freed_buffers()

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
                  "heap_during": during.arena, "heap_after": after.arena,
                  "backend": matplotlib.get_backend()}))
"""
MIB = 2**20


def run_child(allocator: str | None, apply: bool) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "SSD_JAX_HOST_ALLOCATOR"}
    env["MPLBACKEND"] = "svg"  # a backend none of the project's modules would choose
    if allocator is not None:
        env["SSD_JAX_HOST_ALLOCATOR"] = allocator
    return subprocess.run([sys.executable, "-c", CHILD, "apply" if apply else "import-only"], env=env,
                          capture_output=True, text=True, timeout=120)


def test_import_leaves_malloc_and_the_matplotlib_backend_untouched():
    result = run_child(None, apply=False)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["state"] == "not applied"
    assert report["mapped_during"] >= 64 * MIB  # glibc's default: a block this large is mmap'd
    assert report["heap_after"] < 64 * MIB
    assert report["backend"] == "svg"


def test_applied_setting_keeps_large_blocks_on_the_heap_after_they_are_freed():
    result = run_child(None, apply=True)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["state"] == "retained"
    assert report["mapped_during"] == 0  # the block was not served by mmap
    assert report["heap_during"] >= 64 * MIB
    assert report["heap_after"] >= 64 * MIB  # the freed block was not given back


def test_system_setting_leaves_glibc_mapping_large_blocks():
    result = run_child("system", apply=True)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["state"] == "system"
    assert report["mapped_during"] >= 64 * MIB
    assert report["heap_after"] < 64 * MIB


def test_unknown_setting_does_not_break_the_import():
    result = run_child("jemalloc", apply=False)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["state"] == "not applied"


def test_unknown_setting_is_refused_in_one_line_by_an_entry_point():
    env = {**os.environ, "SSD_JAX_HOST_ALLOCATOR": "jemalloc"}
    result = subprocess.run([sys.executable, "-m", "experiments.report", "--results", "no-such-folder"],
                            env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "SSD_JAX_HOST_ALLOCATOR" in lines[0] and "jemalloc" in lines[0]
