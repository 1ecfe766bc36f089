"""A folder of scans with an analytic answer: a beam (a trimesh box) bent by a known field, in millimetres.

The beam is ``WIDTH`` (x) by ``THICKNESS`` (y) by ``LENGTH`` (z, from the
grip at z = 0 to the tip), clamped at z = 0. A force F_y (newtons) pressed
near the tip bends it along y by the cantilever's tip-load curve,
v(z) = COMPLIANCE * F_y * s^2 (3 - s) / 2 with s = z / LENGTH, so the tip moves
by COMPLIANCE * F_y and the bounding box of a bent beam is known exactly
(``bounds``). ``write_folder`` writes the nominal beam and one press per
entry of ``FORCES`` as STL meshes in millimetres with their scene records,
the folder docs/own_data.md imports.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

LENGTH, WIDTH, THICKNESS = 0.2, 0.04, 0.01  # metres
COMPLIANCE = 0.01  # metres of tip deflection per newton
FORCES = (-2.0, -1.0, 1.0, 2.0)  # F_y of the presses, newtons
CONTACT_S = 0.9  # where along the beam (z / LENGTH) it is pressed
MILLIMETRES = 1000.0


def deflection(force_y: float, s: np.ndarray) -> np.ndarray:
    """The y displacement (metres) at s = z / LENGTH under F_y."""
    return COMPLIANCE * force_y * s**2 * (3.0 - s) / 2.0


def bent_beam(force_y: float) -> trimesh.Trimesh:
    """The closed beam mesh under F_y, metres (edges at most 5 mm, so it bends smoothly)."""
    box = trimesh.creation.box((WIDTH, THICKNESS, LENGTH)).subdivide_to_size(0.005)
    vertices = box.vertices + [0.0, 0.0, LENGTH / 2]
    vertices[:, 1] += deflection(force_y, vertices[:, 2] / LENGTH)
    return trimesh.Trimesh(vertices, box.faces, process=False)


def bounds(force_y: float) -> np.ndarray:
    """(2, 3) the analytic bounding box (low, high) of the beam under F_y, metres."""
    tip = float(deflection(force_y, 1.0))
    return np.array([[-WIDTH / 2, -THICKNESS / 2 + min(tip, 0.0), 0.0],
                     [WIDTH / 2, THICKNESS / 2 + max(tip, 0.0), LENGTH]])


def contact_point(force_y: float) -> np.ndarray:
    """(3,) metres: the point pressed, on the face the force pushes into (below for F_y > 0)."""
    face = -THICKNESS / 2 if force_y > 0 else THICKNESS / 2
    return np.array([0.0, face + float(deflection(force_y, CONTACT_S)), CONTACT_S * LENGTH])


def records() -> dict[str, dict]:
    """File stem -> the scene record ``write_folder`` writes: 'nominal', then 'press_<i>' per force."""
    found = {"nominal": {"object": "beam", "units": "mm", "nominal": True, "surface": "nominal.stl"}}
    for index, force_y in enumerate(FORCES):
        contact = [round(float(v) * MILLIMETRES, 3) for v in contact_point(force_y)]
        found[f"press_{index}"] = {"object": "beam", "units": "mm", "surface": f"press_{index}.stl",
                                   "force": [0.0, force_y, 0.0], "contact": [contact]}
    return found


def write_folder(root: Path) -> Path:
    """Writes ``root/beam/``: nominal.stl and press_<i>.stl (millimetres) with their .json records."""
    folder = Path(root) / "beam"
    folder.mkdir(parents=True, exist_ok=True)
    for stem, record in records().items():
        mesh = bent_beam(record.get("force", [0.0, 0.0, 0.0])[1])
        mesh.apply_scale(MILLIMETRES)
        mesh.export(folder / record["surface"])
        (folder / f"{stem}.json").write_text(json.dumps(record, indent=2) + "\n")
    return Path(root)
