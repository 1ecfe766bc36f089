"""Command line: simulate a dataset and write it.

    python -m ssd_jax.sim [--debug] --out PATH [--preset paper|small|tiny] [--seed N]
                                  [--preview DIR] [--format npz|virdo]

Prints, per object, its Young's modulus, the range of its forces and
deflections and the Chamfer x 1e3 between its nominal shape and its
deformations (min / median / max: what answering with the nominal shape would
score, so how hard the data is), then the wall time and peak memory of the run.
An error of the input (``ssd_jax.console.USER_ERRORS``: an unwritable
``--out``, say) is one line, ``error: ...``, with exit status 1; ``--debug``
shows its traceback.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

from ssd_jax.console import bounded_int, one_line_output
from ssd_jax.data import save
from ssd_jax.scoring import nominal_shape_x1e3
from ssd_jax.sim.dataset import PRESETS, simulate

SUFFIXES = {"npz": (".npz",), "virdo": (".pickle", ".pkl")}
MAX_SEED = 2**32 - 1


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    """The parsed command line; argparse's usage error (exit status 2) for a bad option."""
    parser = argparse.ArgumentParser(
        prog="python -m ssd_jax.sim", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--out", required=True, type=Path, help="output file (.npz, or .pickle for virdo)"
    )
    parser.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="dataset size")
    parser.add_argument(
        "--seed", default=0, type=bounded_int(0, MAX_SEED), help="random seed of load cases and sampling, "
        f"0 <= N <= {MAX_SEED:,}"
    )
    parser.add_argument("--preview", type=Path, help="directory for PNG pictures of every object")
    parser.add_argument("--format", default="npz", choices=sorted(SUFFIXES), help="file format")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    arguments = parser.parse_args(argv)
    if arguments.out.suffix not in SUFFIXES[arguments.format]:
        parser.error(
            f"--out {arguments.out}: format '{arguments.format}' needs a file name ending in "
            + " or ".join(SUFFIXES[arguments.format])
        )
    return arguments


def main(argv: list[str] | None = None) -> int:
    """Simulates, writes and describes the dataset; an input error ends in one line unless ``--debug``."""
    arguments = parse_arguments(argv)
    with one_line_output(arguments.debug, "(python -m ssd_jax.sim --debug ... shows the traceback)"):
        return simulate_and_write(arguments)


def simulate_and_write(arguments: argparse.Namespace) -> int:
    """The command's work: simulate, save, print the dataset's facts (and previews)."""
    start = time.perf_counter()
    dataset, simulations = simulate(arguments.preset, arguments.seed, progress=True)
    save(dataset, arguments.out)
    print(f"wrote {len(dataset)} scenes of {len(simulations)} objects to {arguments.out}")
    nominal_scores = nominal_shape_x1e3(dataset)
    for sim in simulations:
        scores = [v for (object_id, _), v in nominal_scores.items() if object_id == sim.object_id]
        magnitudes = [case.magnitude for case in sim.load_cases]
        percent = 100.0 * sim.max_displacement / sim.utensil.length
        print(
            f"  object {sim.object_id} {sim.utensil.name:16s}"
            f" length {1e3 * sim.utensil.length:5.1f} mm"
            f"  E {sim.youngs_modulus / 1e9:5.2f} GPa"
            f"  |F| {min(magnitudes):.2f}-{max(magnitudes):.2f} N"
            f"  max displacement {1e3 * sim.max_displacement.min():.1f}-"
            f"{1e3 * sim.max_displacement.max():.1f} mm ({percent.min():.1f}-{percent.max():.1f} %)"
            f"  scale {sim.scale:.4f} m"
            f"  nominal-vs-deformed CD x1e3 {min(scores):.3f} / {np.median(scores):.3f} / {max(scores):.3f}"
        )
    every = list(nominal_scores.values())
    print(f"nominal-vs-deformed Chamfer x 1e3 over all {len(every)} deformations: min {min(every):.3f}, "
          f"median {np.median(every):.3f}, max {max(every):.3f}")
    if arguments.preview is not None:
        from ssd_jax.sim.preview import write_previews

        paths = write_previews(simulations, dataset, arguments.preview)
        print(f"wrote {len(paths)} preview pictures to {arguments.preview}")
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"wall time {time.perf_counter() - start:.1f} s, peak memory {peak_mib:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
