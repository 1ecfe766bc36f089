"""Shared pytest fixtures: small hand-built datasets and JAX on the CPU.

The suite's XLA compiles with its backend optimisations off (as the data-parallel
subprocesses do): its tiny models spend most of their time compiling, and
optimised machine code gains them nothing. The optimisations of XLA's graph
(fusion, layout) still run. Subprocesses the tests start inherit the setting;
a caller's own ``XLA_FLAGS`` replaces it.

The tests also share one persistent compilation cache, a fresh folder per
session (both xdist workers and every subprocess inherit it): many tests build
the same smoke-sized steps in their own closures, and each such step is then
compiled once. A caller's own ``JAX_COMPILATION_CACHE_DIR`` replaces it.
"""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1 "
                      "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the controller sets it; xdist workers inherit it
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="ssd_jax_test_compilation_cache_")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import pytest  # noqa: E402

from tests.helpers import make_dataset  # noqa: E402


@pytest.fixture
def small_dataset():
    """3 objects x (nominal + 6 deformations) of analytic shapes; see tests/helpers.py."""
    return make_dataset(num_objects=3, num_deformations=6)
