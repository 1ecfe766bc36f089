"""Tests of ``experiments.diagnose``: the accuracy / completeness split against a brute-force numpy
reference, regions that recombine to the whole, and the files of one diagnosis of a smoke run.

The smoke run is the harness's own (``force_gen --split highest --preset smoke`` on the
simulator's tiny data, in a temporary folder with its own dataset cache), trained once for the
module; the diagnosis then reads the split and data from the harness's metrics.json.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from experiments import common, diagnose, force_gen
from ssd_jax import methods, scoring
from ssd_jax.data import load


def brute_force(samples: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sample -> GT, GT -> sample) nearest distances from the full distance matrix."""
    distances = np.sqrt(((samples[:, None, :] - gt[None, :, :]) ** 2).sum(axis=-1))
    return distances.min(axis=1), distances.min(axis=0)


@pytest.fixture(scope="module")
def smoke_diagnosis(tmp_path_factory):
    """A smoke SSD run of the harness and its diagnosis on test and training scenes."""
    root = tmp_path_factory.mktemp("diagnose")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        patch.setenv("SSD_JAX_CACHE", str(root / "cache"))
        harness = force_gen.main(["--split", "highest", "--preset", "smoke", "--quiet"])
        run_dir = root / "results" / "force_gen" / "highest" / "runs" / "ssd"
        document = diagnose.main(["--run", str(run_dir), "--scenes", "all", "--quiet"])
        dataset = load(next((root / "cache").glob("*.npz")))
    return root, run_dir, harness, document, dataset


def test_chamfer_split_matches_brute_force_on_a_sphere():
    rng = np.random.default_rng(3)
    gt = rng.normal(size=(700, 3))
    gt /= np.linalg.norm(gt, axis=1, keepdims=True)
    scene = _sphere_scene(gt)
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.1)
    samples, _ = scoring.sample_reconstruction(mesh, 300, 0)
    measured = diagnose.measure_scene(mesh, scene, diagnose.region_frame(gt), 300, 0)
    forward, backward = brute_force(np.asarray(samples, np.float64), np.asarray(scene.surface, np.float64))
    split = diagnose.group_summary([measured])["whole"]
    assert split["accuracy"] == pytest.approx(1e3 * np.mean(forward**2), rel=1e-9)
    assert split["completeness"] == pytest.approx(1e3 * np.mean(backward**2), rel=1e-9)
    assert split["gt_to_mesh"]["p99"] == pytest.approx(np.percentile(backward, 99), rel=1e-9)
    # the GT lies 0.1 inside the mesh: the exact distance to the triangles is about 0.1 (a bit less
    # between the icosphere's vertices), below the distance to the nearest sample
    assert 0.07**2 * 1e3 < split["completeness_surface"] <= split["completeness"]
    assert split["cd"] == pytest.approx(0.5 * (split["accuracy"] + split["completeness"]))
    _recombine(diagnose.group_summary([measured]))


def _sphere_scene(gt: np.ndarray):
    from ssd_jax.data import Scene

    return Scene(object_id=0, deform_id=None, points=gt, sdf=np.zeros(len(gt)), normals=gt, closest=gt,
                 surface=gt, contact=np.zeros((0, 3)), force=np.zeros(3), scale=1.0)


def test_regions_follow_the_nominal_length():
    nominal = np.column_stack([np.zeros(11), np.zeros(11), np.linspace(-0.5, 1.5, 11)])  # long axis z
    frame = diagnose.region_frame(nominal, (0.45, 0.65))
    assert frame.axis == 2 and (frame.low, frame.high) == (-0.5, 1.5)
    points = np.column_stack([np.zeros(6), np.zeros(6), [-0.9, 0.0, 0.39, 0.41, 0.8, 1.9]])
    t = frame.position(points)
    assert t == pytest.approx([-0.2, 0.25, 0.445, 0.455, 0.65, 1.2])
    assert frame.label(t).tolist() == [0, 0, 0, 1, 2, 2]  # beyond the ends: the end regions


def test_split_matches_the_metric_and_brute_force(smoke_diagnosis):
    _, run_dir, harness, document, dataset = smoke_diagnosis
    table = {(e["object_id"], e["deform_id"]): e["cd"] for e in harness["methods"]["ssd"]["per_scene"]}
    scenes = document["sets"]["test"]["scenes"]
    assert {(s["object_id"], s["deform_id"]) for s in scenes} == set(table)
    for entry in scenes:  # the same samples as the table's metric: the same CD
        assert entry["whole"]["cd"] == pytest.approx(table[(entry["object_id"], entry["deform_id"])], rel=1e-6)
    module = methods.get("ssd")
    num_points = document["eval"]["num_points"]
    test_scenes = [dataset.scene(e["object_id"], e["deform_id"]) for e in scenes]
    meshes, _ = common.reconstruct_scenes(module, module.load(run_dir), test_scenes, progress=False)
    for entry, scene, mesh in zip(scenes, test_scenes, meshes):
        samples, _ = scoring.sample_reconstruction(mesh, num_points, scoring.EVAL_SEED)
        forward, backward = brute_force(np.asarray(samples, np.float64), np.asarray(scene.surface, np.float64))
        whole = entry["whole"]
        assert whole["accuracy"] == pytest.approx(1e3 * np.mean(forward**2), rel=1e-6)
        assert whole["completeness"] == pytest.approx(1e3 * np.mean(backward**2), rel=1e-6)
        for q in diagnose.PERCENTILES:
            assert whole["gt_to_mesh"][f"p{q}"] == pytest.approx(np.percentile(backward, q), rel=1e-6)
        assert whole["recall"] == pytest.approx(np.mean(backward < scoring.FSCORE_TAUS[0]))
        assert whole["num_samples"] == num_points and whole["num_gt"] == len(scene.surface)


def _recombine(group: dict) -> None:
    whole, regions = group["whole"], group["regions"].values()
    assert sum(r["num_samples"] for r in regions) == whole["num_samples"]
    assert sum(r["num_gt"] for r in regions) == whole["num_gt"]
    for key, count in (("accuracy", "num_samples"), ("completeness", "num_gt"),
                       ("completeness_surface", "num_gt")):
        if whole[key] is None:  # no mesh triangles: the sampling floor
            continue
        pooled = sum(r[key] * r[count] for r in regions if r[count]) / whole[count]
        assert pooled == pytest.approx(whole[key], rel=1e-9), key
    if group["vertices"] is None:  # not a mesh: the sampling floor
        return
    vertices = group["vertices"].values()
    for share in ("vertex_share", "gt_area_share", "mesh_area_share"):
        assert sum(v[share] for v in vertices) == pytest.approx(1.0)


def test_regions_recombine_to_the_whole(smoke_diagnosis):
    _, _, _, document, _ = smoke_diagnosis
    for part in document["sets"].values():
        projection = part["template_projection"]
        for group in [part["summary"], *part["objects"].values(), *part["scenes"], projection["summary"],
                      *projection["objects"].values(), part["sampling_floor"]["summary"]]:
            _recombine(group)
        # pooled over equal point counts, the set's CD is the mean of its scenes' CDs
        cds = [s["whole"]["cd"] for s in part["scenes"]]
        assert part["summary"]["whole"]["cd"] == pytest.approx(np.mean(cds), rel=1e-9)


def test_files_name_no_machine_path(smoke_diagnosis):
    root, run_dir, _, document, dataset = smoke_diagnosis
    out = run_dir / diagnose.DEFAULT_OUT
    assert set(document["sets"]) == {"test", "train"}
    assert len(document["sets"]["train"]["scenes"]) + len(document["sets"]["test"]["scenes"]) == len(dataset)
    assert document["run"] == "results/force_gen/highest/runs/ssd" and document["data"].startswith("$SSD_JAX_CACHE/")
    assert sorted(document["figures"]) == ["density_test.png", "density_train.png", "landing_test.png",
                                           "landing_train.png"]
    for name in document["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name in (diagnose.JSON_FILE, diagnose.TABLE_FILE):
        text = (out / name).read_text()
        assert str(root) not in text and str(root.resolve()) not in text
    assert json.loads((out / diagnose.JSON_FILE).read_text()) == document
    assert "| tip |" in (out / diagnose.TABLE_FILE).read_text()


def test_a_run_without_a_record_needs_data_and_split(tmp_path):
    run_dir = tmp_path / "somewhere"
    run_dir.mkdir()
    with pytest.raises(ValueError, match="method"):
        diagnose.resolve_source(run_dir, None, None, None, None)
    ssd_dir = tmp_path / "ssd"
    ssd_dir.mkdir()
    with pytest.raises(ValueError, match="--data and --split"):
        diagnose.resolve_source(ssd_dir, None, None, None, None)
    source = diagnose.resolve_source(ssd_dir, tmp_path / "d.npz", "highest", {"num_withheld": 1}, 123)
    assert (source.method, source.split, source.options, source.num_points) == (
        "ssd", "highest", {"num_withheld": 1}, 123)
