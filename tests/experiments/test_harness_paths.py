"""The harness deletes and overwrites only its own files inside its own folder.

The report: after ``force_gen --preset smoke --split random --out out``,
``"meshes/ssd/../../../victim.txt"`` appended to ``files`` in
``out/harness_files.json`` (or given as an extra ``per_scene`` entry's
``mesh`` in ``metrics.json``) made the rerun delete ``victim.txt`` beside
``out``, exit 0. Here each such list is refused in one line before anything
is trained or deleted, and every file of the test's folder keeps its bytes.
The method is the analytic stand-in of tests/experiments/test_experiments.py.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from experiments import cli, common, force_gen
from ssd_jax.data import save
from tests.experiments.test_experiments import OracleSpheres, dense_sphere_dataset
from tests.helpers_files import digests

ESCAPE = "meshes/ssd/../../../victim.txt"  # out/meshes/ssd -> out/meshes -> out -> the folder beside out


@pytest.fixture
def first_run(tmp_path, monkeypatch):
    """(argv of the run, its output folder, the stand-in method) after one run, with victim.txt beside it."""
    data = save(dense_sphere_dataset(), tmp_path / "spheres.npz")
    oracle = OracleSpheres("ssd")
    monkeypatch.setattr(common.methods, "get", lambda name: oracle)
    out = tmp_path / "out"
    argv = ["--split", "random", "--preset", "smoke", "--data", str(data), "--out", str(out), "--quiet"]
    force_gen.main(argv)
    (tmp_path / "victim.txt").write_text("not the harness's\n")
    return argv, out, oracle


def refused(argv: list[str]) -> str:
    """The one-line message of a harness run that must stop."""
    with pytest.raises(SystemExit) as stop:
        cli.run(force_gen.main, argv)
    return str(stop.value.code)


def files(folder: Path) -> dict[str, str]:
    """``digests`` of the folder but the output folder's lock, which every run (a refused one too) stamps with
    its pid and time."""
    return {name: digest for name, digest in digests(folder).items() if name != "out/run.lock"}


def not_inside(source: Path, name: str, out: Path) -> str:
    return (f"error: {source}: lists {name!r}, which is not a file inside {out} (a path with '..', an absolute "
            "path or a link out of it); the harness deletes and overwrites only its own files there: remove the "
            "entry or choose another --out (add --debug for the traceback)")


@pytest.mark.parametrize("entry", [ESCAPE, "absolute"])
def test_case2_a_manifest_entry_out_of_the_folder_is_refused_and_nothing_is_deleted(first_run, tmp_path, entry):
    argv, out, oracle = first_run
    name = str(tmp_path / "victim.txt") if entry == "absolute" else entry
    manifest = out / common.MANIFEST_FILE
    document = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**document, "files": document["files"] + [name]}))
    before, fits = files(tmp_path), oracle.fit_calls
    assert refused(argv) == not_inside(manifest, name, out)
    assert files(tmp_path) == before and oracle.fit_calls == fits


def test_case2_a_metrics_json_mesh_out_of_the_folder_is_refused_and_nothing_is_deleted(first_run, tmp_path):
    argv, out, oracle = first_run
    (out / common.MANIFEST_FILE).unlink()  # a folder of the harness from before its manifest
    metrics = out / common.METRICS_FILE
    document = json.loads(metrics.read_text())
    entry = document["methods"]["ssd"]
    entry["per_scene"].append({**entry["per_scene"][0], "mesh": ESCAPE})
    metrics.write_text(json.dumps(document))
    before, fits = files(tmp_path), oracle.fit_calls
    assert refused(argv) == not_inside(metrics, ESCAPE, out)
    assert files(tmp_path) == before and oracle.fit_calls == fits


def test_case2_meshes_reached_through_a_link_out_of_the_folder_are_neither_deleted_nor_written(first_run, tmp_path):
    argv, out, oracle = first_run
    elsewhere = Path(shutil.copytree(out / "meshes" / "ssd", tmp_path / "elsewhere"))
    shutil.rmtree(out / "meshes" / "ssd")
    (out / "meshes" / "ssd").symlink_to(elsewhere, target_is_directory=True)
    before, fits = files(tmp_path), oracle.fit_calls
    listed = sorted(name for name in json.loads((out / common.MANIFEST_FILE).read_text())["files"]
                    if name.startswith("meshes/ssd/"))
    assert refused(argv) == not_inside(out / common.MANIFEST_FILE, listed[0], out)
    assert files(tmp_path) == before and oracle.fit_calls == fits


def test_case2_the_rerun_of_an_intact_folder_still_replaces_its_own_files(first_run, tmp_path):
    argv, out, oracle = first_run
    victim = digests(tmp_path)["victim.txt"]
    force_gen.main(argv)
    assert digests(tmp_path)["victim.txt"] == victim and oracle.fit_calls == 2
    listed = set(json.loads((out / common.MANIFEST_FILE).read_text())["files"])
    assert all((out / name).resolve().is_relative_to(out.resolve()) for name in listed)
