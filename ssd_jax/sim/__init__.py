"""Finite-element simulator of utensils deformed by contact forces: the project's default data.

``generate(preset, seed)`` builds a ``Dataset`` (presets 'paper' = 6 objects x
24 deformations, 'small', 'tiny'); ``default_dataset_path(preset, seed)``
returns the cached ``.npz``, generating it on first use. Command line:
``python -m ssd_jax.sim --out PATH [--preset ...] [--seed N] [--preview DIR]``.
"""

from ssd_jax.sim.dataset import (
    PRESETS, cache_directory, default_dataset_path, generate, portable_data_path, resolve_data_path, simulate,
)

__all__ = [
    "PRESETS", "cache_directory", "default_dataset_path", "generate", "portable_data_path", "resolve_data_path",
    "simulate",
]
