"""Table III and *No deformed*: a target object learnt from its nominal shape plus k deformations.

``--k 0`` is the paper's *No deformed* (split ``no_deformed``: every scene of
the other objects and the target's nominal shape in training, the target's
deformations in test); ``--k 1..4`` is *k deformed* (split ``k_deformed``:
as before plus k of the target's deformations, chosen by ``--seed``, in
training; the others in test). The paper's target is object 2;
``--target all`` runs every object in turn, each with its own training.

    python -m experiments.object_gen --k 0|1|2|3|4 [--target 2|all] [--adapt [--retrained DIR]]
                                     [--method ssd|virdo|all] [--preset paper|cpu|smoke]
                                     [--data PATH] [--out DIR] [--seed N] [--fresh]

``--adapt`` (``--method ssd`` or ``virdo``) does not retrain: the method trained
once without the target learns the target's code from the split's training
scenes of it (``experiments.adaptation``; SSD may fit its networks too). It
writes ``--out`` (by default ``<stem>_adapt`` for SSD or ``<stem>_adapt_virdo``
beside the retrained run's default folder), keeps the base run in
``adapt_base[_target<T>]`` beside it, and is compared with the retrained run
in ``--retrained`` (default: that run's default folder).

Writes by default ``results/object_gen/no_deformed`` (k = 0) or
``results/object_gen/k<k>`` for the paper's target; another target T goes to
``..._target<T>``, and ``--target all`` to ``..._all/target<T>`` per object. A target without a
nominal scene is refused for ``--k 0``, before any training: nothing of it
would be in its training set.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from experiments import adaptation, cli, common, paper_numbers, tables
from ssd_jax import methods

EXPERIMENT = "object_gen"
KS = (0,) + paper_numbers.TABLE_III_KS
ADAPT_FOLDERS = {"ssd": "_adapt", "virdo": "_adapt_virdo"}  # --adapt's folder: the run's name + this


def split_name(k: int) -> str:
    """``no_deformed`` for k = 0, else ``k_deformed``."""
    return "no_deformed" if k == 0 else "k_deformed"


def split_options(k: int, target: int, seed: int) -> dict:
    """The options ``splits.make`` takes for this k and target."""
    return {"target": target} if k == 0 else {"target": target, "k": k, "seed": seed}


def run_stem(k: int) -> str:
    """``no_deformed`` or ``k<k>``: the result directory's name for the paper's target."""
    return "no_deformed" if k == 0 else f"k{k}"


def parse_target(text: str) -> int | str:
    """``--target``: an object id or ``all``."""
    if text == "all":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--target must be an object id or 'all', got {text!r}")


def render_table(document: dict) -> str:
    """table.md: Table III (with *No deformed* as k = 0), this run's column filled."""
    options = document["options"]
    note = "" if options["target"] == paper_numbers.PAPER_TARGET_OBJECT else (
        f"\nTarget object {options['target']}; the paper's numbers are for object "
        f"{paper_numbers.PAPER_TARGET_OBJECT}.\n")
    return ("# Table III: object generalisation, k deformed samples of the target (CD x 1e3)\n\n"
            + tables.table_iii({options.get("k", 0): document}) + note
            + tables.run_metrics_table(document) + tables.run_notes(document) + tables.figure_links(document))


def default_folder(stem: str, target: int | str, object_id: int) -> Path:
    """The default folder of the ordinary run of one target: ``results/object_gen/<stem>[_target<T>]``,
    or ``.../<stem>_all/target<T>`` for ``--target all``."""
    if target == "all":
        return common.default_out(EXPERIMENT, f"{stem}_all") / f"target{object_id}"
    suffix = "" if object_id == paper_numbers.PAPER_TARGET_OBJECT else f"_target{object_id}"
    return common.default_out(EXPERIMENT, stem + suffix)


def folder(out: Path | None, stem: str, target: int | str, object_id: int) -> Path:
    """The folder of one target's run: ``--out`` (``out/target<T>`` for ``--target all``), else
    ``default_folder``."""
    if out is None:
        return default_folder(stem, target, object_id)
    return Path(out) / f"target{object_id}" if target == "all" else Path(out)


def adapt_folder(out: Path | None, stem: str, target: int | str, object_id: int, method: str) -> Path:
    """The folder ``--adapt`` writes: ``--out``'s (``folder``), else the retrained run's default folder
    with ``ADAPT_FOLDERS[method]`` appended."""
    if out is not None:
        return folder(out, stem, target, object_id)
    default = default_folder(stem, target, object_id)
    return default.with_name(default.name + ADAPT_FOLDERS[method])


def base_name(object_id: int) -> str:
    """The folder of the adaptation's base run, beside the adaptation's: ``adapt_base[_target<T>]``."""
    return "adapt_base" if object_id == paper_numbers.PAPER_TARGET_OBJECT else f"adapt_base_target{object_id}"


def main(argv: list[str] | None = None) -> list[dict]:
    """Runs one k for one target (or every target); returns the metrics documents written."""
    parser = argparse.ArgumentParser(prog=f"python -m experiments.{EXPERIMENT}",
                                     description="Table III / No deformed: object generalisation")
    parser.add_argument("--k", type=int, choices=KS, default=0,
                        help="deformations of the target in training (0 = No deformed)")
    parser.add_argument("--target", type=parse_target, default=None,
                        help="target object id, or 'all' (default: the preset's, object 2 "
                             "as in the paper; object 1 on the smoke data)")
    parser.add_argument("--adapt", action="store_true",
                        help="SSD or VIRDO without retraining: fit the target's code to a model trained without "
                             "it, into --out (default: beside the retrained run's folder; experiments.adaptation)")
    parser.add_argument("--retrained", type=Path, default=None, metavar="DIR",
                        help="with --adapt: the folder of the retrained run to compare with (default: its default "
                             "folder; with --target all, DIR/target<T>)")
    common.add_common_options(parser)
    args = parser.parse_args(argv)
    if args.adapt and args.method not in ADAPT_FOLDERS:
        parser.error(f"--adapt takes --method {' or '.join(ADAPT_FOLDERS)}; got --method {args.method}")
    if args.retrained is not None and not args.adapt:
        parser.error("--retrained names the run an --adapt run is compared with; add --adapt")
    settings = common.settings_from_args(args)
    dataset = common.load_dataset(settings.data_path)
    target = settings.preset.target if args.target is None else args.target
    stem = run_stem(args.k)
    planned = []
    for object_id in dataset.object_ids if target == "all" else (target,):
        options = split_options(args.k, object_id, settings.seed)
        split = common.make_split(split_name(args.k), dataset, **options)
        if methods.objects_without_training(split.train, split.test):
            raise SystemExit(f"error: --k {args.k} --target {object_id}: {settings.data_path} has no nominal scene "
                             f"of object {object_id}, so its training set shows nothing of the object and its "
                             "deformations would be answered by an untrained code")
        planned.append((object_id, options, split))
    documents = []
    for object_id, options, split in planned:
        if args.adapt:
            adapt_dir = adapt_folder(args.out, stem, target, object_id, args.method)
            documents.append(adaptation.run(args.k, object_id, split, split_name(args.k), options, dataset, settings,
                                            adapt_dir, adapt_dir.parent / base_name(object_id),
                                            folder(args.retrained, stem, target, object_id), args.method))
            continue
        out_dir = folder(args.out, stem, target, object_id)
        document = common.run_split(EXPERIMENT, split_name(args.k), split, settings, out_dir,
                                    options, render_table=render_table)
        common.print_summary(document, out_dir)
        documents.append(document)
    return documents


if __name__ == "__main__":
    cli.run(main)
