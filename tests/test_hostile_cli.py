"""Hostile and careless input at the command line (issue 16): each case refused in one line, or warned
about, and nothing already written lost.

One SSD smoke run on hand-made spheres whose objects are 3 and 17 (so the
model holds 18 codes, 16 of them never trained), evaluated once; the tests
that damage a run work on a copy of it.
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from experiments import object_gen
from ssd_jax import __main__ as cli
from ssd_jax import methods, scoring
from ssd_jax.data.fingerprint import data_fingerprint
from ssd_jax.data import DataError, Dataset, load, partial, save
from tests.helpers import make_dataset

OBJECT_IDS = {0: 3, 1: 17}
REPO = Path(__file__).resolve().parents[1]


def renumbered(dataset: Dataset, object_ids: dict[int, int]) -> Dataset:
    """The dataset with object i renamed object_ids[i] (deformation ids unchanged)."""
    return Dataset(tuple(dataclasses.replace(s, object_id=object_ids[s.object_id]) for s in dataset))


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    folder: Path
    data: Path
    run: Path
    dataset: Dataset


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> TrainedRun:
    folder = tmp_path_factory.mktemp("hostile")
    dataset = renumbered(make_dataset(num_objects=2, num_deformations=3), OBJECT_IDS)
    data = folder / "spheres.npz"
    save(dataset, data)
    run = folder / "run"
    cli.main(["train", "--data", str(data), "--split", "known", "--out", str(run), "--preset", "smoke"])
    cli.main(["evaluate", "--run", str(run), "--points", "300"])
    return TrainedRun(folder, data, run, dataset)


@pytest.fixture
def run_copy(trained, tmp_path) -> Path:
    """A copy of the trained run that a test may damage."""
    return Path(shutil.copytree(trained.run, tmp_path / "run"))


@pytest.fixture
def previous_ply(trained, tmp_path) -> tuple[Path, bytes]:
    """A PLY rendered from the run before a hostile render aims at the same path: (path, its bytes)."""
    path = tmp_path / "shape.ply"
    cli.main(["render", "--run", str(trained.run), "--object", "3", "--force", "0,1,0", "--out", str(path)])
    return path, path.read_bytes()


def refusal(capsys, argv: list[str]) -> tuple[int | str, str]:
    """(exit code or message, stderr) of a command that must stop."""
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    return stop.value.code, capsys.readouterr().err


def force_range(dataset: Dataset, object_id: int) -> tuple[float, float]:
    """The reference: min and max |force| of the object's deformed scenes."""
    norms = [float(np.linalg.norm(s.force.astype(np.float64))) for s in dataset.deformed(object_id)]
    return min(norms), max(norms)


# Case 1: meshes that lie.

def test_meshes_that_lie_a_non_finite_render_is_refused_and_the_previous_ply_kept(trained, previous_ply, capsys):
    path, before = previous_ply
    code, err = refusal(capsys, ["render", "--run", str(trained.run), "--object", "3",
                                 "--force", "3e38,3e38,3e38", "--out", str(path)])
    assert code.startswith("error: no mesh for object 3: non-finite vertices") and "\n" not in code
    assert f"{path} left as it was" in code
    assert path.read_bytes() == before
    low, high = force_range(trained.dataset, 3)
    assert f"outside object 3's training range [{low:.4g}, {high:.4g}]" in err


def test_meshes_that_lie_a_contact_far_outside_the_frame_is_refused(trained, previous_ply, tmp_path, capsys):
    path, before = previous_ply
    far = tmp_path / "far.txt"
    np.savetxt(far, [[1e30, 1e30, 1e30]])
    code, _ = refusal(capsys, ["render", "--run", str(trained.run), "--object", "3", "--force", "0,1,0",
                               "--contact", str(far), "--out", str(path)])
    assert code == f"error: {far}: contact points reach |coordinate| 1e+30, outside the data's normalised " \
                   "frame [-1, 1]^3"
    assert path.read_bytes() == before


def test_meshes_that_lie_a_force_outside_the_training_range_is_warned_about(trained, tmp_path, capsys):
    out = tmp_path / "pushed.ply"
    cli.main(["render", "--run", str(trained.run), "--object", "17", "--force", "1e6,0,0", "--out", str(out)])
    err = capsys.readouterr().err
    low, high = force_range(trained.dataset, 17)
    assert f"warning: |force| = 1e+06 is outside object 17's training range [{low:.4g}, {high:.4g}]" in err
    forces_x = [float(s.force[0]) for s in trained.dataset.deformed(17)]
    assert f"x = 1e+06 not in [{min(forces_x):.4g}, {max(forces_x):.4g}]" in err
    assert np.all(np.isfinite(trimesh.load(out, force="mesh", process=False).vertices))


def test_meshes_that_lie_a_force_inside_the_training_range_gives_no_warning(trained, tmp_path, capsys):
    scene = trained.dataset.deformed(3)[0]
    force = ",".join(repr(float(v)) for v in scene.force)
    cli.main(["render", "--run", str(trained.run), "--object", "3", f"--force={force}",
              "--out", str(tmp_path / "a.ply")])
    assert "warning" not in capsys.readouterr().err


def test_meshes_that_lie_a_contact_past_the_training_contacts_is_warned_about():
    dataset = renumbered(make_dataset(num_objects=2, num_deformations=3), OBJECT_IDS)
    ranges = methods.training_range(dataset)
    contacts = np.concatenate([s.contact for s in dataset.deformed(17)]).astype(np.float64)
    force = dataset.deformed(17)[0].force
    inside = contacts[:2]
    assert methods.extrapolation_warnings(ranges, 17, inside, force) == []
    beyond = inside.copy()
    beyond[0, 2] = contacts[:, 2].max() + 0.2
    [warning] = methods.extrapolation_warnings(ranges, 17, beyond, force)
    assert warning.startswith("contact points reach 0.2 past the box of object 17's training contacts (x [")


def test_meshes_that_lie_are_failures_in_the_api_and_the_harness(trained):
    ssd = methods.get("ssd")
    model = ssd.load(trained.run)
    huge = np.full(3, 3e38, np.float32)
    rendered = ssd.render(model, 3, None, huge)
    assert isinstance(rendered, methods.ReconstructionFailure) and "non-finite vertices" in rendered.reason
    scene = trained.dataset.deformed(3)[0]  # a scene of such a force is refused by the data's checks
    nan_mesh = trimesh.creation.box()
    nan_mesh.vertices[0] = np.nan
    per_scene, failures = scoring.score_all([nan_mesh], [scene], num_points=100)
    assert per_scene == [] and "non-finite vertices" in failures[0]["reason"]


# Case 4: good results overwritten by bad ones; a replaced data file scored.

def test_good_results_overwritten_evaluate_points_zero_is_refused(trained, capsys):
    before = (trained.run / "metrics.json").read_bytes()
    code, err = refusal(capsys, ["evaluate", "--run", str(trained.run), "--points", "0"])
    assert code == 2 and "argument --points: must be an integer from 1 to 1,000,000, got 0" in err
    assert (trained.run / "metrics.json").read_bytes() == before


def test_good_results_overwritten_when_every_scene_fails_is_refused(trained, run_copy, monkeypatch, capsys):
    before = (run_copy / "metrics.json").read_bytes()
    ssd = methods.get("ssd")
    monkeypatch.setattr(ssd, "reconstruct", lambda model, scenes: [
        methods.ReconstructionFailure(s.object_id, s.deform_id, "no surface") for s in scenes])
    code, _ = refusal(capsys, ["evaluate", "--run", str(run_copy), "--points", "300"])
    assert code.startswith(f"error: every one of the {len(trained.dataset)} test scenes failed (object 3, "
                           "nominal: no surface;")
    assert code.endswith(f"{run_copy / 'metrics.json'} left as it was")
    assert (run_copy / "metrics.json").read_bytes() == before


def test_good_results_overwritten_a_non_finite_metric_is_a_failure_not_a_nan(trained, monkeypatch):
    monkeypatch.setattr(scoring, "normal_consistency", lambda *arrays: float("nan"))
    scene = trained.dataset.nominal(3)
    result = scoring.score(trimesh.creation.icosphere(), scene, num_points=100)
    assert isinstance(result, methods.ReconstructionFailure)
    assert result.reason == "non-finite normal consistency (nan)"


def test_good_results_overwritten_evaluate_refuses_a_replaced_data_file(trained, run_copy, capsys):
    data = run_copy.parent / "moved.npz"
    shutil.copy(trained.data, data)
    record = json.loads((run_copy / cli.CLI_FILE).read_text())
    (run_copy / cli.CLI_FILE).write_text(json.dumps({**record, "data": str(data)}))
    assert data_fingerprint(load(data)) == record["data_fingerprint"]  # a copy is the same data
    scenes = list(trained.dataset)
    scenes[1] = dataclasses.replace(scenes[1], force=scenes[1].force * 2)
    save(Dataset(tuple(scenes)), data)
    before = (run_copy / "metrics.json").read_bytes()
    code, _ = refusal(capsys, ["evaluate", "--run", str(run_copy), "--points", "300"])
    assert code.startswith(f"error: {data}: the data file changed since {run_copy} was trained")
    assert code.endswith(f"{run_copy / 'metrics.json'} left as it was")
    assert (run_copy / "metrics.json").read_bytes() == before


# Case 8: smaller cases.

@pytest.mark.parametrize("seed", ["-1", "99999999999999999999"])
def test_smaller_cases_seed_out_of_range_is_refused(trained, tmp_path, seed, capsys):
    out = tmp_path / "never"
    code, err = refusal(capsys, ["train", "--data", str(trained.data), "--out", str(out), "--preset", "smoke",
                                 "--seed", seed])
    assert code == 2 and f"argument --seed: must be an integer from 0 to 2,147,483,647, got {seed}" in err
    assert not out.exists()


def test_smaller_cases_objects_3_and_17_render_no_untrained_code(trained, capsys):
    out = trained.folder / "untrained.ply"
    code, _ = refusal(capsys, ["render", "--run", str(trained.run), "--object", "5", "--force", "0,1,0",
                               "--out", str(out)])
    assert code == f"error: --object 5: object 5 has no trained code; {trained.run} was trained on object(s) 3, 17"
    assert not out.exists()
    ssd = methods.get("ssd")
    rendered = ssd.render(ssd.load(trained.run), 5, None, np.array([0.0, 1.0, 0.0], np.float32))
    assert isinstance(rendered, methods.ReconstructionFailure) and "no trained code" in rendered.reason


def test_smaller_cases_object_gen_k0_without_a_nominal_scene_is_refused(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=3)
    data = tmp_path / "no_nominal.npz"
    save(dataset.select(lambda s: not (s.object_id == 1 and s.is_nominal)), data)
    out = tmp_path / "object_gen"
    with pytest.raises(SystemExit) as stop:
        object_gen.main(["--k", "0", "--target", "1", "--data", str(data), "--preset", "smoke", "--out", str(out),
                         "--quiet"])
    assert stop.value.code == (f"error: --k 0 --target 1: {data} has no nominal scene of object 1, so its training "
                               "set shows nothing of the object and its deformations would be answered by an "
                               "untrained code")
    assert not out.exists()
    with pytest.raises(SystemExit, match="object.s. 1 have no scene of their object in the training set"):
        cli.main(["train", "--data", str(data), "--split", "no_deformed", "--option", "target=1",
                  "--out", str(out), "--preset", "smoke"])
    assert not out.exists()


@pytest.mark.parametrize("record", ["config.json", cli.CLI_FILE])
def test_smaller_cases_invalid_json_in_a_run_record_names_the_file(trained, run_copy, record, tmp_path, capsys):
    data = trained.data
    path = run_copy / record
    path.write_text(path.read_text()[:-10])
    out = tmp_path / "shape.ply"
    code, _ = refusal(capsys, ["render", "--run", str(run_copy), "--object", "3", "--force", "0,1,0",
                               "--out", str(out)])
    assert code.startswith(f"error: {path}: not valid JSON (") and "\n" not in code
    assert not out.exists()
    if record == "config.json":  # train reads it too, to resume the run
        code, _ = refusal(capsys, ["train", "--data", str(data), "--out", str(run_copy), "--preset", "smoke"])
        assert code.startswith(f"error: {path}: not valid JSON (") and "\n" not in code


def test_smaller_cases_a_data_error_is_one_line_and_debug_shows_the_traceback(trained, tmp_path, capsys):
    argv = ["train", "--data", str(trained.data), "--split", "highest", "--out", str(tmp_path / "r"),
            "--preset", "smoke"]
    code, _ = refusal(capsys, argv)
    assert code == ("error: object 3 has 3 deformations, fewer than the 5 to withhold (option num_withheld) "
                    "(python -m ssd_jax --debug train ... shows the traceback)")
    with pytest.raises(DataError, match="fewer than the 5 to withhold"):
        cli.main(["--debug", *argv])


def test_smaller_cases_a_data_error_exits_1_without_a_traceback(trained, tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-m", "ssd_jax", "train", "--data", str(trained.data), "--split",
                           "highest", "--out", str(tmp_path / "r"), "--preset", "smoke"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "error: object 3 has 3 deformations, fewer than the 5 to withhold (option num_withheld) "
        "(python -m ssd_jax --debug train ... shows the traceback)"]
    assert not (tmp_path / "r").exists()


# State estimation at the command line: the whole shape from observed points, bad clouds refused.


def observed_ply(trained, path: Path) -> tuple[Path, np.ndarray]:
    """A camera's view of object 3's first deformed scene, as a PLY point cloud; (path, that scene's force)."""
    scene = trained.dataset.deformed(3)[0]
    trimesh.PointCloud(partial.observe(scene, "camera")).export(path)
    return path, scene.force


def test_estimate_writes_the_moved_anchor_from_observed_points(trained, tmp_path, capsys):
    points, force = observed_ply(trained, tmp_path / "seen.ply")
    out = tmp_path / "estimate.ply"
    cli.main(["estimate", "--run", str(trained.run), "--object", "3", "--force", *map(str, force),
              "--points", str(points), "--out", str(out)])
    cloud = trimesh.load(out, process=False)
    assert isinstance(cloud, trimesh.PointCloud) and len(cloud.vertices) == scoring.EVAL_SURFACE_POINTS
    assert np.all(np.isfinite(cloud.vertices))
    captured = capsys.readouterr()
    assert "surface points (a point cloud)" in captured.out and "warning" not in captured.err


def test_estimate_of_a_run_without_a_scene_memory_writes_a_watertight_mesh(trained, run_copy, tmp_path):
    (run_copy / "scene_memory.npz").unlink()
    points, force = observed_ply(trained, tmp_path / "seen.ply")
    out = tmp_path / "estimate.ply"
    cli.main(["estimate", "--run", str(run_copy), "--object", "3", "--force", *map(str, force),
              "--points", str(points), "--out", str(out)])
    mesh = trimesh.load(out, force="mesh", process=False)
    assert mesh.is_watertight and np.all(np.isfinite(mesh.vertices))


def test_estimate_refuses_a_damaged_scene_memory_and_keeps_the_previous_ply(trained, run_copy, previous_ply,
                                                                             tmp_path, capsys):
    path, before = previous_ply
    (run_copy / "scene_memory.npz").write_bytes(b"not an npz")
    points, force = observed_ply(trained, tmp_path / "seen.ply")
    code, _ = refusal(capsys, ["estimate", "--run", str(run_copy), "--object", "3", "--force", *map(str, force),
                               "--points", str(points), "--out", str(path)])
    assert "scene_memory.npz: not a readable scene" in str(code)
    assert path.read_bytes() == before


@pytest.mark.parametrize("cloud, message", [
    (np.zeros((0, 3)), "must be a non-empty (N, 3) cloud, got shape (0, 3)"),
    (np.array([[0.1, 0.2, np.nan], [0.0, 0.0, 0.0]]), "1 of 2 observed points have a NaN/inf coordinate"),
    (np.zeros((4, 2)), "must be a non-empty (N, 3) cloud, got shape (4, 2)"),
])
def test_estimate_refuses_a_bad_cloud_and_keeps_the_previous_ply(trained, previous_ply, tmp_path, capsys, cloud,
                                                                  message):
    path, before = previous_ply
    bad = tmp_path / "bad.npy"
    np.save(bad, cloud)
    code, _ = refusal(capsys, ["estimate", "--run", str(trained.run), "--object", "3", "--force", "0", "1", "0",
                               "--points", str(bad), "--out", str(path)])
    assert code == f"error: {bad}: observed points {message}" or code == f"error: {bad}: {message}"
    assert path.read_bytes() == before


def test_estimate_refuses_a_missing_cloud_and_an_unknown_object(trained, tmp_path, capsys):
    points, force = observed_ply(trained, tmp_path / "seen.ply")
    code, _ = refusal(capsys, ["estimate", "--run", str(trained.run), "--object", "3", "--force", "0", "1", "0",
                               "--points", str(tmp_path / "none.ply"), "--out", str(tmp_path / "e.ply")])
    assert code == f"error: --points {tmp_path / 'none.ply'}: no such file"
    code, _ = refusal(capsys, ["estimate", "--run", str(trained.run), "--object", "5", "--force", "0", "1", "0",
                               "--points", str(points), "--out", str(tmp_path / "e.ply")])
    assert code.startswith("error: --object 5: object 5 has no trained code")
    assert not (tmp_path / "e.ply").exists()


def test_estimate_warns_of_a_force_outside_the_training_range(trained, tmp_path, capsys):
    points, _ = observed_ply(trained, tmp_path / "seen.ply")
    cli.main(["estimate", "--run", str(trained.run), "--object", "3", "--force", "-1000000", "0", "0",
              "--points", str(points), "--out", str(tmp_path / "e.ply")])
    low, high = force_range(trained.dataset, 3)
    assert f"warning: |force| = 1e+06 is outside object 3's training range [{low:.4g}, {high:.4g}]" \
        in capsys.readouterr().err


def test_train_refuses_a_folder_of_another_methods_run(trained, run_copy, capsys):
    before = (run_copy / "cli.json").read_bytes()
    code, _ = refusal(capsys, ["train", "--method", "nearest", "--data", str(trained.data), "--split", "known",
                               "--out", str(run_copy), "--preset", "smoke"])
    assert code == f"error: --out {run_copy}: holds a ssd run ({run_copy / 'cli.json'}); choose another directory " \
                   "for nearest"
    assert (run_copy / "cli.json").read_bytes() == before


def test_estimate_refuses_observed_points_in_other_units_and_keeps_the_previous_ply(trained, previous_ply,
                                                                                    tmp_path, capsys):
    path, before = previous_ply
    scene = trained.dataset.deformed(3)[0]
    in_millimetres = tmp_path / "seen_mm.npy"
    np.save(in_millimetres, partial.observe(scene, "camera") * 1e6)  # the report: a cloud at 1e6 scale
    code, _ = refusal(capsys, ["estimate", "--run", str(trained.run), "--object", "3", "--force", "0", "1", "0",
                               "--points", str(in_millimetres), "--out", str(path)])
    assert code.startswith(f"error: {in_millimetres}: observed points reach ")
    assert "past the data's normalised frame [-1, 1]^3" in code and "not in metres or millimetres" in code
    assert path.read_bytes() == before


def test_estimate_warns_about_observed_points_a_little_outside_the_frame(trained, tmp_path, capsys):
    scene = trained.dataset.deformed(3)[0]
    points = partial.observe(scene, "camera")
    points[:2] = [[1.3, 0.0, 0.0], [0.0, -1.2, 0.0]]  # two strays 0.3 and 0.2 past the frame
    strays = tmp_path / "strays.npy"
    np.save(strays, points)
    cli.main(["estimate", "--run", str(trained.run), "--object", "3", "--force", *map(str, scene.force),
              "--points", str(strays), "--out", str(tmp_path / "e.ply")])
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning")]
    assert warnings == [f"warning: {strays}: 2 of {len(points)} observed points lie more than 0.1 outside the "
                        "data's normalised frame [-1, 1]^3 (up to 0.3 past it)"]
    assert (tmp_path / "e.ply").exists()
