"""Worker process of the reader fuzz test: loads each file of a manifest and reports how it ended.

Run as ``python -m tests.data.fuzz_worker MANIFEST HEADROOM_BYTES``. MANIFEST is
a JSON list of file paths. After its imports the worker caps its own address
space at its current size plus HEADROOM_BYTES (RLIMIT_AS), so a reader that
allocates what a file declares instead of what it holds fails with MemoryError.

For each file it prints one JSON line ``{"start": i}`` before loading (so the
parent can name the file a crash or hang happened in) and one after:
``{"index": i, "outcome": ..., "detail": ..., "seconds": ...}`` (CPU seconds of
the load, so that a busy machine does not make a fast reader look slow), where
outcome is

- ``ok``: ``ssd_jax.data.load`` returned a Dataset whose scenes validate again;
- ``refused``: a DataError whose message starts with the file's path;
- ``error``: anything else, including a DataError that hides a MemoryError or
  RecursionError or does not name the file.
"""

from __future__ import annotations

import json
import resource
import sys
import time
import traceback

from ssd_jax.data import DataError, Dataset, load
from ssd_jax.data import virdo_pickle  # noqa: F401 - imported before the memory cap is set

MASKED_ERRORS = ("MemoryError", "RecursionError")


def address_space_bytes() -> int:
    """This process's current virtual memory size (Linux /proc)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize in /proc/self/status")


def outcome(path: str) -> tuple[str, str]:
    """(outcome, detail) of loading ``path``; see the module docstring."""
    try:
        dataset = load(path)
    except DataError as error:
        message = str(error)
        if not message.startswith(f"{path}: "):
            return "error", f"DataError without the file's name: {message[:300]}"
        if any(name in message for name in MASKED_ERRORS):
            return "error", f"DataError hiding {message[:300]}"
        return "refused", message[len(path) + 2:][:200]
    except Exception as error:  # noqa: BLE001 - every other exception is a finding
        return "error", "".join(traceback.format_exception(error)[-6:])[-1500:]
    again = Dataset(tuple(scene.replace() for scene in dataset), dataset.object_names)
    return "ok", f"{len(again)} scenes"


def main(argv: list[str]) -> int:
    manifest, headroom = argv[0], int(argv[1])
    with open(manifest) as stream:
        paths = json.load(stream)
    limit = address_space_bytes() + headroom
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    for index, path in enumerate(paths):
        print(json.dumps({"start": index}), flush=True)
        start = time.process_time()
        kind, detail = outcome(path)
        seconds = time.process_time() - start
        print(json.dumps({"index": index, "outcome": kind, "detail": detail, "seconds": seconds}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
