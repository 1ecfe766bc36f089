"""One method's entry of a fresh run, merged into a committed results folder of the same run.

    python -m experiments.merge --from results/x/force_gen/random --into docs/results/force_gen/random
                                --method nearest

For a method rerun alone (its own ``--out``) while the other methods' entries of a
committed folder stay as they were: the entry of ``--method`` in ``FROM/metrics.json``
replaces the one in ``INTO/metrics.json``, with ``merged_from`` naming the run it came
from (its ``finished`` time), and ``INTO/table.md`` is written again by the
experiment's own table. Both documents must be of the same experiment, split,
options, preset, seed and data (``common.identity_differences``), or nothing is
written. The figures of ``INTO`` are not redrawn: they show the method's earlier
meshes, which the merged entry says.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from experiments import cli, common
from ssd_jax.io import write_json, write_text

IDENTITY_FIELDS = ("experiment", "split", "options", "preset", "seed", "data")


def merged(source: dict, target: dict, method: str) -> dict:
    """``target`` with ``method``'s entry taken from ``source`` (the module docstring's rule)."""
    identity = {field: source.get(field) for field in IDENTITY_FIELDS}
    differences = common.identity_differences(target, identity)
    if differences:
        raise ValueError(f"not the same run: {', '.join(differences)} differ")
    if method not in source["methods"]:
        raise ValueError(f"the source run has no entry of {method!r}")
    finished = f" (finished {source['finished']})" if "finished" in source else ""  # state estimation has none
    entry = {**source["methods"][method],
             "merged_from": f"a run of {method} alone{finished}; its meshes and figures are not in this folder's"}
    methods = {**target["methods"], method: entry}
    return {**target, "methods": {name: methods[name] for name in common.METHODS if name in methods}}


def main(argv: list[str] | None = None) -> Path:
    """Merges and writes ``INTO/metrics.json`` and ``INTO/table.md``; returns the metrics path."""
    parser = argparse.ArgumentParser(prog="python -m experiments.merge", description=__doc__.split("\n")[0])
    parser.add_argument("--from", dest="source", type=Path, required=True, help="the fresh run's folder")
    parser.add_argument("--into", type=Path, required=True, help="the results folder merged into")
    parser.add_argument("--method", required=True, help="the method whose entry is taken")
    args = parser.parse_args(argv)
    source = common.harness_document(args.source / common.METRICS_FILE)
    target = common.harness_document(args.into / common.METRICS_FILE)
    for name, document in (("--from", source), ("--into", target)):
        if document is None:
            raise ValueError(f"{name}: no metrics.json of the harness there")
    document = merged(source, target, args.method)
    table = importlib.import_module(f"experiments.{document['experiment']}").render_table(document)
    write_json(document, args.into / common.METRICS_FILE)
    write_text(table, args.into / common.TABLE_FILE)
    print(f"merged {args.method} from {args.source} into {args.into}")
    return args.into / common.METRICS_FILE


if __name__ == "__main__":
    cli.run(main)
