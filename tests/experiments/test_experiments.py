"""Tests of the experiments: every module end to end, the files written and the metrics schema.

Two kinds of runs:

* Harness runs replace the methods by an analytic oracle on sphere scenes
  (tests/helpers.py: a sphere's centre is 0.05 x force, its radius grows with
  the object id). The oracle renders each scene's sphere from its object id
  and force, grown by ``OFFSET``, so every point of its mesh lies OFFSET from
  the true surface: the Chamfer x 1e3 of each scene is at least OFFSET^2 x 1e3
  and only a sampling term above it, and a scene paired with the wrong mesh
  would be far off. It can also fail on chosen scenes.
* End-to-end runs train the real SSD with the ``smoke`` preset on the
  simulator's ``tiny`` data (its default for that preset), shared by the
  tests through a module-scoped fixture.
"""

from __future__ import annotations

import importlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from experiments import common, efficiency, force_gen, object_gen, paper_numbers, report
from experiments import shape_recon, tables
from ssd_jax.data import Dataset, save
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from tests.helpers import make_forces, make_sphere_scene

OFFSET = 0.1  # the oracle's spheres are this much larger than the truth
NUM_OBJECTS, NUM_DEFORMATIONS = 3, 4
METHOD_KEYS = {"cd_mean", "cd_std", "per_scene", "failures", "num_failures", "num_test_scenes",
               "params", "train_seconds", "epochs", "preset", "run_dir", "wall_seconds"}
TOP_KEYS = {"experiment", "split", "units", "methods", "options", "preset", "seed", "data",
            "eval", "num_train_scenes", "num_test_scenes", "figures", "started", "finished",
            "wall_seconds"}


def dense_sphere_dataset() -> Dataset:
    """3 sphere objects x (nominal + 4 forces), 2,000 GT surface points each."""
    rng = np.random.default_rng(0)
    scenes = []
    for obj in range(NUM_OBJECTS):
        scenes.append(make_sphere_scene(obj, None, np.zeros(3), rng, num_surface=1000))
        for j, force in enumerate(make_forces(NUM_DEFORMATIONS, rng)):
            scenes.append(make_sphere_scene(obj, obj * NUM_DEFORMATIONS + j, force, rng,
                                            num_surface=1000))
    return Dataset(tuple(scenes))


class OracleSpheres:
    """A stand-in method for harness tests: renders the known sphere law, grown by OFFSET."""

    def __init__(self, name: str, fail_deform_ids=()):
        self.name = name
        self.fail_deform_ids = set(fail_deform_ids)
        self.fit_calls = 0

    def fit(self, train, out_dir, preset="cpu", seed=0, fresh=False, progress=True):
        self.fit_calls += 1
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        return TrainedModel(self.name, params={}, config=None, num_params=1234,
                            train_seconds=12.5, epochs=7, out_dir=str(out_dir))

    def reconstruct(self, model, scenes):
        outputs = []
        for scene in scenes:
            if scene.deform_id in self.fail_deform_ids:
                outputs.append(ReconstructionFailure(scene.object_id, scene.deform_id,
                                                     "oracle: no surface found"))
                continue
            radius = 0.4 + 0.1 * scene.object_id + OFFSET
            mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
            mesh.apply_translation(0.05 * scene.force.astype(np.float64))
            outputs.append(mesh)
        return outputs


@pytest.fixture(scope="module")
def oracle_results(tmp_path_factory):
    """Every experiment once with oracle methods on sphere scenes, in one results/ folder.

    VIRDO's oracle fails on deformations 1 and 5; the force_gen highest run is
    repeated with --fresh to check that the run folder is reused.
    """
    root = tmp_path_factory.mktemp("oracle")
    dataset = dense_sphere_dataset()
    data = save(dataset, root / "spheres.npz")
    oracles = {"ssd": OracleSpheres("ssd"), "virdo": OracleSpheres("virdo", {1, 5}),
               "nearest": OracleSpheres("nearest")}
    argv = ["--preset", "smoke", "--data", str(data), "--quiet"]
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        patch.setattr(common.methods, "get", lambda name: oracles[name])
        documents = {
            "highest": force_gen.main(["--split", "highest"] + argv),
            "direction": force_gen.main(["--split", "direction", "--method", "all"] + argv),
            "known": shape_recon.main(argv),
            "no_deformed": object_gen.main(["--k", "0", "--target", "2"] + argv)[0],
            "k2": object_gen.main(["--k", "2", "--target", "2"] + argv)[0],
            "k3_all": object_gen.main(["--k", "3", "--target", "all"] + argv),
            "efficiency": efficiency.main(argv),
        }
        fit_calls = oracles["ssd"].fit_calls
        documents["highest_again"] = force_gen.main(["--split", "highest", "--fresh"] + argv)
        documents["refits"] = oracles["ssd"].fit_calls - fit_calls
        documents["report"] = report.main([]).read_text()
    return root, dataset, documents


def keys_of(entries) -> set:
    return {(e["object_id"], e["deform_id"]) for e in entries}


def check_schema(document: dict, out_dir: Path, num_test: int, methods: tuple[str, ...]) -> None:
    """The DESIGN.md keys and types, and the files of a run."""
    assert TOP_KEYS <= set(document)
    assert document["units"] == "chamfer x 1e3"
    assert document["num_test_scenes"] == num_test
    assert set(document["methods"]) == set(methods)
    assert isinstance(document["eval"]["num_points"], int)
    for method, entry in document["methods"].items():
        assert METHOD_KEYS <= set(entry)
        assert isinstance(entry["params"], int) and isinstance(entry["epochs"], int)
        assert isinstance(entry["train_seconds"], float)
        assert len(entry["per_scene"]) + len(entry["failures"]) == num_test
        assert entry["num_failures"] == len(entry["failures"])
        for scene in entry["per_scene"]:
            assert isinstance(scene["object_id"], int)
            assert scene["deform_id"] is None or isinstance(scene["deform_id"], int)
            assert isinstance(scene["cd"], float) and np.isfinite(scene["cd"])
            assert np.isfinite(scene["cd_l1"]) and scene["scale"] > 0  # what the l1 and mm conventions read
            assert (out_dir / scene["mesh"]).is_file()
        cds = [scene["cd"] for scene in entry["per_scene"]]
        if cds:
            assert entry["cd_mean"] == pytest.approx(np.mean(cds))
            assert entry["cd_std"] == pytest.approx(np.std(cds))
        assert len(list((out_dir / "meshes" / method).glob("*.ply"))) == len(cds)
    on_disk = json.loads((out_dir / "metrics.json").read_text())
    assert on_disk == document
    assert (out_dir / "table.md").is_file()
    assert (out_dir / "figures" / "cd_per_scene.png").is_file()
    assert all((out_dir / path).is_file() for path in document["figures"])


def test_force_gen_highest_with_oracle(oracle_results):
    root, dataset, documents = oracle_results
    document = documents["highest_again"]
    out = root / "results" / "force_gen" / "highest"
    # Brute force: the smoke preset withholds the one largest force of every object.
    expected = set()
    for obj in range(NUM_OBJECTS):
        deformed = [s for s in dataset.scenes if s.object_id == obj and s.deform_id is not None]
        expected.add(max(deformed, key=lambda s: np.linalg.norm(s.force)).key)
    check_schema(document, out, len(expected), ("ssd",))
    entry = document["methods"]["ssd"]
    assert keys_of(entry["per_scene"]) == expected
    assert document["num_train_scenes"] == len(dataset) - len(expected)
    for scene in entry["per_scene"]:
        assert OFFSET**2 * 1e3 * 0.97 <= scene["cd"] <= OFFSET**2 * 1e3 + 4.0
    assert document["options"] == {"num_withheld": 1}
    assert len(document["figures"]) == 1 + common.EXPERIMENT_PRESETS["smoke"].figure_scenes
    table = (out / "table.md").read_text()
    assert "1.993 ± 1.21" in table and "375.8 ± 82.10" in table
    assert f"{entry['cd_mean']:.4g} ± {entry['cd_std']:.4g}" in table


def test_rerun_keeps_the_run_folder(oracle_results):
    _, _, documents = oracle_results
    first, again = documents["highest"], documents["highest_again"]
    assert first["methods"]["ssd"]["run_dir"] == again["methods"]["ssd"]["run_dir"] == "runs/ssd"
    assert documents["refits"] == 1
    assert [e["cd"] for e in first["methods"]["ssd"]["per_scene"]] == pytest.approx(
        [e["cd"] for e in again["methods"]["ssd"]["per_scene"]])


def test_failures_are_listed_and_counted(oracle_results):
    root, dataset, documents = oracle_results
    document = documents["direction"]
    out = root / "results" / "force_gen" / "direction"
    test_keys = {s.key for s in dataset.deformed() if s.force[1] < 0}
    check_schema(document, out, len(test_keys), ("ssd", "virdo", "nearest"))
    failed_ids = {d for _, d in test_keys} & {1, 5}
    assert failed_ids, "the fixture must make some test scene fail"
    virdo = document["methods"]["virdo"]
    assert {f["deform_id"] for f in virdo["failures"]} == failed_ids
    assert all(f["reason"] == "oracle: no surface found" for f in virdo["failures"])
    assert keys_of(virdo["per_scene"]) | keys_of(virdo["failures"]) == test_keys
    assert document["methods"]["ssd"]["num_failures"] == 0
    assert f"({len(failed_ids)} failed)" in (out / "table.md").read_text()


def test_run_notes_name_where_a_merged_entry_came_from(oracle_results):
    _, _, documents = oracle_results
    document = documents["direction"]
    merged = {**document, "methods": {**document["methods"],
                                      "virdo": {**document["methods"]["virdo"], "merged_from": "run X"}}}
    lines = tables.run_notes(merged).splitlines()
    assert lines.count("  - merged from run X") == 1
    virdo_line = next(i for i, line in enumerate(lines) if line.startswith("- VIRDO"))
    assert lines[virdo_line + 1] == "  - merged from run X"  # under its method, before its failures
    assert "merged from" not in tables.run_notes(document)


def test_shape_recon_reports_nominal_and_deformed_apart(oracle_results):
    root, dataset, documents = oracle_results
    document = documents["known"]
    out = root / "results" / "shape_recon" / "known"
    check_schema(document, out, len(dataset), ("ssd",))
    entry = document["methods"]["ssd"]
    for group, is_nominal, count in (("nominal", True, NUM_OBJECTS),
                                     ("deformed", False, NUM_OBJECTS * NUM_DEFORMATIONS)):
        cds = [e["cd"] for e in entry["per_scene"] if (e["deform_id"] is None) == is_nominal]
        assert entry[group]["num_scenes"] == count == len(cds)
        assert entry[group]["cd_mean"] == pytest.approx(np.mean(cds))
        assert entry[group]["cd_std"] == pytest.approx(np.std(cds))
    assert "0.2035 ± 0.05293" in (out / "table.md").read_text()


def test_object_gen_splits_and_default_folders(oracle_results):
    root, dataset, documents = oracle_results
    results = root / "results" / "object_gen"
    no_deformed = documents["no_deformed"]
    check_schema(no_deformed, results / "no_deformed", NUM_DEFORMATIONS, ("ssd",))
    assert keys_of(no_deformed["methods"]["ssd"]["per_scene"]) == {
        s.key for s in dataset.deformed(2)}
    assert no_deformed["split"] == "no_deformed" and no_deformed["options"] == {"target": 2}
    assert "5.883" in (results / "no_deformed" / "table.md").read_text()
    k_two = documents["k2"]
    check_schema(k_two, results / "k2", NUM_DEFORMATIONS - 2, ("ssd",))
    tested = keys_of(k_two["methods"]["ssd"]["per_scene"])
    assert tested < {s.key for s in dataset.deformed(2)}
    assert k_two["num_train_scenes"] == len(dataset) - (NUM_DEFORMATIONS - 2)
    every = documents["k3_all"]
    assert [d["options"]["target"] for d in every] == list(range(NUM_OBJECTS))
    for obj, document in enumerate(every):
        check_schema(document, results / "k3_all" / f"target{obj}", NUM_DEFORMATIONS - 3,
                     ("ssd",))
        assert {o for o, _ in keys_of(document["methods"]["ssd"]["per_scene"])} == {obj}


def test_efficiency_reads_the_full_training_run(oracle_results):
    root, _, documents = oracle_results
    entry = documents["efficiency"]["methods"]["ssd"]
    assert entry["params"] == 1234 and entry["train_seconds"] == 12.5 and entry["epochs"] == 7
    assert entry["source_metrics"] == str(Path("results/shape_recon/known/metrics.json"))
    assert len(entry["render_seconds_all"]) == common.EXPERIMENT_PRESETS["smoke"].render_repeats
    assert entry["render_seconds"] == pytest.approx(np.median(entry["render_seconds_all"]))
    assert (root / "results" / "efficiency" / "table.md").is_file()


def test_efficiency_flags_a_reconstruction_that_gives_no_mesh():
    from types import SimpleNamespace

    from ssd_jax.methods import ReconstructionFailure

    scene = SimpleNamespace(object_id=2, deform_id=50)
    failing = SimpleNamespace(reconstruct=lambda model, scenes: [
        ReconstructionFailure(2, 50, "no surface")])
    seconds, failure = efficiency.time_reconstruction(failing, None, scene, repeats=3)
    assert len(seconds) == 3 and failure == "no surface"
    row = tables.table_iv({"virdo": {"params": 52_376_021, "train_seconds": 3600.0,
                                     "render_seconds": 0.5, "render_failure": "no surface"}})
    assert "0.5 (no mesh)" in row


def table_row(page: str, start: str) -> list[str]:
    """The cells of the first markdown table row that starts with ``start``."""
    line = next(line for line in page.splitlines() if line.startswith(start))
    return [cell.strip() for cell in line.strip("|").split("|")]


def test_report_puts_paper_and_ours_side_by_side(oracle_results):
    root, _, documents = oracle_results
    page = documents["report"]
    assert (root / "results" / "REPORT.md").read_text() == page
    ours = documents["highest_again"]["methods"]["ssd"]
    cells = table_row(page, "| SSD | 0.872")  # Table II
    assert cells[5] == "1.993 ± 1.21"
    assert cells[6] == f"{ours['cd_mean']:.4g} ± {ours['cd_std']:.4g}"
    assert cells[2] == "not run"  # Random: no run
    virdo = documents["direction"]["methods"]["virdo"]
    cells = table_row(page, "| VIRDO | 300.5")
    assert cells[8] == f"{virdo['cd_mean']:.4g} ± {virdo['cd_std']:.4g} ({virdo['num_failures']} failed)"
    nominal = documents["known"]["methods"]["ssd"]["nominal"]
    assert table_row(page, "| SSD | 0.2035")[2] == (
        f"{nominal['cd_mean']:.4g} ± {nominal['cd_std']:.4g}")
    k_two = documents["k2"]["methods"]["ssd"]
    cells = table_row(page, "| SSD, ours |")  # Table III, target 2
    assert cells[1] == f"{documents['no_deformed']['methods']['ssd']['cd_mean']:.4g} ± " \
        f"{documents['no_deformed']['methods']['ssd']['cd_std']:.4g}"
    assert cells[3] == f"{k_two['cd_mean']:.4g} ± {k_two['cd_std']:.4g}"
    assert cells[2] == cells[5] == "not run"
    assert "### Target object 0" in page and "### Target object 1" in page
    render = f"{documents['efficiency']['methods']['ssd']['render_seconds']:.3g}"
    assert table_row(page, "| SSD | 1.0M") == ["SSD", "1.0M", "1.2k", "0.450",
                                                      "0.003", "0.2", render]
    assert "| VIRDO | 52.6M | not run |" in page
    nearest = documents["direction"]["methods"]["nearest"]
    table_two = page.split("## Table II")[1]
    assert table_row(table_two, "| Nearest scene |")[8] == f"{nearest['cd_mean']:.4g} ± {nearest['cd_std']:.4g}"
    # The oracle's spheres are OFFSET = 0.1 from the truth, beyond both F-score thresholds,
    # and concentric with it, so their normals agree: F = 0 and normal consistency ~ 1.
    cells = table_row(page, "| highest | SSD |")
    assert cells[3] == cells[4] == "0.000 ± 0.000" and cells[5].startswith(("0.99", "1.000"))
    assert "force_gen/highest/figures/cd_per_scene.png" in page
    ratio = ours["cd_mean"] / 1.993  # the oracle's CD (>= 10) is above the paper's 1.993
    assert (f"- SSD, Table II highest: ours {ours['cd_mean']:.4g} vs paper 1.993: "
            f"{ratio:.2f}x the paper") in page


def test_report_of_one_preset_leaves_other_presets_out_of_the_tables(oracle_results):
    root, _, documents = oracle_results
    page = report.build_report(root / "results", preset="paper")  # every run here is 'smoke'
    assert table_row(page, "| SSD | 0.872")[6] == "not run"
    assert "preset `paper` only" in page
    ours = documents["highest_again"]["methods"]["ssd"]
    assert f"{ours['cd_mean']:.4g} ± {ours['cd_std']:.4g}" in page.split("## Every run")[1]


def test_report_of_one_dataset_leaves_other_datasets_out(oracle_results):
    root, _, _ = oracle_results
    assert table_row(report.build_report(root / "results", data="spheres.npz"), "| SSD | 0.872")[6] != "not run"
    page = report.build_report(root / "results", data="another_seed.npz")  # no run of it
    assert table_row(page, "| SSD | 0.872")[6] == "not run"
    assert "spheres.npz" not in page


PAPER_TEX = Path(__file__).resolve().parents[3] / "shared" / "paper" / "shape-space-deformer.tex"
PAPER_EXCERPT = Path(__file__).with_name("paper_tables.tex")  # its lines, verbatim


def plain_tex(tex: str) -> str:
    """LaTeX table text with bold, math and runs of whitespace removed, for substring checks."""
    plain = re.sub(r"\\mathbf\{([^}]*)\}", r"\1", tex)
    return re.sub(r"\s+", " ", plain.replace("$", ""))


def test_paper_numbers_match_the_paper_text():
    """paper_numbers against the paper's source where it lies beside the checkout, else against
    the committed excerpt; where the paper is there, every excerpt line must be in it."""
    excerpt = PAPER_EXCERPT.read_text()
    if PAPER_TEX.is_file():
        tex = PAPER_TEX.read_text()
        for line in excerpt.splitlines():
            if line.strip() and not line.startswith("%"):
                assert line in tex, f"excerpt line not in the paper: {line!r}"
    else:
        tex = excerpt
    plain = plain_tex(tex)
    cells = [paper_numbers.TABLE_I[m][g] for m in ("virdo", "ssd") for g in ("nominal", "deformed")]
    cells += [paper_numbers.TABLE_II[m][s] for m in ("virdo", "ssd")
              for s in paper_numbers.TABLE_II_SPLITS]
    for mean, std in cells:
        assert f"{mean} \\pm {std}" in plain
    table_three = " & ".join(paper_numbers.TABLE_III["ssd"][k] for k in paper_numbers.TABLE_III_KS)
    assert f"CD & {table_three}" in plain
    assert f"average CD from 24 applied forces of {paper_numbers.NO_DEFORMED['ssd']}" in plain
    for method, name in (("virdo", "VIRDO"), ("ssd", "Ours")):
        row = paper_numbers.TABLE_IV[method]
        assert f"{name} & {row['params']} & {row['train_hours']} & {row['render_seconds']}" in plain


# ---------------------------------------------------------------- end to end: real SSD, smoke


def ssd_available() -> bool:
    try:
        return callable(getattr(importlib.import_module("ssd_jax.ssd"), "fit", None))
    except ImportError:
        return False


@pytest.fixture(scope="module")
def smoke_results(tmp_path_factory):
    """Every experiment run once for SSD on the smoke preset, in one results/ folder."""
    if not ssd_available():
        pytest.skip("ssd_jax.ssd.fit is not available")
    root = tmp_path_factory.mktemp("smoke")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        patch.setenv("SSD_JAX_CACHE", str(root / "cache"))
        argv = ["--preset", "smoke", "--quiet"]
        documents = {
            "force_gen": force_gen.main(["--split", "highest"] + argv),
            "shape_recon": shape_recon.main(argv),
            "object_gen": object_gen.main(["--k", "1"] + argv)[0],
            "efficiency": efficiency.main(argv),
            "rerun": force_gen.main(["--split", "highest"] + argv),
        }
        documents["report"] = report.main([]).read_text()
    return root, documents


def smoke_dataset(root: Path) -> Dataset:
    from ssd_jax.data import load

    (path,) = (root / "cache").glob("*.npz")
    return load(path)


def test_smoke_force_gen(smoke_results):
    root, documents = smoke_results
    document = documents["rerun"]  # the last run written to results/force_gen/highest
    out = root / "results" / "force_gen" / "highest"
    dataset = smoke_dataset(root)
    check_schema(document, out, len(dataset.object_ids), ("ssd",))
    assert TOP_KEYS <= set(documents["force_gen"])
    assert document["data"] == "$SSD_JAX_CACHE/" + next((root / "cache").glob("*.npz")).name
    for written in (out / "metrics.json", out / "table.md"):  # no path of this machine in results
        assert str(root) not in written.read_text() and str(root.resolve()) not in written.read_text()
    entry = document["methods"]["ssd"]
    assert entry["epochs"] > 0 and entry["params"] > 0 and entry["train_seconds"] > 0
    assert all(scene["watertight"] for scene in entry["per_scene"])


def test_smoke_rerun_reuses_the_checkpoint(smoke_results):
    _, documents = smoke_results
    first, again = documents["force_gen"]["methods"]["ssd"], documents["rerun"]["methods"]["ssd"]
    assert again["epochs"] == first["epochs"]
    assert again["train_seconds"] == pytest.approx(first["train_seconds"])
    assert keys_of(again["per_scene"]) == keys_of(first["per_scene"])
    assert [e["cd"] for e in again["per_scene"]] == pytest.approx(
        [e["cd"] for e in first["per_scene"]], rel=1e-5)


def test_smoke_shape_recon(smoke_results):
    root, documents = smoke_results
    dataset = smoke_dataset(root)
    document = documents["shape_recon"]
    check_schema(document, root / "results" / "shape_recon" / "known", len(dataset), ("ssd",))
    entry = document["methods"]["ssd"]
    assert entry["nominal"]["num_scenes"] == len(dataset.object_ids)
    assert entry["deformed"]["num_scenes"] == len(dataset.deformed())


def test_smoke_object_gen(smoke_results):
    root, documents = smoke_results
    dataset = smoke_dataset(root)
    document = documents["object_gen"]
    target = common.EXPERIMENT_PRESETS["smoke"].target
    out = root / "results" / "object_gen" / f"k1_target{target}"
    check_schema(document, out, len(dataset.deformed(target)) - 1, ("ssd",))
    assert document["options"] == {"target": target, "k": 1, "seed": 0}


def test_smoke_efficiency(smoke_results):
    root, documents = smoke_results
    entry = documents["efficiency"]["methods"]["ssd"]
    known = documents["shape_recon"]["methods"]["ssd"]
    assert entry["params"] == known["params"] and entry["epochs"] == known["epochs"]
    assert entry["train_seconds"] == pytest.approx(known["train_seconds"])
    assert entry["render_seconds"] == pytest.approx(np.median(entry["render_seconds_all"]))
    assert (root / "results" / "efficiency" / "table.md").is_file()


def test_smoke_report(smoke_results):
    root, documents = smoke_results
    page = documents["report"]
    assert (root / "results" / "REPORT.md").read_text() == page
    for heading in ("## Table I", "## Table II", "## Table III", "## Table IV"):
        assert heading in page
    highest = documents["force_gen"]["methods"]["ssd"]
    assert f"1.993 ± 1.21 | {highest['cd_mean']:.4g} ± {highest['cd_std']:.4g}" in page


def test_point_cloud_reconstructions_are_exported_and_read_back_as_points(tmp_path):
    from ssd_jax.methods import SurfacePoints

    points = np.random.default_rng(0).uniform(-1, 1, (50, 3)).astype(np.float32)
    mesh = trimesh.creation.icosphere(subdivisions=1)
    entries = [{"object_id": 0, "deform_id": 3, "cd": 1.0}, {"object_id": 1, "deform_id": None, "cd": 2.0}]
    exported = common.export_meshes("nearest", entries, {(0, 3): SurfacePoints(points, points), (1, None): mesh},
                                    tmp_path)
    loaded = common.load_meshes(tmp_path, {"per_scene": exported})
    assert isinstance(loaded[(0, 3)], SurfacePoints)
    np.testing.assert_allclose(loaded[(0, 3)].points, points)
    assert len(loaded[(1, None)].faces) == len(mesh.faces)
    assert [e["watertight"] for e in exported] == [False, True]
