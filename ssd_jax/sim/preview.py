"""PNG pictures of simulated objects: the nominal shape and several deformations.

One figure per object (``<index>_<name>.png``), normalised coordinates:

* top: the nominal shape seen along y (z horizontal, x vertical), with every
  load case's contact centre (orange: u_y > 0, pressed from below; blue: u_y < 0);
* below: side views (z horizontal, y vertical) of four load cases
  from the smallest to the largest force, the nominal shape in grey, the
  deformed one coloured, its contact points in red and the force drawn as an
  arrow (its z-y components) at the patch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ssd_jax.data import Dataset
from ssd_jax.sim.dataset import ObjectSimulation

ARROW_LENGTH = 0.35  # normalised length of the arrow of an object's largest force


def _shown_cases(simulation: ObjectSimulation, count: int = 4) -> list[int]:
    """Indices of ``count`` load cases spread from the smallest to the largest force."""
    order = np.argsort([case.magnitude for case in simulation.load_cases])
    picks = np.unique(np.round(np.linspace(0, len(order) - 1, count)).astype(int))
    return [int(order[p]) for p in picks]


def plot_object(simulation: ObjectSimulation, dataset: Dataset, path: Path) -> Path:
    """Writes the preview figure of one object to ``path`` (PNG)."""
    nominal = simulation.states[0]
    cases = _shown_cases(simulation)
    figure = Figure(figsize=(10.0, 2.6 * (1 + len(cases))))  # no pyplot: the process's backend is left alone
    axes = figure.subplots(1 + len(cases), 1, sharex=True)
    top = axes[0]
    top.scatter(nominal[:, 2], nominal[:, 0], s=0.3, c="0.5")
    for case in simulation.load_cases:
        centre = np.array(simulation.utensil.planform(*case.centre_st)) - simulation.centre[[0, 2]]
        x, z = centre / simulation.scale
        top.plot(z, x, "o", ms=4, color="tab:orange" if case.pushes_bottom_face else "tab:blue")
    top.set(
        title=f"object {simulation.object_id} {simulation.utensil.name}: nominal seen along y; "
        "contact centres (orange u_y > 0, blue u_y < 0); "
        f"E = {simulation.youngs_modulus / 1e9:.2f} GPa",
        ylabel="x",
        ylim=(-0.35, 0.35),
    )
    top.set_aspect("equal")
    largest = max(case.magnitude for case in simulation.load_cases)
    for axis, index in zip(axes[1:], cases):
        case = simulation.load_cases[index]
        state = simulation.states[1 + index]
        scene = dataset.scene(simulation.object_id, case.deform_id)
        axis.scatter(nominal[:, 2], nominal[:, 1], s=0.3, c="0.75", label="nominal")
        axis.scatter(state[:, 2], state[:, 1], s=0.3, c="tab:green", label="deformed")
        axis.scatter(scene.contact[:, 2], scene.contact[:, 1], s=3, c="red", label="contact")
        anchor = scene.contact.mean(axis=0)
        start = anchor - case.force / largest * ARROW_LENGTH  # the arrow ends at the patch
        axis.annotate(
            "",
            xy=(anchor[2], anchor[1]),
            xytext=(start[2], start[1]),
            arrowprops={"arrowstyle": "-|>", "color": "red", "lw": 1.5},
        )
        percent = 100.0 * simulation.max_displacement[index] / simulation.utensil.length
        axis.set(
            title=f"side view, deformation {case.deform_id}: "
            f"F = {np.round(case.force, 2).tolist()} N "
            f"(|F| = {case.magnitude:.2f} N), max displacement "
            f"{1e3 * simulation.max_displacement[index]:.1f} mm ({percent:.1f} % of length)",
            ylabel="y",
            ylim=(-0.35, 0.35),
        )
        axis.set_aspect("equal")
    axes[-1].set(xlabel="z", xlim=(-1, 1))
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    return path


def write_previews(
    simulations: tuple[ObjectSimulation, ...], dataset: Dataset, directory: str | Path
) -> list[Path]:
    """One PNG per object in ``directory``; returns their paths."""
    directory = Path(directory)
    return [
        plot_object(sim, dataset, directory / f"{sim.object_id}_{sim.utensil.name}.png")
        for sim in simulations
    ]
