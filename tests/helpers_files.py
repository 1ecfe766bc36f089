"""What a refusal must leave unchanged: the SHA-256 of every file under a folder."""

from __future__ import annotations

import hashlib
from pathlib import Path


def digests(root: Path) -> dict[str, str]:
    """Every file and link under ``root``: relative path -> SHA-256 of its bytes (of its target's
    path for a link), so that a refusal can be shown to have changed, added and removed nothing."""
    found = {}
    for path in sorted(Path(root).rglob("*")):
        if path.is_symlink():
            found[str(path.relative_to(root))] = "link to " + str(path.readlink())
        elif path.is_file():
            found[str(path.relative_to(root))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return found
