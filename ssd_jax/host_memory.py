"""Host memory: glibc malloc settings that keep XLA:CPU's freed buffers in the process.

XLA:CPU allocates the temporary buffers of every jitted call with ``malloc``
and frees them when the call ends. glibc serves a block above its mmap
threshold (128 KiB, growing to at most 32 MiB) with a fresh ``mmap`` and gives
it back with ``munmap``, hands the compute threads arenas of their own, and
trims the top of its heap beyond 128 KiB, so every training step faults its
multi-megabyte activations back in page by page, each page zeroed by the
kernel. ``python -m benchmarks.train_throughput`` times the training steps
with and without the settings below (docs/performance.md).

The settings (``mallopt``):

    M_ARENA_MAX       1          every thread allocates from the main heap (no size cap)
    M_MMAP_MAX        0          no block is served by mmap
    M_TRIM_THRESHOLD  2^31 - 1   the heap's top is not given back

The cost: the process keeps its peak heap until it exits. They change no
result, only where buffers come from. Importing ``ssd_jax`` does not apply
them: the entry points (``python -m ssd_jax``, the experiments, the
benchmarks) call ``retain_freed_buffers()`` first, on a glibc system
(elsewhere nothing is changed), and so may a library user.
``SSD_JAX_HOST_ALLOCATOR=system`` in the environment leaves glibc's
defaults; any other value than ``retained`` or ``system`` is refused
(``ValueError``) by that call.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

ENV_ALLOCATOR = "SSD_JAX_HOST_ALLOCATOR"
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
M_ARENA_MAX = -8
SETTINGS = ((M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, 2**31 - 1))

_applied: str | None = None


def retain_freed_buffers() -> str:
    """Applies ``SETTINGS`` once per process (unless the environment opts out) and says what holds.

    Returns:
      "retained" (the settings are in force), "system" (left at glibc's defaults
      by ``SSD_JAX_HOST_ALLOCATOR=system``) or "unsupported" (not glibc, or a
      setting was refused).
    """
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def _apply() -> str:
    choice = os.environ.get(ENV_ALLOCATOR, "retained")
    if choice not in ("retained", "system"):
        raise ValueError(f"{ENV_ALLOCATOR} must be 'retained' or 'system', got {choice!r}")
    if choice == "system":
        return "system"
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return "unsupported"
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    accepted = [libc.mallopt(option, value) == 1 for option, value in SETTINGS]
    return "retained" if all(accepted) else "unsupported"


def state() -> str:
    """What ``retain_freed_buffers`` found: "retained", "system", "unsupported" (or "not applied")."""
    return _applied or "not applied"
