"""Hostile and careless use of run directories (issue 16, cases 2, 3, 6 and the run-directory parts of 8).

Each case is refused with a message naming the directory, file or field, and
nothing is lost: checkpoints, configs and user files stay byte-identical,
old weights are not reused, a fallback restores (and names) the previous
checkpoint.

Two kinds of runs keep this fast:

* the shared loop on a least-squares problem (tests/test_training.py), whose
  uninterrupted run is the reference a resumed one must equal bitwise;
* an SSD run directory written by ``ssd_jax.training.run_training`` with
  SSD's own record, nominal patches and parameter tree, but a stand-in step
  that adds 1 to every parameter (so a checkpoint's step is readable from
  its parameters, and no network is compiled). A finished run is reused by
  ``ssd.fit`` without stepping, so SSD's own checks run on it as on a
  trained run.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import common, force_gen
from ssd_jax import nearest, ssd, training, virdo
from ssd_jax.data import save, splits
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import train as ssd_train
from ssd_jax.virdo import train as virdo_train
from tests.experiments.test_experiments import OracleSpheres, dense_sphere_dataset
from tests.helpers import make_dataset
from tests.test_training import CONFIG, OPTIMIZER, batches, fresh_state, least_squares

SMOKE = ssd_config.preset("smoke")
REPO = Path(__file__).resolve().parents[1]


def tree_bytes(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path -> bytes) but the lock, which each holder stamps."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != training.LOCK_FILE}


def add_one(state: training.TrainState, batch) -> tuple[training.TrainState, dict]:
    """A stand-in training step: every parameter + 1, the step counter + 1."""
    params = jax.tree_util.tree_map(lambda p: p + 1.0, state.params)
    return state.replace(params=params, step=state.step + 1), {"loss": 0.0}


def ssd_run_like(dataset, run_dir: Path, config=SMOKE, resume: bool = True) -> training.TrainState:
    """Writes an SSD run directory of ``config`` on ``dataset`` as ``train_ssd`` lays it out,
    stepped by ``add_one``; returns the final state."""
    pool = ssd_train.epoch_pool(dataset, config)
    steps_per_epoch, num_steps = ssd_train.schedule(len(pool), config)
    ssd_train.save_trivial_contacts(ssd_train.trivial_contacts(dataset, config), run_dir)
    result = training.run_training(
        ssd_train.fresh_state(config, dataset.num_objects, num_steps), add_one, lambda step: None,
        num_steps, run_dir, ssd_train.run_record(config, dataset), steps_per_epoch=steps_per_epoch,
        checkpoint_every=config.checkpoint_every, log_every=config.log_every, resume=resume, progress=False,
    )
    return result.state


def state_after(config, dataset, steps: int) -> training.TrainState:
    """The reference: the fresh SSD state with ``add_one`` applied ``steps`` times."""
    _, num_steps = ssd_train.schedule(len(ssd_train.epoch_pool(dataset, config)), config)
    state = ssd_train.fresh_state(config, dataset.num_objects, num_steps)
    for _ in range(steps):
        state, _ = add_one(state, None)
    return state


def assert_same_tree(a, b) -> None:
    """Two pytrees with bitwise-equal leaves."""
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for x, y in zip(leaves_a, leaves_b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def ssd_run(tmp_path_factory):
    """(dataset, run directory, final state) of a finished SSD smoke run: 3 objects (as
    tests/ssd's, whose shapes JAX has then compiled), 12 steps, checkpoints at 8 and 12 kept."""
    dataset = make_dataset(num_objects=3, num_deformations=2)
    run_dir = tmp_path_factory.mktemp("ssd") / "run"
    state = ssd_run_like(dataset, run_dir)
    assert training.checkpoint_steps(run_dir) == [12, 8]
    return dataset, run_dir, state


@pytest.fixture
def ssd_copy(ssd_run, tmp_path) -> Path:
    """A copy of the SSD run that a test may damage."""
    return Path(shutil.copytree(ssd_run[1], tmp_path / "run"))


def truncate_one_array_file(run_dir: Path, step: int) -> Path:
    """Cuts the array data file of checkpoint ``step`` to 10 bytes; returns it."""
    (data_file,) = (run_dir / training.CHECKPOINT_DIR / str(step) / "state" / "d").iterdir()
    data_file.write_bytes(data_file.read_bytes()[:10])
    return data_file


# ---------------------------------------------------------------- case 2


def test_case2_run_without_config_json_is_refused_not_silently_reused(ssd_run, ssd_copy):
    dataset, _, state = ssd_run
    reused = ssd.fit(dataset, ssd_copy, preset="smoke", progress=False)  # intact: reused, not stepped
    assert_same_tree(reused.params, state.params)
    (ssd_copy / training.CONFIG_FILE).unlink()
    before = tree_bytes(ssd_copy)
    other_split = splits.make("highest", dataset, num_withheld=1).train
    for train_set, seed in ((other_split, 0), (dataset, 1), (dataset, 0)):
        with pytest.raises(training.RunMismatchError,
                           match=r"has checkpoints but no config\.json.*--fresh.*another directory"):
            ssd.fit(train_set, ssd_copy, preset="smoke", seed=seed, progress=False)
    assert tree_bytes(ssd_copy) == before  # no config.json claiming the new settings, nothing rewritten
    assert not (ssd_copy / training.CONFIG_FILE).exists()


def test_case2_a_recorded_run_is_reused_only_for_the_same_config_and_data(ssd_run, ssd_copy):
    dataset, _, _ = ssd_run
    before = tree_bytes(ssd_copy)
    with pytest.raises(training.RunMismatchError, match=r"ssd\.seed: 0 -> 1"):
        ssd.fit(dataset, ssd_copy, preset="smoke", seed=1, progress=False)
    with pytest.raises(training.RunMismatchError, match=r"data: .* -> .*num_scenes: 9 -> 6"):
        ssd.fit(splits.make("highest", dataset, num_withheld=1).train, ssd_copy, preset="smoke", progress=False)
    assert tree_bytes(ssd_copy) == before  # the nominal patches of the recorded seed are kept too


def test_case2_fresh_discards_the_refused_run_and_trains_anew(ssd_run, ssd_copy):
    dataset, _, state = ssd_run
    (ssd_copy / training.CONFIG_FILE).unlink()
    reseeded = dataclasses.replace(SMOKE, seed=1)
    retrained = ssd_run_like(dataset, ssd_copy, reseeded, resume=False)
    assert int(retrained.step) == int(state.step)
    assert_same_tree(retrained.params, state_after(reseeded, dataset, int(state.step)).params)
    assert json.loads((ssd_copy / training.CONFIG_FILE).read_text())["ssd"]["seed"] == 1


# ---------------------------------------------------------------- case 3


@pytest.fixture
def oracle_harness(tmp_path, monkeypatch):
    """(argv builder, oracle): force_gen on sphere data with an analytic stand-in for SSD."""
    data = save(dense_sphere_dataset(), tmp_path / "spheres.npz")
    oracle = OracleSpheres("ssd")
    monkeypatch.setattr(common.methods, "get", lambda name: oracle)

    def argv(out: Path, split: str, *extra: str) -> list[str]:
        return ["--split", split, "--preset", "smoke", "--data", str(data), "--out", str(out), "--quiet", *extra]

    return argv, oracle


def test_case3_lost_user_files_the_harness_deletes_and_overwrites_only_its_own(oracle_harness, tmp_path, capsys):
    argv, oracle = oracle_harness
    out = tmp_path / "out"
    user_files = {out / "figures" / "my_plot.png": b"a figure of mine",
                  out / "meshes" / "ssd" / "my_mesh.ply": b"a mesh of mine",
                  out / "notes.txt": b"my notes"}
    for path, content in user_files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content)

    force_gen.main(argv(out, "highest"))
    assert all(path.read_bytes() == content for path, content in user_files.items())
    results = {name: (out / name).read_bytes() for name in ("metrics.json", "table.md")}
    with pytest.raises(common.OutputConflictError,
                       match=r"metrics\.json holds the results of another run \(split: \"highest\" -> "
                             r"\"direction\"; options: .*\); pass --fresh"):
        force_gen.main(argv(out, "direction"))
    assert oracle.fit_calls == 1  # refused before any training
    assert {name: (out / name).read_bytes() for name in results} == results

    replaced = force_gen.main(argv(out, "direction", "--fresh"))
    assert "replacing" in capsys.readouterr().out
    assert all(path.read_bytes() == content for path, content in user_files.items())
    written = {entry["mesh"] for entry in replaced["methods"]["ssd"]["per_scene"]}
    on_disk = {str(p.relative_to(out)) for p in (out / "meshes" / "ssd").iterdir()}
    assert on_disk == written | {"meshes/ssd/my_mesh.ply"}  # the stale highest meshes went, mine stayed
    figures = {str(p.relative_to(out)) for p in (out / "figures").iterdir()}
    assert figures == set(replaced["figures"]) | {"figures/my_plot.png"}
    assert not list(out.glob(".figures-*"))


def test_case3_a_user_file_where_the_harness_would_write_is_refused_and_kept(oracle_harness, tmp_path):
    argv, oracle = oracle_harness
    table = tmp_path / "tabled" / "table.md"
    table.parent.mkdir()
    table.write_text("my own table\n")
    with pytest.raises(common.OutputConflictError, match=r"table\.md: not written by the harness"):
        force_gen.main(argv(table.parent, "highest"))
    assert table.read_text() == "my own table\n" and oracle.fit_calls == 0
    assert not (table.parent / "metrics.json").exists()

    figure = tmp_path / "drawn" / "figures" / "cd_per_scene.png"
    figure.parent.mkdir(parents=True)
    figure.write_bytes(b"my own bars")
    with pytest.raises(common.OutputConflictError, match=r"figures/cd_per_scene\.png: not written by the harness"):
        force_gen.main(argv(figure.parents[1], "highest"))
    assert figure.read_bytes() == b"my own bars"
    assert sorted(p.name for p in figure.parent.iterdir()) == ["cd_per_scene.png"]
    assert not (figure.parents[1] / "metrics.json").exists()


# ---------------------------------------------------------------- case 6


def test_case6_corrupt_latest_checkpoint_falls_back_to_the_newest_intact_one_and_names_it(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    whole = training.run_training(fresh_state(), step_fn, batches, 10, tmp_path / "whole", CONFIG,
                                  checkpoint_every=5, log_every=1, progress=False)
    run = tmp_path / "run"
    five = training.run_training(fresh_state(), step_fn, batches, 5, run, CONFIG,
                                 checkpoint_every=5, log_every=1, progress=False)
    five_params = np.asarray(five.state.params["w"]).copy()
    training.run_training(fresh_state(), step_fn, batches, 10, run, CONFIG, checkpoint_every=5, log_every=1,
                          progress=False)
    data_file = truncate_one_array_file(run, 10)
    damaged = data_file.read_bytes()

    with pytest.warns(training.CheckpointFallbackWarning,
                      match=r"checkpoints: checkpoint step 10: .*restored the newest intact checkpoint, step 5"):
        restored, _ = training.restore_latest(run, fresh_state())
    assert int(restored.step) == 5
    np.testing.assert_array_equal(restored.params["w"], five_params)

    with pytest.warns(training.CheckpointFallbackWarning, match="step 5"):
        resumed = training.run_training(fresh_state(), step_fn, batches, 10, run, CONFIG, checkpoint_every=5,
                                        log_every=1, progress=False)
    np.testing.assert_array_equal(resumed.state.params["w"], whole.state.params["w"])  # bitwise, as uninterrupted
    np.testing.assert_array_equal(resumed.state.rng, whole.state.rng)
    (set_aside,) = (run / training.UNREADABLE_DIR).iterdir()  # kept, not deleted
    assert set_aside.name.startswith("10-")
    assert (set_aside / data_file.relative_to(run / training.CHECKPOINT_DIR / "10")).read_bytes() == damaged
    steps = [json.loads(line)["step"] for line in (run / training.LOG_FILE).read_text().splitlines()]
    assert steps == list(range(1, 11))

    for step in training.checkpoint_steps(run):
        truncate_one_array_file(run, step)
    with pytest.raises(training.CheckpointError, match=r"no checkpoint can be read \(step 10: .*; step 5: .*\)"):
        training.restore_latest(run, fresh_state())


def test_case6_ssd_load_falls_back_to_the_previous_checkpoint(ssd_run, ssd_copy):
    dataset = ssd_run[0]
    truncate_one_array_file(ssd_copy, 12)
    with pytest.warns(training.CheckpointFallbackWarning, match=r"step 12: .*intact checkpoint, step 8"):
        run = ssd_train.load_run(ssd_copy)
    assert run.steps == 8
    assert_same_tree(run.params, state_after(SMOKE, dataset, 8).params)


# ---------------------------------------------------------------- case 8


def test_case8_two_trainings_on_one_directory_the_second_is_refused_naming_the_lock(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    run = tmp_path / "run"
    first_is_training, second_has_tried = threading.Event(), threading.Event()
    outcome = {}

    def waiting_batches(step):
        if step == 3:
            first_is_training.set()
            second_has_tried.wait(timeout=60)
        return batches(step)

    def first():
        outcome["first"] = training.run_training(fresh_state(), step_fn, waiting_batches, 10, run, CONFIG,
                                                 checkpoint_every=5, log_every=1, progress=False)

    thread = threading.Thread(target=first)
    thread.start()
    try:
        assert first_is_training.wait(timeout=60)
        before = tree_bytes(run)
        with pytest.raises(training.RunLockedError,
                           match=rf"{run} is in use: another training holds its lock {run}/run\.lock \(pid "):
            training.run_training(fresh_state(), step_fn, batches, 10, run, {**CONFIG, "lr": 1.0}, resume=False,
                                  checkpoint_every=5, log_every=1, progress=False)
        assert tree_bytes(run) == before  # the second writer deleted and wrote nothing
    finally:
        second_has_tried.set()
        thread.join(timeout=60)
    assert outcome["first"].steps == 10
    steps = [json.loads(line)["step"] for line in (run / training.LOG_FILE).read_text().splitlines()]
    assert steps == list(range(1, 11))
    with training.run_dir_lock(run):  # released once the first is done
        pass


def test_case8_a_lock_held_by_another_process_is_refused_and_freed_when_it_dies(tmp_path):
    run = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys\nfrom ssd_jax.training import run_dir_lock\n"
         f"with run_dir_lock({str(run)!r}):\n    print('held', flush=True)\n    sys.stdin.read()"],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(training.RunLockedError, match=rf"lock {run}/run\.lock \(pid {holder.pid} on "):
            ssd.fit(make_dataset(1, 1), run, preset="smoke", progress=False)
        assert sorted(p.name for p in run.iterdir()) == ["run.lock"]  # SSD wrote nothing
    finally:
        holder.kill()
        holder.wait(timeout=60)
    with training.run_dir_lock(run):  # a killed holder leaves no stale lock
        pass


def test_case8_run_killed_before_its_first_checkpoint_keeps_no_stale_log_lines(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    whole = training.run_training(fresh_state(), step_fn, batches, 12, tmp_path / "whole", CONFIG,
                                  checkpoint_every=100, log_every=1, progress=False)

    def killed_at_7(step):
        if step == 7:
            raise KeyboardInterrupt
        return batches(step)

    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        training.run_training(fresh_state(), step_fn, killed_at_7, 12, run, CONFIG, checkpoint_every=100,
                              log_every=1, progress=False)
    assert len((run / training.LOG_FILE).read_text().splitlines()) == 7 and not training.checkpoint_steps(run)
    again = training.run_training(fresh_state(), step_fn, batches, 12, run, CONFIG, checkpoint_every=100,
                                  log_every=1, progress=False)
    steps = [json.loads(line)["step"] for line in (run / training.LOG_FILE).read_text().splitlines()]
    assert steps == list(range(1, 13))
    np.testing.assert_array_equal(again.state.params["w"], whole.state.params["w"])


def edit_config(run_dir: Path, **fields) -> None:
    """Changes fields of the SSD section of the run's config.json, as a user with an editor would."""
    path = run_dir / training.CONFIG_FILE
    record = json.loads(path.read_text())
    record["ssd"].update(fields)
    path.write_text(json.dumps(record))


def test_case8_edited_config_json_is_refused_naming_the_file_and_field(ssd_copy):
    before = tree_bytes(ssd_copy)
    edit_config(ssd_copy, template_vertices=800)
    with pytest.raises(training.RunMismatchError,
                       match=rf"{ssd_copy}/config\.json is not the config checkpoint step 12 was trained with "
                             r"\(checkpoint -> file: ssd\.template_vertices: 600 -> 800\)"):
        ssd.load(ssd_copy)
    edit_config(ssd_copy, template_vertices=600, od_width=32)
    with pytest.raises(training.RunMismatchError, match=r"config\.json is not .* ssd\.od_width: 16 -> 32\)"):
        ssd.load(ssd_copy)
    (ssd_copy / training.CONFIG_FILE).write_text('{"ssd": {"od_width": 16,')
    with pytest.raises(training.RunDirectoryError, match=rf"{ssd_copy}/config\.json: not valid JSON"):
        ssd.load(ssd_copy)
    del before[training.CONFIG_FILE]
    after = tree_bytes(ssd_copy)
    del after[training.CONFIG_FILE]
    assert after == before  # checkpoints and patches untouched


def test_case8_a_config_whose_shapes_differ_from_the_checkpoint_names_the_parameter(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    training.run_training(fresh_state(), step_fn, batches, 5, tmp_path, CONFIG, progress=False)
    wider = training.create_state({"w": np.zeros(6, np.float32)}, OPTIMIZER, seed=3)
    with pytest.raises(training.RunMismatchError,
                       match=rf"{tmp_path}/config\.json does not match checkpoint step 5 .*: params\['w'\] is "
                             r"\(4,\) in the checkpoint, \(6,\) from the config"):
        training.restore_latest(tmp_path, wider)


def test_case8_an_edited_virdo_run_file_is_refused_naming_the_field(tmp_path):
    config = virdo.configs.preset("smoke")
    record = virdo_train.pretrain_record(config, "0123456789abcdef", 2)
    (tmp_path / virdo_train.PRETRAIN_DIR).mkdir()
    (tmp_path / virdo_train.PRETRAIN_DIR / training.CONFIG_FILE).write_text(json.dumps(record))
    edited = virdo.configs.preset("smoke", pretrain={"sdf_hidden": 64})
    summary = {"config": virdo.configs.to_dict(edited), "num_objects": 2, "object_ids": [0, 1],
               "params": {"total": 1}, "pretrain_identity": record["identity"], "main_identity": None,
               "pretrain_epochs": 1, "main_epochs": 0, "pretrain_seconds": 1.0, "main_seconds": 0.0}
    (tmp_path / virdo_train.RUN_FILE).write_text(json.dumps(summary))
    with pytest.raises(training.RunMismatchError,
                       match=rf"{tmp_path}/virdo_run\.json: its config is not the one .*pretrain was trained with "
                             rf"\(stage record -> virdo_run\.json: sdf_hidden: {config.pretrain.sdf_hidden} -> 64\)"):
        virdo.load(tmp_path)


def test_case8_the_lookup_refuses_to_overwrite_another_methods_run(ssd_copy):
    before = tree_bytes(ssd_copy)
    with pytest.raises(training.RunMismatchError, match=rf"{ssd_copy} holds a trained run \(checkpoints\)"):
        nearest.fit(make_dataset(3, 2), ssd_copy, preset="smoke")
    assert tree_bytes(ssd_copy) == before


def test_case8_a_torn_last_log_line_of_a_killed_run_is_dropped_on_resume(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    run = tmp_path / "run"
    training.run_training(fresh_state(), step_fn, batches, 6, run, CONFIG, checkpoint_every=3, log_every=1,
                          progress=False)
    log = run / training.LOG_FILE
    log.write_text(log.read_text() + '{"step": 7, "loss": 0.1')  # the append a kill cut short
    training.run_training(fresh_state(), step_fn, batches, 9, run, CONFIG, checkpoint_every=3, log_every=1,
                          progress=False)
    steps = [json.loads(line)["step"] for line in log.read_text().splitlines()]
    assert steps == list(range(1, 10))
