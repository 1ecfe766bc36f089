"""The VIRDO pretraining probe: its two surface numbers on analytic SDFs, its ramp, its CLI."""

import json

import numpy as np
import pytest

from experiments import report, virdo_probe
from ssd_jax.data import save
from tests.helpers import make_dataset, make_sphere_scene


def sphere_scene():
    """Object 0's nominal sphere (centre 0, radius 0.4) with exact sdf."""
    return make_sphere_scene(0, None, np.zeros(3), np.random.default_rng(0), 256, 1024)


def test_a_true_sdf_has_unit_slope_and_a_negative_interior():
    scene = sphere_scene()
    norms = np.linalg.norm(scene.points, axis=1, keepdims=True)
    stats = virdo_probe.surface_stats(norms[:, 0] - 0.4, scene.points / norms, scene)
    assert stats["surface_slope"] == pytest.approx(1.0, abs=1e-6)
    assert stats["inside_negative"] == 1.0


def test_a_flat_positive_field_has_no_slope_and_no_interior():
    scene = sphere_scene()
    flat = np.full(len(scene.points), 3e-4)
    stats = virdo_probe.surface_stats(flat, np.zeros_like(scene.points), scene)
    assert stats == {"surface_slope": 0.0, "inside_negative": 0.0}


def test_the_ramp_is_geometric_between_its_ends():
    assert virdo_probe.k_sdf_at(0, 100, 3e3, 6e6) == pytest.approx(3e3)
    assert virdo_probe.k_sdf_at(50, 100, 3e3, 6e6) == pytest.approx(np.sqrt(3e3 * 6e6))
    assert virdo_probe.k_sdf_at(100, 100, 3e3, 6e6) == pytest.approx(6e6)
    assert virdo_probe.k_sdf_at(50, 100, None, 6e6) == 6e6


def test_the_cli_records_every_object_and_scores_or_fails_each_mesh(tmp_path, capsys):
    data = save(make_dataset(num_objects=2, num_deformations=1), tmp_path / "spheres.npz")
    out = tmp_path / "probe"
    virdo_probe.main(["--data", str(data), "--preset", "smoke", "--k-sdf", "3e3", "--epochs", "2",
                      "--every", "1", "--out", str(out), "--quiet"])
    document = json.loads((out / "metrics.json").read_text())
    assert [r["epoch"] for r in document["records"]] == [1, 2]
    assert document["config"]["k_sdf"] == 3e3 and document["config"]["epochs"] == 2
    assert document["render"]["resolution"] == 24
    for record in document["records"]:
        assert set(record["objects"]) == {"0", "1"}
    assert set(document["meshes"]) == {"0", "1"}
    for score in document["meshes"].values():
        assert ("cd" in score) != ("failure" in score)
    assert "wrote" in capsys.readouterr().out
    assert document["experiment"] == "virdo_probe"


def test_the_report_lists_a_probe(tmp_path):
    data = save(make_dataset(num_objects=1, num_deformations=1), tmp_path / "spheres.npz")
    virdo_probe.main(["--data", str(data), "--preset", "smoke", "--k-sdf", "3e3", "--epochs", "1",
                      "--every", "1", "--out", str(tmp_path / "probe"), "--quiet"])
    # The report lists the probe, and a folder holding only a probe still makes a report.
    assert "| `probe` | 3000 | 1 | " in report.build_report(tmp_path)
