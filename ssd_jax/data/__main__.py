"""Command line: a folder of scans into a dataset, a dataset back into a folder (``ssd_jax.data.folder``).

    python -m ssd_jax.data [--debug] import DIR --out data.npz [--seed N] [--on-surface N] [--near N]
                                                  [--uniform N] [--surface N]
    python -m ssd_jax.data [--debug] export data.npz DIR

``import`` samples every scan (the counts per scene default to the
simulator's ``paper`` preset) and writes ``--out`` atomically, so a refused
folder leaves an existing file as it was. ``export`` writes a new (or empty)
``DIR``, complete or not at all. An error of the input is one line,
``error: ...``, with exit status 1; ``--debug`` shows its traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ssd_jax.console import bounded_int, one_line_output
from ssd_jax.data import load, save
from ssd_jax.data.folder import export_folder, import_folder
from ssd_jax.data.scans import Sampling

MAX_SEED = 2**32 - 1
MAX_POINTS = 1_000_000  # points of one kind per scene


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    """The parsed command line; argparse's usage error (exit status 2) for a bad option."""
    parser = argparse.ArgumentParser(prog="python -m ssd_jax.data", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    commands = parser.add_subparsers(dest="command", required=True)
    importing = commands.add_parser("import", help="a folder of scene records and scans into a dataset .npz")
    importing.add_argument("folder", type=Path, help="the folder (ssd_jax/data/folder.py, docs/own_data.md)")
    importing.add_argument("--out", type=Path, required=True, help="the dataset to write (.npz)")
    importing.add_argument("--seed", type=bounded_int(0, MAX_SEED), default=0, help="seed of the sampling")
    defaults = Sampling()
    for option, field, what in (("--on-surface", "on_surface", "on-surface query points"),
                                ("--near", "near", "near-surface query points"),
                                ("--uniform", "uniform", "query points uniform in [-1, 1]^3"),
                                ("--surface", "surface", "points of the dense surface cloud")):
        importing.add_argument(option, dest=field, type=bounded_int(1, MAX_POINTS), default=getattr(defaults, field),
                               help=f"{what} per scene (default {getattr(defaults, field):,})")
    exporting = commands.add_parser("export", help="a dataset into a folder of scene records")
    exporting.add_argument("data", type=Path, help="the dataset (.npz or VIRDO pickle)")
    exporting.add_argument("folder", type=Path, help="a new or empty folder")
    arguments = parser.parse_args(argv)
    if arguments.command == "import" and arguments.out.suffix != ".npz":
        parser.error(f"--out {arguments.out}: the dataset is written as .npz, the format that records each "
                     "object's transform to metres")
    return arguments


def run(arguments: argparse.Namespace) -> None:
    """The command's work: import and save, or load and export; a summary line."""
    if arguments.command == "import":
        sampling = Sampling(on_surface=arguments.on_surface, near=arguments.near, uniform=arguments.uniform,
                            surface=arguments.surface)
        dataset = import_folder(arguments.folder, sampling, arguments.seed)
        path = save(dataset, arguments.out)
        print(f"{path}: {len(dataset)} scenes of {len(dataset.object_ids)} objects "
              f"({', '.join(dataset.object_names)}) from {arguments.folder}")
        return
    dataset = load(arguments.data)
    folder = export_folder(dataset, arguments.folder)
    print(f"{folder}: {len(dataset)} scene records of {len(dataset.object_ids)} objects from {arguments.data}")


def main(argv: list[str] | None = None) -> int:
    """Runs the command; an input error ends in one line unless ``--debug``."""
    arguments = parse_arguments(argv)
    with one_line_output(arguments.debug, f"(python -m ssd_jax.data --debug {arguments.command} ... shows the "
                                          "traceback)"):
        run(arguments)
    return 0


if __name__ == "__main__":
    sys.exit(main())
