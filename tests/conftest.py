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


# The files that take longest (each over half a minute on 2 cores), started first: the two
# workers then end together instead of one finishing a long file while the other idles.
LONG_FILES = (
    "tests/test_data_parallel.py",
    "tests/benchmarks/test_benchmarks.py",
    "tests/test_own_data_tutorial.py",
    "tests/experiments/test_experiments.py",
    "tests/test_track_experiment.py",
    "tests/test_viewer_sequence_browser.py",
    "tests/test_cli.py",
    "tests/virdo/test_train.py",
    "tests/experiments/test_adaptation.py",
    "tests/experiments/test_state_estimation.py",
)


def pytest_collection_modifyitems(config, items):
    """Runs LONG_FILES first, in that order, and every other file after them in collection order
    (a stable sort, the same on every xdist worker)."""
    rank = {name: position for position, name in enumerate(LONG_FILES)}
    root = config.rootpath
    items.sort(key=lambda item: rank.get(item.path.relative_to(root).as_posix(), len(LONG_FILES)))
