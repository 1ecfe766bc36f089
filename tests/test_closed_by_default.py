"""Run folders closed by default (claiming, --out, one-line failures, nothing left behind) and one kind of run folder.

One SSD run is trained, by the experiments' harness (``force_gen --split
random --preset smoke``) on hand-made spheres (2 objects x 3 forces): the
commands of ``python -m ssd_jax`` must read it with no extra flag, and the
refusals are tried on it. Every refusal is checked against the SHA-256 of
every file of the test's folder, taken before the command.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from experiments import cli as experiments_cli
from experiments import force_gen
from ssd_jax import __main__ as cli
from ssd_jax import run_folder, training
from ssd_jax.data import partial, save, splits
from ssd_jax.sim import __main__ as sim_cli
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd.template import cylinder_template
from tests.helpers import make_dataset
from tests.helpers_files import digests
from tests.test_training import CONFIG, OPTIMIZER, batches, fresh_state, least_squares

REPO = Path(__file__).resolve().parents[1]
SPLIT_OPTIONS = {"num_withheld": 1, "seed": 0}  # force_gen's random split at the smoke preset


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    """(folder, data, dataset, the harness's SSD run): ``force_gen --split random`` at the smoke preset."""
    folder = tmp_path_factory.mktemp("closed")
    dataset = make_dataset(num_objects=2, num_deformations=3)
    data = save(dataset, folder / "tiny.npz")
    force_gen.main(["--split", "random", "--preset", "smoke", "--data", str(data), "--out", str(folder / "out"),
                    "--quiet"])
    return folder, data, dataset, folder / "out" / "runs" / "ssd"


def refusal(capsys, argv: list[str]) -> tuple[int | str, str]:
    """(exit code or message, stderr) of a command of ``python -m ssd_jax`` that must stop."""
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    return stop.value.code, capsys.readouterr().err


HINT = "(python -m ssd_jax --debug {} ... shows the traceback)"


# ---------------------------------------------------------------- one kind of run folder


def test_a_harness_run_is_read_by_render_estimate_and_evaluate_with_no_extra_flags(harness, tmp_path, capsys):
    folder, data, dataset, run = harness
    record = json.loads((run / run_folder.RECORD_FILE).read_text())
    assert (record["method"], record["split"], record["options"]) == ("ssd", "random", SPLIT_OPTIONS)
    assert record["data"] == str(data.resolve())

    rendered = tmp_path / "rendered.ply"
    cli.main(["render", "--run", str(run), "--object", "0", "--force", "-1.2e+00,0.5,0", "--out", str(rendered)])
    mesh = trimesh.load(rendered, force="mesh", process=False)
    template = cylinder_template(ssd_config.preset("smoke").template_vertices)
    assert mesh.is_watertight and len(mesh.faces) == len(template.faces)

    scene = dataset.deformed(0)[0]
    seen = tmp_path / "seen.ply"
    trimesh.PointCloud(partial.observe(scene, "camera")).export(seen)
    estimated = tmp_path / "estimated.ply"
    cli.main(["estimate", "--run", str(run), "--object", "0", "--force", "-1.2e+00", "0.5", "0",
              "--points", str(seen), "--out", str(estimated)])
    assert np.all(np.isfinite(trimesh.load(estimated, process=False).vertices))

    cli.main(["evaluate", "--run", str(run), "--points", "300"])
    metrics = json.loads((run / "metrics.json").read_text())
    scored = sorted([e["object_id"], e["deform_id"]] for e in metrics["per_scene"] + metrics["failures"])
    withheld = sorted([s.object_id, s.deform_id] for s in splits.make("random", dataset, **SPLIT_OPTIONS).test)
    assert scored == withheld and len(scored) == 2  # one force withheld per object
    assert "cli.json: missing" not in capsys.readouterr().err


def test_forces_in_exponent_notation_are_not_taken_for_options(harness, tmp_path):
    _, _, _, run = harness
    shapes = []
    for force in (["-1.2e+00,3,4"], ["-1.2e+00", "3", "4"], ["-1.2,3,4"]):
        out = tmp_path / f"shape{len(shapes)}.ply"
        cli.main(["render", "--run", str(run), "--object", "1", "--force", *force, "--out", str(out)])
        shapes.append(trimesh.load(out, force="mesh", process=False).vertices)
    np.testing.assert_array_equal(shapes[0], shapes[1])
    np.testing.assert_array_equal(shapes[0], shapes[2])


# ---------------------------------------------------------------- case 3: train claims only its own folders


@pytest.mark.parametrize("user_files", [
    {"config.json": '{"my": "settings"}\n', "log.jsonl": "mine\n"},  # the report's reproduction
    {"config.json": '{"my": "settings"}\n'},  # a config.json without checkpoints
])
def test_case3_train_refuses_a_folder_of_user_files_and_changes_nothing(harness, tmp_path, capsys, user_files):
    _, data, _, _ = harness
    folder = tmp_path / "d"
    folder.mkdir()
    for name, text in user_files.items():
        (folder / name).write_text(text)
    before = digests(tmp_path)
    code, _ = refusal(capsys, ["train", "--data", str(data), "--split", "known", "--out", str(folder),
                               "--preset", "smoke"])
    assert code == (f"error: {folder}: holds {', '.join(sorted(user_files))} but no ssd_jax_run.json, so it is "
                    "not a run folder of ssd_jax; training claims only a new or empty folder or one of its own "
                    f"runs: choose another folder {HINT.format('train')}")
    assert digests(tmp_path) == before


def test_case3_a_folder_is_claimable_when_new_empty_or_marked(tmp_path):
    run_folder.check_claimable(tmp_path / "new")
    run_folder.check_claimable(tmp_path)
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(run_folder.RunFolderError, match="holds notes.txt but no ssd_jax_run.json"):
        run_folder.check_claimable(tmp_path)
    (tmp_path / run_folder.MARKER_FILE).write_text(json.dumps(run_folder.MARKER))
    run_folder.check_claimable(tmp_path)


# ---------------------------------------------------------------- case 4: render and estimate --out


def test_case4_render_refuses_the_data_the_runs_files_and_a_users_file(harness, tmp_path, capsys):
    folder, data, _, run = harness
    users = tmp_path / "notes.txt"
    users.write_text("my notes\n")
    before = {**digests(folder), **{f"tmp/{k}": v for k, v in digests(tmp_path).items()}}
    render = ["render", "--run", str(run), "--object", "0", "--force", "0,1,0"]
    code, _ = refusal(capsys, [*render, "--out", str(data), "--overwrite"])
    assert code == f"error: --out {data}: is the run's data ({data.resolve()}); write the mesh elsewhere"
    config = run / training.CONFIG_FILE
    code, _ = refusal(capsys, [*render, "--out", str(config), "--overwrite"])
    assert code == (f"error: --out {config}: inside the run folder {run}, whose files are the run's; write the "
                    "mesh elsewhere")
    code, _ = refusal(capsys, [*render, "--out", str(users)])
    assert code == (f"error: --out {users}: exists and is not a PLY that ssd_jax wrote; pass --overwrite to "
                    "replace it, or choose another name")
    assert {**digests(folder), **{f"tmp/{k}": v for k, v in digests(tmp_path).items()}} == before

    cli.main([*render, "--out", str(users), "--overwrite"])  # asked for: replaced, then ours to replace again
    first = users.read_bytes()
    assert first.startswith(b"ply\n") and trimesh.load(users, file_type="ply", force="mesh").is_watertight
    cli.main(["render", "--run", str(run), "--object", "1", "--force", "0,1,0", "--out", str(users)])
    assert users.read_bytes() != first


def test_case4_estimate_refuses_its_own_points_as_out(harness, tmp_path, capsys):
    _, _, dataset, run = harness
    seen = tmp_path / "seen.ply"
    trimesh.PointCloud(partial.observe(dataset.deformed(1)[0], "camera")).export(seen)
    before = digests(tmp_path)
    code, _ = refusal(capsys, ["estimate", "--run", str(run), "--object", "1", "--force", "0", "1", "0",
                               "--points", str(seen), "--out", str(seen), "--overwrite"])
    assert code == f"error: --out {seen}: is --points ({seen}); write the mesh elsewhere"
    assert digests(tmp_path) == before


# ---------------------------------------------------------------- case 8: one line for every user error


def test_case8_a_negative_simulator_seed_is_one_usage_line(tmp_path, capsys):
    out = tmp_path / "never.npz"
    with pytest.raises(SystemExit) as stop:
        sim_cli.main(["--seed", "-1", "--out", str(out)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "Traceback" not in err
    assert err.splitlines()[-1] == ("python -m ssd_jax.sim: error: argument --seed: must be an integer from 0 to "
                                    "4,294,967,295, got -1")
    assert not out.exists()


DISK_FULL_SCRIPT = """
import resource
import sys
import jax.numpy as jnp
import numpy as np
import optax
from ssd_jax import training
from ssd_jax.console import one_line_output

def loss(params, batch, rng):
    return jnp.sum((params["w"] - 1.0) ** 2), {}

optimizer = optax.adam(0.05)
weights = jnp.asarray(np.random.default_rng(0).normal(size=40_000), jnp.float32)  # 160 kB that do not compress
state = training.create_state({"w": weights}, optimizer, seed=3)
limit = int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
with one_line_output(False, "(--debug shows the traceback)"):
    training.run_training(state, training.make_train_step(loss, optimizer), lambda step: None, 4, sys.argv[1],
                          {"size": 40_000}, checkpoint_every=2, progress=False)
"""


def test_case8_a_checkpoint_that_cannot_be_written_is_one_line(tmp_path):
    """A full disk, stood in for by a file-size limit (``RLIMIT_FSIZE``: every write past 64 kB fails, as on
    a full disk, without mounting a small file system), under the commands' one-line handler."""
    run = tmp_path / "run"
    done = subprocess.run([sys.executable, "-c", DISK_FULL_SCRIPT, str(run), "64000"], cwd=REPO, capture_output=True,
                          text=True, timeout=300,
                          env={**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONDONTWRITEBYTECODE": "1"})
    checkpoints = run / training.CHECKPOINT_DIR
    assert done.returncode == 1
    assert done.stderr.splitlines() == [
        f"error: checkpoint step 2 could not be written to {checkpoints} (File too large, errno 27); training "
        f"stopped, no checkpoint was written before it in {checkpoints} (--debug shows the traceback)"]
    assert training.checkpoint_steps(run) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


# ---------------------------------------------------------------- case 9: silently damaged or left behind


def test_case9_a_refused_training_creates_no_out_and_leaves_no_lock(harness, tmp_path, capsys):
    _, data, _, _ = harness
    empty = tmp_path / "empty"
    empty.mkdir()
    for out in (tmp_path / "new" / "run", empty):
        code, _ = refusal(capsys, ["train", "--data", str(data), "--split", "known", "--out", str(out),
                                   "--preset", "smoke", "--devices", "2"])
        assert code.startswith("error: --devices 2: this process has 1 local cpu device(s); choose from 1 to 1")
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == ["empty"]


def test_case9_a_refused_experiment_creates_no_out(harness, tmp_path):
    _, data, _, _ = harness
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as stop:
        experiments_cli.run(force_gen.main, ["--split", "random", "--preset", "smoke", "--data", str(data),
                                             "--out", str(out), "--quiet", "--devices", "2"])
    assert str(stop.value.code).startswith("error: --devices 2: this process has 1 local cpu device(s)")
    assert list(tmp_path.iterdir()) == []


def test_case9_a_warning_is_one_line_without_its_source_or_a_bound_method(harness, tmp_path, capsys):
    _, _, dataset, run = harness
    copy = Path(shutil.copytree(run, tmp_path / "run"))
    newest = max(training.checkpoint_steps(copy))
    for data_file in (copy / training.CHECKPOINT_DIR / str(newest)).rglob("d/*"):
        data_file.write_bytes(data_file.read_bytes()[:10])
    force = ",".join(repr(float(v)) for v in dataset.deformed(0)[0].force)  # inside the training range
    cli.main(["render", "--run", str(copy), "--object", "0", f"--force={force}", "--out", str(tmp_path / "a.ply")])
    lines = capsys.readouterr().err.splitlines()
    older = sorted(training.checkpoint_steps(copy))[-2]
    assert len(lines) == 1 and lines[0].startswith(f"warning: {copy / training.CHECKPOINT_DIR}: checkpoint "
                                                   f"step {newest}: ValueError: ")
    assert lines[0].endswith(f"; restored the newest intact checkpoint, step {older}")
    assert "bound method" not in lines[0]


def test_case9_a_nan_stop_before_any_checkpoint_says_there_is_none(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    with pytest.raises(training.NonFiniteLossError) as stop:
        training.run_training(fresh_state(), step_fn, lambda s: batches(s, poison_from=2), 20, tmp_path, CONFIG,
                              checkpoint_every=100, log_every=1, progress=False)
    assert str(stop.value) == (f"loss is nan at step 2; training stopped, no checkpoint was written before it in "
                               f"{tmp_path / training.CHECKPOINT_DIR}")
