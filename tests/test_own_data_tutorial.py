"""docs/own_data.md as written: its bash blocks run in order on the bent beam's folder (tests/bent_beam.py) at the
smoke preset, its JSON records are that folder's, and what the commands write is in metres where the beam is.

At the smoke preset SSD's rendered mesh is still near its cylinder template: its bounding box is 25.2 % of the
beam's length off the analytic one (measured), so the render is checked at 30 % of the length, which a mesh in other
units or at another offset fails by far; the estimate (SSD's ``anchored``: the training scene that fits the
observed points, moved by SSD's field) matches the analytic box to within 2 % of the extent along each axis."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh

from ssd_jax.data import load
from ssd_jax.data.folder import import_folder
from tests import bent_beam

TUTORIAL = Path(__file__).resolve().parent.parent / "docs" / "own_data.md"
SMOKE_RENDER_REACH = 0.3  # of the beam's length: how far the smoke model's rendered box may be off
ESTIMATE_TOLERANCE = 0.02  # of the beam's extent along each axis


def fenced_blocks(language: str) -> list[str]:
    """The tutorial's fenced blocks of one language, in order."""
    return re.findall(rf"^```{language}\n(.*?)^```$", TUTORIAL.read_text(), flags=re.MULTILINE | re.DOTALL)


def test_the_tutorials_records_are_the_folders():
    records = bent_beam.records()
    shown = [json.loads(block) for block in fenced_blocks("json")]
    assert shown == [records["nominal"], records["press_3"]]


def bounding_box_error(path: Path, force_y: float) -> np.ndarray:
    """(2, 3) metres between the bounding box of a file's points and the analytic box of the beam under F_y."""
    points = np.asarray(trimesh.load(path, process=False).vertices)
    return np.abs(np.stack([points.min(axis=0), points.max(axis=0)]) - bent_beam.bounds(force_y))


def test_the_tutorials_commands_run_as_written(tmp_path):
    bent_beam.write_folder(tmp_path / "scans")
    vertices = bent_beam.bent_beam(2.0).vertices
    trimesh.PointCloud(vertices[vertices[:, 0] > 0]).export(tmp_path / "seen.ply")
    script = "\n".join(fenced_blocks("bash"))
    environment = {**os.environ, "PRESET": "smoke",
                   "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, env=environment,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert trimesh.load(tmp_path / "beam_2N.ply", process=False).is_watertight
    assert bounding_box_error(tmp_path / "beam_2N.ply", 2.0).max() <= SMOKE_RENDER_REACH * bent_beam.LENGTH
    extent = np.diff(bent_beam.bounds(2.0), axis=0)
    assert np.all(bounding_box_error(tmp_path / "beam_seen.ply", 2.0) <= ESTIMATE_TOLERANCE * extent)
    imported, exported = load(tmp_path / "beam.npz"), import_folder(tmp_path / "beam_folder")
    np.testing.assert_array_equal(exported.object_offsets, imported.object_offsets)
    for want, got in zip(imported, exported):
        assert got.key == want.key and np.array_equal(got.points, want.points)
