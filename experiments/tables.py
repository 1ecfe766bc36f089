"""Markdown tables in the paper's layouts, the paper's numbers beside ours.

Each ``table_*`` function takes the ``metrics.json`` documents of the runs
that fill it (absent runs print "not run") and returns markdown. The same
functions write each run's ``table.md`` and the gathered ``results/REPORT.md``.
Rows follow the paper, VIRDO then SSD, after the ``nearest`` lookup (ours
only). ``metrics_table`` is the second table of every run: Chamfer beside
F-score and normal consistency.

Chamfer conventions (``ssd_jax.scoring.CONVENTIONS``): ``document_in_convention``
turns a run's Chamfer summaries into another convention, and the tables take
``convention`` for the paper's side: the paper's numbers as printed (``paper``),
doubled exactly (``pytorch3d``), or none (``l1``, ``mm``: the paper's numbers
cannot be converted into them). A cell whose run did not record what its
convention needs reads "unavailable: no per-scene <field>".
"""

from __future__ import annotations

from decimal import Decimal

from experiments import paper_numbers
from ssd_jax import scoring
from ssd_jax.io import markdown_table
from ssd_jax.scoring import FSCORE_TAUS, tau_key

ROW_ORDER = ("nearest", "virdo", "ssd")
NOT_RUN = "not run"
CHAMFER_EXPERIMENTS = ("shape_recon", "force_gen", "object_gen", "object_gen_adapt")  # documents with CD entries
CD_LABELS = {"paper": "CD x 1e3", "pytorch3d": "CD (PyTorch3D) x 1e3", "l1": "CD-L1 x 1e3", "mm": "CD mm^2"}


PAPER_FACTORS = {"paper": 1, "pytorch3d": 2}  # the conventions the paper's numbers convert into, exactly


def paper_number(number: str, convention: str = scoring.DEFAULT_CONVENTION) -> str | None:
    """A paper number, as printed, in ``convention``: itself (paper), doubled digit for digit
    (pytorch3d: '1.993' -> '3.986'), None where it cannot be converted (l1, mm)."""
    scoring.check_convention(convention)
    factor = PAPER_FACTORS.get(convention)
    if factor is None:
        return None
    return number if factor == 1 else str(factor * Decimal(number))


def summary_with_groups(entry: dict, convention: str) -> dict:
    """A method entry with its summary and its scene groups' (``scoring.SCENE_GROUPS``) in ``convention``,
    each group's from the entry's ``per_scene`` of that group."""
    per_scene = entry.get("per_scene")
    converted = scoring.summary_in_convention(entry, per_scene, convention)
    for group, keep in scoring.SCENE_GROUPS.items():
        if group in entry:
            chosen = None if per_scene is None else [e for e in per_scene if keep(e)]
            converted[group] = scoring.summary_in_convention(entry[group], chosen, convention)
    return converted


def document_in_convention(document: dict, convention: str) -> dict:
    """A metrics document with every Chamfer summary in ``convention``: each method entry's, its groups'
    and an adaptation's retraining entry; documents of other experiments (``CHAMFER_EXPERIMENTS``) as
    they are."""
    scoring.check_convention(convention)
    if convention == scoring.DEFAULT_CONVENTION or document.get("experiment") not in CHAMFER_EXPERIMENTS:
        return document
    converted = {**document, "methods": {name: summary_with_groups(entry, convention)
                                         for name, entry in document["methods"].items()}}
    retraining = document.get("adaptation", {}).get("retraining")
    if retraining is not None:
        converted["adaptation"] = {**document["adaptation"], "retraining": scoring.summary_in_convention(
            retraining, retraining.get("per_scene"), convention)}
    return converted


def fmt_number(value: float) -> str:
    """Four significant digits, as the paper prints them."""
    return f"{value:.4g}"


def fmt_paper(cell: tuple[str, str] | str | None, missing: str = "—",
              convention: str = scoring.DEFAULT_CONVENTION) -> str:
    """A paper cell in ``convention`` (``paper_number``): 'mean ± std', 'mean', ``missing`` where the paper
    has none, 'none in <convention>' where it cannot be converted."""
    if cell is None:
        return missing
    numbers = [paper_number(number, convention) for number in (cell if isinstance(cell, tuple) else (cell,))]
    if None in numbers:
        return f"none in {convention}"
    return " ± ".join(numbers)


def fmt_cd(entry: dict) -> str:
    """'mean ± std' of a summary's Chamfer; '—' with no successful scene; 'unavailable: <why>' where
    its convention was not recorded (``scoring.summary_in_convention``)."""
    if "unavailable" in entry:
        return f"unavailable: {entry['unavailable']}"
    mean, std = entry["cd_mean"], entry["cd_std"]
    return "—" if mean is None else f"{fmt_number(mean)} ± {fmt_number(std)}"


def fmt_ours(entry: dict | None) -> str:
    """Our cell from a metrics entry (or group): 'mean ± std', failures counted."""
    if entry is None:
        return NOT_RUN
    cell, failed = fmt_cd(entry), entry["num_failures"]
    return cell if failed == 0 else f"{cell} ({failed} failed)"


def _method_entry(document: dict | None, method: str) -> dict | None:
    return None if document is None else document["methods"].get(method)


def table_i(document: dict | None, convention: str = scoring.DEFAULT_CONVENTION) -> str:
    """Table I: shape reconstruction with known deformations, nominal and deformed apart; the paper's
    numbers in ``convention`` (``fmt_paper``), ours as ``document`` holds them."""
    header = ["Method", "Nominal (paper)", "Nominal (ours)", "Deformed (paper)", "Deformed (ours)"]
    rows = []
    for method in ROW_ORDER:
        entry = _method_entry(document, method)
        row = [paper_numbers.METHOD_NAMES[method]]
        for group in ("nominal", "deformed"):
            row += [fmt_paper(paper_numbers.table_i(method, group), convention=convention),
                    fmt_ours(None if entry is None else entry[group])]
        rows.append(row)
    return markdown_table(header, rows)


def table_ii(documents: dict[str, dict], convention: str = scoring.DEFAULT_CONVENTION) -> str:
    """Table II: force generalisation; ``documents`` maps split name → metrics document (the paper's
    numbers in ``convention``)."""
    header = ["Method"]
    for split in paper_numbers.TABLE_II_SPLITS:
        header += [f"{split.capitalize()} (paper)", f"{split.capitalize()} (ours)"]
    rows = []
    for method in ROW_ORDER:
        row = [paper_numbers.METHOD_NAMES[method]]
        for split in paper_numbers.TABLE_II_SPLITS:
            row += [fmt_paper(paper_numbers.table_ii(method, split), convention=convention),
                    fmt_ours(_method_entry(documents.get(split), method))]
        rows.append(row)
    return markdown_table(header, rows)


def table_iii(documents: dict[int, dict], convention: str = scoring.DEFAULT_CONVENTION) -> str:
    """Table III and *No deformed*: ``documents`` maps k (0 = No deformed) → metrics document (the
    paper's numbers in ``convention``)."""
    ks = (0,) + paper_numbers.TABLE_III_KS
    header = ["k"] + ["0 (No deformed)" if k == 0 else str(k) for k in ks]
    rows = []
    for method in ROW_ORDER:
        name = paper_numbers.METHOD_NAMES[method]
        paper_row = [f"{name}, paper"]
        for k in ks:
            missing = paper_numbers.NO_DEFORMED_VIRDO_NOTE if (method, k) == ("virdo", 0) else "—"
            paper_row.append(fmt_paper(paper_numbers.object_gen(method, k), missing, convention))
        ours_row = [f"{name}, ours"] + [fmt_ours(_method_entry(documents.get(k), method))
                                        for k in ks]
        rows += [paper_row, ours_row]
    return markdown_table(header, rows)


def fmt_params(count: float) -> str:
    """A parameter count in millions, '1.0M' (in thousands below 0.1M, '12.3k')."""
    return f"{count / 1e6:.1f}M" if count >= 1e5 else f"{count / 1e3:.1f}k"


def table_iv(entries: dict[str, dict]) -> str:
    """Table IV: ``entries`` maps method → {"params", "train_seconds", "render_seconds"}."""
    header = ["Method", "Parameters (paper)", "Parameters (ours)", "Training h (paper)",
              "Training h (ours)", "Rendering s (paper)", "Rendering s (ours)"]
    rows = []
    for method in ROW_ORDER:
        paper = paper_numbers.table_iv(method)
        entry = entries.get(method)
        ours = [NOT_RUN] * 3 if entry is None else [
            fmt_params(entry["params"]),
            f"{entry['train_seconds'] / 3600:.3f}",
            f"{entry['render_seconds']:.3g}" + (" (no mesh)" if entry.get("render_failure") else ""),
        ]
        rows.append([paper_numbers.METHOD_NAMES[method], paper["params"], ours[0],
                     paper["train_hours"], ours[1], paper["render_seconds"], ours[2]])
    return markdown_table(header, rows)


def fmt_mean_std(pair: dict | None) -> str:
    """'mean ± std' of a {mean, std} summary, '—' when empty."""
    if pair is None or pair["mean"] is None:
        return "—"
    return f"{pair['mean']:.3f} ± {pair['std']:.3f}"


def metric_cells(entry: dict | None) -> list[str]:
    """CD, F@tau for each tau, normal consistency of a method entry (or group)."""
    if entry is None:
        return [NOT_RUN] * (2 + len(FSCORE_TAUS))
    return ([fmt_cd(entry)] + [fmt_mean_std(entry["fscore"][tau_key(tau)]) for tau in FSCORE_TAUS]
            + [fmt_mean_std(entry["normal_consistency"])])


def metrics_table(columns: dict[str, tuple[dict | None, str | None]],
                  convention: str = scoring.DEFAULT_CONVENTION) -> str:
    """Chamfer, F-score and normal consistency, one row per (column, method).

    ``columns`` maps a label (a split, "known, nominal") to (metrics document,
    scene group or None for all test scenes); the Chamfer column is headed by
    ``convention``'s label (``CD_LABELS``), the documents already in it.
    """
    header = ["Split", "Method", CD_LABELS[convention], *[f"F@{tau:g}" for tau in FSCORE_TAUS], "Normal consistency"]
    rows = []
    for label, (document, group) in columns.items():
        for method in ROW_ORDER:
            entry = _method_entry(document, method)
            if entry is not None and group is not None:
                entry = entry[group]
            if document is not None and _method_entry(document, method) is not None:
                rows.append([label, paper_numbers.METHOD_NAMES[method], *metric_cells(entry)])
    return markdown_table(header, rows) if rows else f"{NOT_RUN}\n"


def run_metrics_table(document: dict, groups: tuple[str, ...] = ()) -> str:
    """The metrics table of one run: every test scene, or each scene group apart."""
    split = document["split"]
    columns = ({f"{split}, {group}": (document, group) for group in groups} if groups
               else {split: (document, None)})
    return ("\n## Chamfer, F-score and normal consistency\n\n"
            f"F-score at tau (normalised units) and normal consistency (|cos|, both ways), from the "
            f"same {document['eval']['num_points']} samples per reconstruction as the Chamfer "
            "distance; mean ± std over the successful scenes.\n\n" + metrics_table(columns))


def run_notes(document: dict) -> str:
    """The facts of one run under its table: budget, data, metric, wall times, failures."""
    lines = [
        "",
        f"- preset `{document['preset']}`, seed {document['seed']}, data `{document['data']}`",
        f"- split `{document['split']}` {document['options']}: "
        f"{document['num_train_scenes']} train / {document['num_test_scenes']} test scenes",
        f"- metric: {document['units']}, {document['eval']['num_points']} points sampled from "
        f"each mesh (seed {document['eval']['seed']}) against the scene's GT surface; "
        f"std {document['eval']['std']}",
        f"- wall time of the whole run: {document['wall_seconds']:.1f} s",
    ]
    for method, entry in document["methods"].items():
        wall = entry["wall_seconds"]
        lines.append(
            f"- {paper_numbers.METHOD_NAMES[method]}: {entry['params']:,} parameters, "
            f"{entry['epochs']} epochs, training {entry['train_seconds']:.1f} s in all; this run: "
            f"fit {wall['fit']:.1f} s, reconstruct {wall['reconstruct']:.1f} s, "
            f"evaluate {wall['evaluate']:.1f} s; {entry['num_failures']} failure(s)")
        if "merged_from" in entry:
            lines.append(f"  - merged from {entry['merged_from']}")
        for failure in entry["failures"]:
            lines.append(f"  - failed: object {failure['object_id']}, deformation "
                         f"{failure['deform_id']}: {failure['reason']}")
    return "\n".join(lines) + "\n"


def figure_links(document: dict, prefix: str = "") -> str:
    """Markdown images of a run's figures; ``prefix`` is the run directory seen from the page."""
    return "".join(f"\n![{path}]({prefix}{path})\n" for path in document.get("figures", []))
