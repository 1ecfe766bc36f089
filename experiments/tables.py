"""Markdown tables in the paper's layouts, the paper's numbers beside ours.

Each ``table_*`` function takes the ``metrics.json`` documents of the runs
that fill it (absent runs print "not run") and returns markdown. The same
functions write each run's ``table.md`` and the gathered ``results/REPORT.md``.
Rows follow the paper, VIRDO then SSD, after the ``nearest`` lookup (ours
only). ``metrics_table`` is the second table of every run: Chamfer beside
F-score and normal consistency.
"""

from __future__ import annotations

from experiments import paper_numbers
from ssd_jax.io import markdown_table
from ssd_jax.scoring import FSCORE_TAUS, tau_key

ROW_ORDER = ("nearest", "virdo", "ssd")
NOT_RUN = "not run"


def fmt_number(value: float) -> str:
    """Four significant digits, as the paper prints them."""
    return f"{value:.4g}"


def fmt_paper(cell: tuple[str, str] | str | None, missing: str = "—") -> str:
    """A paper cell as printed there: 'mean ± std', 'mean', or ``missing``."""
    if cell is None:
        return missing
    return f"{cell[0]} ± {cell[1]}" if isinstance(cell, tuple) else cell


def fmt_ours(entry: dict | None) -> str:
    """Our cell from a metrics entry (or group): 'mean ± std', failures counted."""
    if entry is None:
        return NOT_RUN
    mean, std, failed = entry["cd_mean"], entry["cd_std"], entry["num_failures"]
    cell = "—" if mean is None else f"{fmt_number(mean)} ± {fmt_number(std)}"
    return cell if failed == 0 else f"{cell} ({failed} failed)"


def _method_entry(document: dict | None, method: str) -> dict | None:
    return None if document is None else document["methods"].get(method)


def table_i(document: dict | None) -> str:
    """Table I: shape reconstruction with known deformations, nominal and deformed apart."""
    header = ["Method", "Nominal (paper)", "Nominal (ours)", "Deformed (paper)", "Deformed (ours)"]
    rows = []
    for method in ROW_ORDER:
        entry = _method_entry(document, method)
        row = [paper_numbers.METHOD_NAMES[method]]
        for group in ("nominal", "deformed"):
            row += [fmt_paper(paper_numbers.table_i(method, group)),
                    fmt_ours(None if entry is None else entry[group])]
        rows.append(row)
    return markdown_table(header, rows)


def table_ii(documents: dict[str, dict]) -> str:
    """Table II: force generalisation; ``documents`` maps split name → metrics document."""
    header = ["Method"]
    for split in paper_numbers.TABLE_II_SPLITS:
        header += [f"{split.capitalize()} (paper)", f"{split.capitalize()} (ours)"]
    rows = []
    for method in ROW_ORDER:
        row = [paper_numbers.METHOD_NAMES[method]]
        for split in paper_numbers.TABLE_II_SPLITS:
            row += [fmt_paper(paper_numbers.table_ii(method, split)),
                    fmt_ours(_method_entry(documents.get(split), method))]
        rows.append(row)
    return markdown_table(header, rows)


def table_iii(documents: dict[int, dict]) -> str:
    """Table III and *No deformed*: ``documents`` maps k (0 = No deformed) → metrics document."""
    ks = (0,) + paper_numbers.TABLE_III_KS
    header = ["k"] + ["0 (No deformed)" if k == 0 else str(k) for k in ks]
    rows = []
    for method in ROW_ORDER:
        name = paper_numbers.METHOD_NAMES[method]
        paper_row = [f"{name}, paper"]
        for k in ks:
            missing = paper_numbers.NO_DEFORMED_VIRDO_NOTE if (method, k) == ("virdo", 0) else "—"
            paper_row.append(fmt_paper(paper_numbers.object_gen(method, k), missing))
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
    cd = "—" if entry["cd_mean"] is None else f"{fmt_number(entry['cd_mean'])} ± {fmt_number(entry['cd_std'])}"
    return ([cd] + [fmt_mean_std(entry["fscore"][tau_key(tau)]) for tau in FSCORE_TAUS]
            + [fmt_mean_std(entry["normal_consistency"])])


def metrics_table(columns: dict[str, tuple[dict | None, str | None]]) -> str:
    """Chamfer x 1e3, F-score and normal consistency, one row per (column, method).

    ``columns`` maps a label (a split, "known, nominal") to (metrics document,
    scene group or None for all test scenes).
    """
    header = ["Split", "Method", "CD x 1e3", *[f"F@{tau:g}" for tau in FSCORE_TAUS], "Normal consistency"]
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
