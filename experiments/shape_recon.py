"""Table I: shape reconstruction with known deformations, nominal and deformed shapes apart.

Split ``known``: every scene is both trained on and reconstructed (the paper,
Section V-C). Reconstructions use only each scene's object, contact points
and force.

    python -m experiments.shape_recon [--method ssd|virdo|all] [--preset paper|cpu|smoke]
                                      [--data PATH] [--out DIR] [--seed N] [--fresh]

Writes ``results/shape_recon/known/`` by default: ``metrics.json`` (with
``nominal`` and ``deformed`` summaries per method), ``table.md``,
``figures/``, ``meshes/`` and the training runs in ``runs/<method>``.
"""

from __future__ import annotations

import argparse

from experiments import cli, common, tables
from ssd_jax import scoring

EXPERIMENT = "shape_recon"
SPLIT = "known"


def render_table(document: dict) -> str:
    """table.md: Table I with the paper's numbers beside ours, then the run's facts and figures."""
    return ("# Table I: shape reconstruction with known deformations (CD x 1e3)\n\n"
            + tables.table_i(document) + tables.run_metrics_table(document, ("nominal", "deformed"))
            + tables.run_notes(document)
            + tables.figure_links(document))


def main(argv: list[str] | None = None) -> dict:
    """Runs Table I; returns the metrics document written."""
    parser = argparse.ArgumentParser(prog=f"python -m experiments.{EXPERIMENT}",
                                     description="Table I: shape reconstruction, known deformations")
    common.add_common_options(parser)
    args = parser.parse_args(argv)
    settings = common.settings_from_args(args)
    split = common.make_split(SPLIT, common.load_dataset(settings.data_path))
    out_dir = args.out or common.default_out(EXPERIMENT, SPLIT)
    document = common.run_split(EXPERIMENT, SPLIT, split, settings, out_dir, options={},
                                render_table=render_table, groups=tuple(scoring.SCENE_GROUPS))
    common.print_summary(document, out_dir)
    return document


if __name__ == "__main__":
    cli.run(main)
