"""Table II: force generalisation, one column (split) per run.

Splits (DESIGN.md, "Splits"): ``random`` (5 forces per object withheld at
random, by ``--seed``), ``lowest`` (the 5 smallest ||u|| withheld), ``highest``
(the 5 largest withheld), ``direction`` (train on u_y >= 0, test on u_y < 0).
The number withheld follows the preset (5, or 1 on the tiny smoke data).

    python -m experiments.force_gen --split random|lowest|highest|direction
                                    [--method ssd|virdo|all] [--preset paper|cpu|smoke]
                                    [--data PATH] [--out DIR] [--seed N] [--fresh]

Writes ``results/force_gen/<split>/`` by default. ``--split highest`` with
every other option at its default is the project's main job.
"""

from __future__ import annotations

import argparse

from experiments import cli, common, paper_numbers, tables

EXPERIMENT = "force_gen"
SPLITS = paper_numbers.TABLE_II_SPLITS


def split_options(split: str, settings: common.Settings) -> dict:
    """The options ``splits.make`` takes for this split under this preset."""
    if split == "direction":
        return {}
    options = {"num_withheld": settings.preset.num_withheld}
    if split == "random":
        options["seed"] = settings.seed
    return options


def render_table(document: dict) -> str:
    """table.md: Table II with this run's column filled, the paper's numbers beside ours."""
    return ("# Table II: force generalisation (CD x 1e3)\n\n"
            + tables.table_ii({document["split"]: document}) + tables.run_metrics_table(document)
            + tables.run_notes(document)
            + tables.figure_links(document))


def main(argv: list[str] | None = None) -> dict:
    """Runs one column of Table II; returns the metrics document written."""
    parser = argparse.ArgumentParser(prog=f"python -m experiments.{EXPERIMENT}",
                                     description="Table II: force generalisation, one split")
    parser.add_argument("--split", choices=SPLITS, default="highest",
                        help="which forces are withheld from training (default: highest)")
    common.add_common_options(parser)
    args = parser.parse_args(argv)
    settings = common.settings_from_args(args)
    options = split_options(args.split, settings)
    split = common.make_split(args.split, common.load_dataset(settings.data_path), **options)
    out_dir = args.out or common.default_out(EXPERIMENT, args.split)
    document = common.run_split(EXPERIMENT, args.split, split, settings, out_dir, options,
                                render_table=render_table)
    common.print_summary(document, out_dir)
    return document


if __name__ == "__main__":
    cli.run(main)
