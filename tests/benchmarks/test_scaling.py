"""``benchmarks.scaling`` asks JAX for forced CPU host devices only where the user left the platform and
the CPU device count open: a run on another platform, or over a count of the user's own, is left alone."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import scaling

ROOT = Path(__file__).resolve().parents[2]
COUNT_FLAG = "--xla_force_host_platform_device_count"


@pytest.mark.parametrize("platforms, xla_flags, num_cpu_devices, expected", [
    (None, "", -1, 4),  # JAX's own choice: a CPU-only machine simulates 4 devices
    ("", "--xla_backend_optimization_level=0", -1, 4),  # other XLA flags are no count
    ("cpu", "", -1, 4),
    ("cpu,cuda", "", -1, 4),
    ("cuda", "", -1, None),  # a GPU run
    ("cuda,cpu", "", -1, None),  # the first platform named is the default backend
    ("tpu", "", -1, None),
    (None, f"{COUNT_FLAG}=2", -1, None),  # the user's own count
    ("cpu", f"--xla_cpu_enable_fast_math=false {COUNT_FLAG}=1", -1, None),
    (None, "", 2, None),  # JAX_NUM_CPU_DEVICES
])
def test_host_devices_are_requested_only_where_the_user_left_the_choice_open(platforms, xla_flags,
                                                                            num_cpu_devices, expected):
    assert scaling.host_device_request(4, platforms, xla_flags, num_cpu_devices) == expected


def forced_in_a_fresh_process(**environment: str) -> list[str]:
    """What ``force_host_devices(3)`` returns in a fresh process, and the local device count after it."""
    env = {key: value for key, value in os.environ.items() if key not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    code = ("from benchmarks import scaling; print(scaling.force_host_devices(3)); "
            "import jax; print(jax.local_device_count())")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**env, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT), **environment}, check=True)
    return done.stdout.split()


def test_the_cpu_simulation_forces_its_devices_and_keeps_the_users_count():
    assert forced_in_a_fresh_process() == ["True", "3"]
    assert forced_in_a_fresh_process(XLA_FLAGS=f"{COUNT_FLAG}=2") == ["False", "2"]
