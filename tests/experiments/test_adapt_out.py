"""``object_gen --adapt --out X`` writes X, and its base run is a run folder
the commands of ``python -m ssd_jax`` read.

The method is the analytic stand-in of tests/experiments/test_experiments.py and
the adaptation a stand-in that returns the base model, so that only the
folders are at stake; the adaptation itself is tested with SSD's and VIRDO's.
"""

from __future__ import annotations

import json

import pytest

from experiments import adaptation, common, object_gen
from ssd_jax import run_folder
from ssd_jax.data import save
from ssd_jax.ssd.adapt import AdaptConfig
from tests.experiments.test_experiments import OracleSpheres, dense_sphere_dataset


@pytest.fixture
def stand_in(tmp_path, monkeypatch):
    """The data file; the stand-in method and adaptation; the working folder (where the default
    ``results/`` goes) is the test's."""
    data = save(dense_sphere_dataset(), tmp_path / "spheres.npz")
    oracle = OracleSpheres("ssd")
    monkeypatch.setattr(common.methods, "get", lambda name: oracle)
    monkeypatch.setattr(adaptation, "adapt_run", lambda method, base, nominal, deformed, eval_points: (
        base, AdaptConfig(), {"held_out": None, "candidates": []}, 0.0, 0.5))
    monkeypatch.chdir(tmp_path)
    return data


def adapt(data, *extra: str) -> dict:
    (document,) = object_gen.main(["--k", "2", "--target", "1", "--adapt", "--preset", "smoke", "--data", str(data),
                                   "--quiet", *extra])
    return document


def test_adapt_writes_exactly_the_out_folder_and_its_base_beside_it(stand_in, tmp_path):
    out = tmp_path / "mine"
    document = adapt(stand_in, "--out", str(out))
    assert json.loads((out / common.METRICS_FILE).read_text()) == document
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adapt_base_target1", "mine", "spheres.npz"]
    base = tmp_path / "adapt_base_target1" / "runs" / "ssd"
    record = run_folder.read_record(base)
    assert (record["split"], record["options"]) == ("without_target", {"target": 1})
    assert record["training_range"].keys() == {"0", "2"}  # every object but the target
    assert document["methods"]["ssd"]["run_dir"] == "../adapt_base_target1/runs/ssd"


def test_adapt_without_out_writes_beside_the_retrained_runs_default_folder(stand_in, tmp_path):
    adapt(stand_in)
    folder = tmp_path / "results" / "object_gen"
    assert sorted(p.name for p in folder.iterdir()) == ["adapt_base_target1", "k2_target1_adapt"]
    assert (folder / "k2_target1_adapt" / common.METRICS_FILE).is_file()


def test_adapt_is_compared_with_the_retrained_run_named_by_retrained(stand_in, tmp_path):
    retrained = tmp_path / "retrained"
    (ordinary,) = object_gen.main(["--k", "2", "--target", "1", "--preset", "smoke", "--data", str(stand_in),
                                   "--out", str(retrained), "--quiet"])
    document = adapt(stand_in, "--out", str(tmp_path / "mine"), "--retrained", str(retrained))
    comparison = document["adaptation"]["retraining"]
    assert comparison["cd_mean"] == ordinary["methods"]["ssd"]["cd_mean"]
    assert comparison["per_scene"] == ordinary["methods"]["ssd"]["per_scene"]  # the report's conventions read them
    assert comparison["source"] == f"retrained/{common.METRICS_FILE}"
    assert adapt(stand_in, "--out", str(tmp_path / "alone"))["adaptation"]["retraining"] is None
