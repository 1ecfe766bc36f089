"""Tests of the report's Chamfer conventions (``experiments.report --convention``) on the committed runs.

``pytorch3d`` must be exactly twice the paper's convention, ours and the paper's alike; ``l1`` and ``mm``
come from per-scene fields that older runs lack, so their cells must say "unavailable" (never a number;
checked on the committed runs with both fields dropped), and a run that records the fields must show
their means. The formulas themselves are checked against an all-pairs brute force in
tests/test_scoring.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import paper_numbers, report, tables
from ssd_jax import scoring

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "docs" / "results"
HIGHEST = Path("force_gen") / "highest" / "metrics.json"


def table_row(page: str, start: str) -> list[str]:
    """The cells of the first markdown table row that starts with ``start``."""
    line = next(line for line in page.splitlines() if line.startswith(start))
    return [cell.strip() for cell in line.strip("|").split("|")]


def cell(entry: dict) -> str:
    return f"{tables.fmt_number(entry['cd_mean'])} ± {tables.fmt_number(entry['cd_std'])}"


def verdicts(page: str) -> list[str]:
    """The verdicts ('at or below the paper', '2.31x the paper') of the page's comparison lines."""
    section = page.split("## Ours against the paper", 1)[1].split("## Every run", 1)[0]
    return [line.rsplit(": ", 1)[1] for line in section.splitlines() if line.startswith("- ")]


@pytest.fixture(scope="module")
def committed() -> list[tuple[Path, dict]]:
    return report.find_documents(COMMITTED)


def test_pytorch3d_is_exactly_twice_the_paper_in_every_committed_summary(committed):
    checked = 0
    for _, document in committed:
        if document.get("experiment") not in tables.CHAMFER_EXPERIMENTS:
            assert tables.document_in_convention(document, "pytorch3d") is document
            continue
        converted = tables.document_in_convention(document, "pytorch3d")
        for method, entry in document["methods"].items():
            summaries = [(entry, converted["methods"][method])]
            summaries += [(entry[g], converted["methods"][method][g]) for g in scoring.SCENE_GROUPS if g in entry]
            for paper, doubled in summaries:
                if paper["cd_mean"] is not None:
                    assert doubled["cd_mean"] == 2 * paper["cd_mean"] and doubled["cd_std"] == 2 * paper["cd_std"]
                    checked += 1
    assert checked > 40


def test_pytorch3d_report_shows_twice_the_paper_convention_on_both_sides(committed):
    data = report.HEADLINE_DATA
    paper_page = report.build_report(COMMITTED, data=data)
    page = report.build_report(COMMITTED, data=data, convention="pytorch3d")
    found = [(p, d) for p, d in committed if report.same_data(d.get("data"), data)]
    cells = report.headline_cells(found)
    assert len(cells) == 11  # Tables I (2 columns), II (4) and III (5)
    for _, _, _, document, group in cells:
        for entry in document["methods"].values():
            entry = entry if group is None else entry[group]
            doubled = {"cd_mean": 2 * entry["cd_mean"], "cd_std": 2 * entry["cd_std"]}
            assert cell(doubled) in page and cell(entry) in paper_page
    # The paper's own numbers, doubled digit for digit: Table II's SSD row (0.872 ± 0.34, ..., 1.993 ± 1.21).
    row = table_row(page, "| SSD | 1.744 ± 0.68")
    assert row[3] == "1.158 ± 0.80" and row[5] == "3.986 ± 2.42" and row[7] == "11.790 ± 6.00"
    highest = dict(committed)[HIGHEST]["methods"]["ssd"]
    assert row[6] == cell({"cd_mean": 2 * highest["cd_mean"], "cd_std": 2 * highest["cd_std"]})
    assert table_row(page, "| VIRDO | 1.5010 ± 1.1502")[3] == "1.5280 ± 1.1780"  # Table I: 0.7505, 0.7640
    assert "| CD (PyTorch3D) x 1e3 |" in page
    # Ours over the paper's: the same ratio in either convention.
    assert verdicts(page) == verdicts(paper_page) and len(verdicts(page)) >= 11


def without_fields(value, fields: tuple[str, ...]):
    """``value`` (a results document, or any part of one) with every key in ``fields`` dropped, at any depth."""
    if isinstance(value, dict):
        return {k: without_fields(v, fields) for k, v in value.items() if k not in fields}
    if isinstance(value, list):
        return [without_fields(v, fields) for v in value]
    return value


@pytest.fixture(scope="module")
def committed_without_new_fields(tmp_path_factory) -> Path:
    """The committed results as runs that predate ``cd_l1`` and ``scale`` wrote them: both fields dropped."""
    root = tmp_path_factory.mktemp("predating")
    for path in COMMITTED.rglob("*"):
        target = root / path.relative_to(COMMITTED)
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
        elif path.suffix in (".json", ".jsonl"):
            target.parent.mkdir(parents=True, exist_ok=True)
            lines = path.read_text().splitlines() if path.suffix == ".jsonl" else [path.read_text()]
            stripped = [json.dumps(without_fields(json.loads(line), ("cd_l1", "scale")))
                        for line in lines if line.strip()]
            target.write_text("\n".join(stripped) + "\n")
    return root


@pytest.mark.parametrize("convention, field", [("l1", "cd_l1"), ("mm", "scale")])
def test_runs_that_predate_l1_and_mm_say_so_in_their_cells(committed_without_new_fields, convention, field):
    results = committed_without_new_fields
    page = report.build_report(results, data=report.HEADLINE_DATA, convention=convention)
    unavailable = f"unavailable: no per-scene {field}"
    row = table_row(page, "| SSD | none in")  # Table I
    assert row[1] == row[3] == f"none in {convention}" and row[2] == row[4] == unavailable
    row = table_row(page.split("## Table II")[1], "| SSD |")
    assert row[1::2] == [f"none in {convention}"] * 4 and row[2::2] == [unavailable] * 4
    assert table_row(page, "| SSD, ours |")[1:] == [unavailable] * 5  # Table III
    assert f"The paper has no numbers in `{convention}`." in page
    assert f'"unavailable: no per-scene {field}"' in page  # the page says what the word means
    assert "none in" not in report.build_report(results, data=report.HEADLINE_DATA)


def with_new_fields(entry: dict, seed: int) -> dict:
    """A method entry whose per-scene scores carry cd_l1 and scale, as scoring now records them."""
    rng = np.random.default_rng(seed)
    per_scene = [{**e, "cd_l1": float(rng.uniform(5, 9)), "scale": float(rng.uniform(0.05, 0.2))}
                 for e in entry["per_scene"]]
    return {**entry, "per_scene": per_scene}


@pytest.mark.parametrize("convention", ["l1", "mm"])
def test_a_run_with_the_new_fields_reports_their_means(tmp_path, convention):
    source = json.loads((COMMITTED / HIGHEST).read_text())
    document = {**source, "methods": {m: with_new_fields(e, i) for i, (m, e) in enumerate(source["methods"].items())}}
    (tmp_path / HIGHEST).parent.mkdir(parents=True)
    (tmp_path / HIGHEST).write_text(json.dumps(document))
    path = report.main(["--results", str(tmp_path), "--convention", convention])
    assert path == tmp_path / f"REPORT_{convention}.md" and not (tmp_path / "REPORT.md").exists()
    page = path.read_text()
    for method, name in (("ssd", "SSD"), ("virdo", "VIRDO"), ("nearest", "Nearest scene")):
        per_scene = document["methods"][method]["per_scene"]
        values = ([e["cd_l1"] for e in per_scene] if convention == "l1"
                  else [e["cd"] * 1e3 * e["scale"] ** 2 for e in per_scene])
        expected = cell({"cd_mean": float(np.mean(values)), "cd_std": float(np.std(values))})
        failed = document["methods"][method]["num_failures"]
        assert table_row(page.split("## Table II")[1], f"| {name} |")[6] == (
            expected + (f" ({failed} failed)" if failed else ""))


def test_an_adaptation_retraining_entry_converts_from_its_own_scenes():
    adapted = json.loads((COMMITTED / "object_gen" / "k1_adapt" / "metrics.json").read_text())
    retrained = json.loads((COMMITTED / "object_gen" / "k1" / "metrics.json").read_text())["methods"]["ssd"]
    old = tables.document_in_convention(adapted, "l1")["adaptation"]["retraining"]
    assert old["unavailable"] == "no per-scene cd_l1"  # committed before the retraining entry kept its scenes
    per_scene = with_new_fields(retrained, 3)["per_scene"]
    facts = {**adapted["adaptation"], "retraining": {**adapted["adaptation"]["retraining"], "per_scene": per_scene}}
    new = tables.document_in_convention({**adapted, "adaptation": facts}, "l1")["adaptation"]["retraining"]
    assert new["cd_mean"] == pytest.approx(np.mean([e["cd_l1"] for e in per_scene]))
    doubled = tables.document_in_convention(adapted, "pytorch3d")["adaptation"]["retraining"]
    assert doubled["cd_mean"] == 2 * adapted["adaptation"]["retraining"]["cd_mean"]


def test_convention_is_refused_with_check_and_readme(capsys):
    for flag in ("--check", "--readme"):
        with pytest.raises(SystemExit) as stop:
            report.main([flag, "--convention", "l1"])
        assert stop.value.code == 2
        assert "--convention is for the report only" in capsys.readouterr().err



def test_the_conventions_page_maps_every_published_number():
    page = (ROOT / "docs" / "chamfer_conventions.md").read_text()
    cells = [(f"Table I, {group}", method, cell) for method, groups in paper_numbers.TABLE_I.items()
             for group, cell in groups.items()]
    cells += [(f"Table II, {split.capitalize()}", method, cell) for method, splits in paper_numbers.TABLE_II.items()
              for split, cell in splits.items()]
    cells += [(f"Table III, k = {k}", method, cell) for method, ks in paper_numbers.TABLE_III.items()
              for k, cell in ks.items()]
    cells += [("Section V-D text, *No deformed*", m, c) for m, c in paper_numbers.NO_DEFORMED.items() if c]
    assert len(cells) == 17
    for where, method, published in cells:
        printed = tables.fmt_paper(published)
        doubled = tables.fmt_paper(published, convention="pytorch3d")
        assert f"| {where} | {paper_numbers.METHOD_NAMES[method]} | {printed} | {doubled} | paper |" in page
