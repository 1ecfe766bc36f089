"""Gathers every ``metrics.json`` under ``results/`` into ``results/REPORT.md``.

The page holds the paper's four tables with the paper's numbers and ours
side by side (Table III with *No deformed* as k = 0, for the paper's target
object 2; other targets in a table of their own), the list of every run with
its budget, failures and wall times, and the runs' figures. Where several
runs fill the same cell (same experiment, split and options), the newest
one (by its ``finished`` time) is shown and all are listed; ``--preset``
fills the tables from the runs of one training budget only (every run is
still listed); ``--data`` keeps only the runs of one dataset (a second
simulator seed, say), in the tables and in the list.

    python -m experiments.report [--results DIR] [--preset paper|cpu|smoke] [--data FILE_NAME]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from experiments import cli, paper_numbers, tables
from experiments.common import EXPERIMENT_PRESETS, RESULTS_ROOT
from ssd_jax.io import markdown_table, write_text

REPORT_NAME = "REPORT.md"
TABLE_EXPERIMENTS = ("shape_recon", "force_gen", "object_gen")  # runs with per-method results


def find_documents(results_root: Path) -> list[tuple[Path, dict]]:
    """(path relative to ``results_root``, document) of every metrics.json, sorted by path."""
    found = []
    for path in sorted(Path(results_root).rglob("metrics.json")):
        found.append((path.relative_to(results_root), json.loads(path.read_text())))
    return found


def newest(documents: list[tuple[Path, dict]]) -> tuple[Path, dict] | None:
    """The document with the latest ``finished`` timestamp (ISO strings sort in time order)."""
    return max(documents, key=lambda item: item[1]["finished"], default=None)


def select(found, experiment: str, keep=lambda d: True) -> list[tuple[Path, dict]]:
    """The documents of one experiment that ``keep`` accepts."""
    return [(p, d) for p, d in found if d.get("experiment") == experiment and keep(d)]


def object_gen_k(document: dict) -> int:
    """k of an object_gen run (0 = No deformed)."""
    return int(document["options"].get("k", 0))


def source_line(cells: dict) -> str:
    """'cells from: ...' naming the run directory and preset behind each filled column."""
    parts = [f"{label}: `{path.parent}` (preset {doc['preset']})"
             for label, (path, doc) in cells.items()]
    return "\nCells from " + ("; ".join(parts) if parts else "no run yet") + ".\n"


def comparison(label: str, method: str, paper: tuple[str, str] | str | None,
               entry: dict | None) -> str | None:
    """'- SSD, Highest: ours 1.2 vs paper 1.993: at or below the paper', None if a side is missing."""
    if paper is None or entry is None or entry["cd_mean"] is None:
        return None
    published = paper_numbers.value(paper[0] if isinstance(paper, tuple) else paper)
    ours = entry["cd_mean"]
    verdict = ("at or below the paper" if ours <= published
               else f"{ours / published:.2f}x the paper")
    failed = f" ({entry['num_failures']} failed)" if entry["num_failures"] else ""
    return (f"- {paper_numbers.METHOD_NAMES[method]}, {label}: ours {ours:.4g}{failed} vs paper "
            f"{published:g}: {verdict}")


def comparisons(table_one, table_two: dict, table_three: dict) -> list[str]:
    """Every filled cell of Tables I-III set against the paper's mean."""
    lines = []
    for method in tables.ROW_ORDER:
        if table_one is not None:
            entry = table_one[1]["methods"].get(method)
            for group in ("nominal", "deformed"):
                lines.append(comparison(f"Table I {group}", method,
                                        paper_numbers.table_i(method, group),
                                        None if entry is None else entry[group]))
        for split, (_, document) in table_two.items():
            lines.append(comparison(f"Table II {split}", method,
                                    paper_numbers.table_ii(method, split),
                                    document["methods"].get(method)))
        for k, (_, document) in table_three.items():
            label = "No deformed" if k == 0 else f"Table III k = {k}"
            lines.append(comparison(label, method, paper_numbers.object_gen(method, k),
                                    document["methods"].get(method)))
    return [line for line in lines if line is not None]


def probes_table(probes: list[tuple[Path, dict]]) -> str:
    """One row per ``experiments.virdo_probe`` run: its weight, and the state at its last record."""
    header = ["run", "k_sdf", "epochs", "normal term", "surface slope (median)",
              "interior negative", "nominal meshes", "wall s"]
    rows = []
    for path, document in probes:
        last = document["records"][-1]
        slopes = [o["surface_slope"] for o in last["objects"].values()]
        inside = [o["inside_negative"] for o in last["objects"].values()]
        scores = [m["cd"] for m in document["meshes"].values() if "cd" in m]
        failed = len(document["meshes"]) - len(scores)
        meshes = f"{failed} of {len(document['meshes'])} failed"
        if scores:
            meshes += f"; CD x 1e3 {min(scores):.3g}-{max(scores):.3g}"
        start = document["k_sdf_start"]
        weight = f"{document['config']['k_sdf']:g}" if start is None else (
            f"{start:g} -> {document['config']['k_sdf']:g}")
        rows.append([f"`{path.parent}`", weight, str(document["epochs"]),
                     f"{last['loss/normal']:.2f}", f"{min(slopes):.2f}-{max(slopes):.2f}",
                     f"{min(inside):.2f}-{max(inside):.2f}", meshes,
                     f"{document['wall_seconds']:.0f}"])
    return markdown_table(header, rows)


def same_data(recorded: str | None, data: str | None) -> bool:
    """Whether a run's recorded ``data`` is ``data``: the same string or the same file name (None: any)."""
    return data is None or (recorded is not None and (recorded == data or Path(recorded).name == Path(data).name))


def build_report(results_root: Path, preset: str | None = None, data: str | None = None) -> str:
    """The markdown of REPORT.md for the runs under ``results_root``.

    With ``preset`` the tables and the run list hold only runs of that preset,
    with ``data`` only runs of that dataset (its recorded name or file name);
    None = any.
    """
    results_root = Path(results_root)
    every_run = [(p, d) for p, d in find_documents(results_root) if same_data(d.get("data"), data)]
    found = [(p, d) for p, d in every_run if preset is None or d.get("preset") == preset]
    shown: list[tuple[Path, dict]] = []
    budget = "any preset" if preset is None else f"preset `{preset}` only"
    lines = ["# Results: the paper's tables, its numbers beside ours\n",
             "Chamfer distance x 1e3 on normalised coordinates, mean ± std over test scenes "
             "(failures counted apart, never dropped). Paper: the SSD paper, Section V. "
             f"Tables from runs of {budget}; every run is listed below.\n"]

    table_one = newest(select(found, "shape_recon"))
    lines += ["## Table I: shape reconstruction with known deformations\n",
              tables.table_i(None if table_one is None else table_one[1]),
              source_line({} if table_one is None else {"known": table_one})]
    shown += [table_one] if table_one else []

    table_two = {}
    for split in paper_numbers.TABLE_II_SPLITS:
        chosen = newest(select(found, "force_gen", lambda d, s=split: d["split"] == s))
        if chosen:
            table_two[split] = chosen
    lines += ["## Table II: force generalisation\n",
              tables.table_ii({split: doc for split, (_, doc) in table_two.items()}),
              source_line(table_two)]
    shown += list(table_two.values())

    target = paper_numbers.PAPER_TARGET_OBJECT
    object_runs = select(found, "object_gen")
    table_three = {}
    for k in (0,) + paper_numbers.TABLE_III_KS:
        chosen = newest([(p, d) for p, d in object_runs
                         if object_gen_k(d) == k and d["options"]["target"] == target])
        if chosen:
            table_three[k] = chosen
    lines += [f"## Table III and *No deformed* (k = 0): object generalisation, target object "
              f"{target}\n",
              tables.table_iii({k: doc for k, (_, doc) in table_three.items()}),
              source_line({f"k = {k}": item for k, item in table_three.items()})]
    shown += list(table_three.values())
    other_targets = sorted({d["options"]["target"] for _, d in object_runs} - {target})
    for other in other_targets:
        cells = {}
        for k in (0,) + paper_numbers.TABLE_III_KS:
            chosen = newest([(p, d) for p, d in object_runs
                             if object_gen_k(d) == k and d["options"]["target"] == other])
            if chosen:
                cells[k] = chosen
        lines += [f"### Target object {other} (the paper's numbers are for object {target})\n",
                  tables.table_iii({k: doc for k, (_, doc) in cells.items()}),
                  source_line({f"k = {k}": item for k, item in cells.items()})]
        shown += list(cells.values())

    columns = {}
    if table_one:
        columns.update({f"known, {group}": (table_one[1], group) for group in ("nominal", "deformed")})
    columns.update({split: (doc, None) for split, (_, doc) in table_two.items()})
    columns.update({("No deformed" if k == 0 else f"k = {k}"): (doc, None) for k, (_, doc) in table_three.items()})
    lines += ["## Chamfer beside F-score and normal consistency\n",
              "Tables I-III again, with the F-score at tau = 0.01 and 0.02 (normalised units) and the "
              "normal consistency (mean |cos| of nearest pairs, both ways), from the same samples as "
              "the Chamfer distance; mean ± std over the successful scenes.\n",
              tables.metrics_table(columns) if columns else "No run yet.\n"]

    table_four = newest(select(found, "efficiency"))
    lines += ["## Table IV: model efficiency\n",
              tables.table_iv({} if table_four is None else table_four[1]["methods"])]
    if table_four is None:
        lines.append("\nNo efficiency run yet: `python -m experiments.efficiency`.\n")
    else:
        path, document = table_four
        lines.append(f"\nFrom `{path.parent}`: rendering measured on `{document['device']}`, "
                     f"median of {document['repeats']} reconstructions; training time read from "
                     + ", ".join(f"{m}: `{e['source_metrics'] or 'trained by efficiency'}`"
                                 for m, e in document["methods"].items()) + ".\n")

    lines += beyond_the_paper(found)

    probes = select(found, "virdo_probe")
    if probes:
        lines += ["## VIRDO pretraining probes (`python -m experiments.virdo_probe`)\n",
                  "Stage 1 on the nominal scenes with the on-surface weight k_sdf; the state at "
                  "the last record (per-object ranges) and the nominal meshes. A true SDF has "
                  "surface slope 1 and interior negative 1.\n", probes_table(probes)]

    lines += ["## Ours against the paper (mean CD x 1e3)\n"]
    lines += comparisons(table_one, table_two, table_three) or ["No filled cell yet."]
    lines += ["", "## Every run\n", runs_table(every_run)]
    data_files = sorted({d["data"] for _, d in every_run if "data" in d})
    lines += ["Data: " + ", ".join(f"`{path}`" for path in data_files) + "\n"]
    lines.append("## Figures\n")
    for path, document in shown:
        lines.append(f"### {document['experiment']} / {path.parent}\n")
        lines.append(tables.figure_links(document, prefix=f"{path.parent.as_posix()}/"))
    return "\n".join(lines)


def beyond_the_paper(found: list[tuple[Path, dict]]) -> list[str]:
    """Sections of the runs beyond the paper's tables: state estimation (each run's table) and new
    objects without retraining (one row per adapted run: its CD and seconds beside retraining's)."""
    from experiments import adaptation, state_estimation

    lines = []
    for path, document in select(found, "state_estimation"):
        table = state_estimation.render_table(document).split("\n", 1)[1]  # without its title
        lines += [f"## State estimation, {document['split']} split (`{path.parent}`)\n", table]
    methods_order = list(adaptation.DISPLAY)
    adapted = sorted(select(found, "object_gen_adapt"),
                     key=lambda item: (methods_order.index(adaptation.adapted_method(item[1])),
                                       item[1]["options"]["target"], object_gen_k(item[1])))
    if adapted:
        rows = []
        for path, document in adapted:
            method = adaptation.adapted_method(document)
            entry, facts = document["methods"][method], document["adaptation"]
            retrain = facts["retraining"] or {}
            fitted = adaptation.fitted_text(facts["adapt_config"])
            validation = facts.get("validation")
            chosen_by = f"{validation['seconds']:.0f}" if validation and validation["candidates"] else "-"
            rows.append([adaptation.DISPLAY[method], str(document["options"]["target"]), str(object_gen_k(document)),
                         fitted,
                         tables.fmt_ours(entry), f"{facts['adapt_seconds']:.1f}", chosen_by,
                         tables.fmt_ours(retrain) if retrain else "not run",
                         f"{retrain['train_seconds']:.0f}" if retrain else "-", f"`{path.parent}`"])
        lines += ["## A new object without retraining (`object_gen --adapt`)\n",
                  "Each method trained once without the target, then the target's code fitted to its k + 1 "
                  "training scenes with the networks frozen or, for SSD where a held-out training scene chose "
                  "it, with the networks fitted too (the choice's seconds apart), beside retraining on the "
                  "split (CD x 1e3).\n",
                  markdown_table(["method", "target", "k", "fitted", "adapted", "adaptation s", "choosing s",
                                  "retrained", "retraining s", "run"], rows)]
    return lines


def runs_table(found: list[tuple[Path, dict]]) -> str:
    """One row per (run, method): options, preset, result, failures, training and wall times."""
    header = ["run", "split", "options", "preset", "method", "CD x 1e3", "failed", "epochs",
              "training s", "run wall s"]
    rows = []
    for path, document in found:
        if document.get("experiment") not in TABLE_EXPERIMENTS:
            continue
        for method, entry in document["methods"].items():
            rows.append([f"`{path.parent}`", document["split"], str(document["options"]),
                         document["preset"], method, tables.fmt_ours(entry),
                         f"{entry['num_failures']}/{entry['num_test_scenes']}",
                         str(entry["epochs"]), f"{entry['train_seconds']:.1f}",
                         f"{document['wall_seconds']:.1f}"])
    return markdown_table(header, rows)


def main(argv: list[str] | None = None) -> Path:
    """Writes ``<results>/REPORT.md``; returns its path."""
    parser = argparse.ArgumentParser(prog="python -m experiments.report",
                                     description="gather results/**/metrics.json into REPORT.md")
    parser.add_argument("--results", type=Path, default=RESULTS_ROOT,
                        help="folder searched for metrics.json (default results/)")
    parser.add_argument("--preset", choices=tuple(EXPERIMENT_PRESETS), default=None,
                        help="fill the tables from runs of this preset only (default: any)")
    parser.add_argument("--data", default=None,
                        help="only runs of this dataset, by file name, e.g. sim_paper_seed1_v3.npz (default: any)")
    args = parser.parse_args(argv)
    if not Path(args.results).is_dir():
        raise SystemExit(f"{args.results} is not a folder; run an experiment first")
    path = Path(args.results) / REPORT_NAME
    write_text(build_report(args.results, args.preset, args.data), path)
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    cli.run(main)
