"""Shared pytest fixtures: small hand-built datasets and JAX on the CPU."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import pytest  # noqa: E402

from tests.helpers import make_dataset  # noqa: E402


@pytest.fixture
def small_dataset():
    """3 objects x (nominal + 6 deformations) of analytic shapes; see tests/helpers.py."""
    return make_dataset(num_objects=3, num_deformations=6)
