"""Loads dataset files in a process whose memory is capped, and reports how each load ended and what it cost.

Run as ``python -m tests.data.capped_load HEADROOM_BYTES PATH...``. After its
imports (torch included, so that its import is not counted) the process caps
its address space at its current size plus HEADROOM_BYTES (RLIMIT_AS): a
reader that needs more fails with MemoryError. It loads each file in turn and
prints one JSON line per file:

    {"path": ..., "outcome": "refused" | "loaded" | "error", "message": ..., "cpu_seconds": ...,
     "wall_seconds": ..., "rss_growth_bytes": ...}

``rss_growth_bytes`` is the process's peak resident memory during the load less its resident
memory before it.
"""

from __future__ import annotations

import json
import resource
import sys
import time

import torch  # noqa: F401 - imported before the cap, as a reader of VIRDO pickles has it

from ssd_jax.data import DataError, load
from ssd_jax.data import virdo_pickle  # noqa: F401 - imported before the cap
from tests.data.fuzz_worker import address_space_bytes


def status_bytes(field: str) -> int:
    """A memory field of /proc/self/status ('VmRSS', 'VmHWM'), in bytes."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def reset_peak_rss() -> None:
    """Sets the peak resident memory (VmHWM) to the current one (Linux: 5 into clear_refs)."""
    with open("/proc/self/clear_refs", "w") as clear_refs:
        clear_refs.write("5")


def cap_address_space(headroom: int) -> None:
    """Caps this process's address space at its current size plus ``headroom`` bytes."""
    limit = address_space_bytes() + headroom
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))


def measured_load(path: str) -> dict:
    """Loads ``path``; the report of the module docstring."""
    reset_peak_rss()
    rss, cpu, wall = status_bytes("VmRSS"), time.process_time(), time.perf_counter()
    try:
        load(path)
        outcome, message = "loaded", ""
    except DataError as error:
        outcome, message = "refused", str(error)
    except Exception as error:  # noqa: BLE001 - a MemoryError or any other exception is a finding
        outcome, message = "error", f"{type(error).__name__}: {error}"
    return {"path": path, "outcome": outcome, "message": message, "cpu_seconds": time.process_time() - cpu,
            "wall_seconds": time.perf_counter() - wall, "rss_growth_bytes": status_bytes("VmHWM") - rss}


if __name__ == "__main__":
    cap_address_space(int(sys.argv[1]))
    for file in sys.argv[2:]:
        print(json.dumps(measured_load(file)), flush=True)
