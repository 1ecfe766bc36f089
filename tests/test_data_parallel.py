"""Data-parallel and multi-process training (``ssd_jax.training``'s mesh, ``ssd_jax.distributed``).

The device checks run in subprocesses (tests/data_parallel_worker.py) with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (or 1 per process of
the 2-process job), so that the rest of the suite keeps one device:

* SSD on 1, 2 and 4 devices: the same loss at each of 20 steps, the same
  parameters; a 4-device run killed after its checkpoint at step 10 resumes
  on 1 device from that step and ends where the 1-device run ends;
* batches, device counts and VIRDO point counts that do not divide among the
  devices are refused with a message naming the option;
* VIRDO on 1 and 4 devices: the same losses of both stages;
* a job of 2 CPU processes (gloo collectives) started by ``python -m ssd_jax
  train`` with the job's flags: each process packs only its own half of the
  scenes, and the job ends with the parameters of one process trained on the
  same global batches (both processes' shares side by side).

The subprocesses compile with XLA's optimisations off and share a
compilation cache in a temporary folder: compiling is most of their time.
The samplers and the job's settings are checked here, in this process.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from ssd_jax import distributed
from ssd_jax.sim import default_dataset_path
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import train as ssd_train

ROOT = Path(__file__).resolve().parents[1]
WORKER = "tests.data_parallel_worker"
TIMEOUT = 300  # seconds any subprocess may take (a stuck process of the job is killed)
LOSS_RTOL = 1e-5  # reductions split over devices round differently; nothing else may differ
PARAM_RTOL, PARAM_ATOL = 1e-4, 1e-6
QUICK_COMPILATION = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def worker_environment(devices: int, cache: Path) -> dict:
    """The environment of a subprocess: ``devices`` forced CPU devices, XLA's quick compilation
    (its tiny steps gain nothing from optimised code), the shared compilation cache."""
    return {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT),
            "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices} {QUICK_COMPILATION}",
            "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


def free_port() -> int:
    """A TCP port nobody listens on now (for the job's coordinator)."""
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        return probe.getsockname()[1]


def finished(process: subprocess.Popen, what: str) -> None:
    """Waits for ``process``; fails the test with its output unless it exits 0."""
    try:
        output, _ = process.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        process.kill()
        output, _ = process.communicate()
    assert process.returncode == 0, f"{what} failed ({process.returncode}):\n{output[-4000:]}"


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    """Runs the one-process worker and the 2-process job side by side; returns the folder of their
    outputs."""
    out = tmp_path_factory.mktemp("data_parallel")
    cache = out / "compilation_cache"
    data = str(default_dataset_path("tiny"))
    command = [sys.executable, "-m", WORKER]
    options = {"cwd": ROOT, "stdout": subprocess.PIPE, "stderr": subprocess.STDOUT, "text": True}
    port = str(free_port())
    processes = {
        "the 4-device worker": subprocess.Popen(command + ["devices", str(out), data],
                                                env=worker_environment(4, cache), **options),
        **{f"process {i} of the 2-process job": subprocess.Popen(
            command + ["process", str(out), data, str(out / "job"), port, str(i)],
            env=worker_environment(1, cache), **options) for i in range(2)},
    }
    try:
        for what, process in processes.items():
            finished(process, what)
    finally:
        for process in processes.values():  # a process of the job whose peer died waits for it: end it
            if process.poll() is None:
                process.kill()
    return out


@pytest.fixture(scope="module")
def report(outputs) -> dict:
    return json.loads((outputs / "devices.json").read_text())


def leaves(path: Path) -> list[np.ndarray]:
    with np.load(path) as stored:
        return [stored[f"arr_{k}"] for k in range(len(stored.files))]


def assert_same_params(a: list[np.ndarray], b: list[np.ndarray]) -> None:
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=PARAM_RTOL, atol=PARAM_ATOL)


def test_one_two_and_four_devices_train_the_same_run(report, outputs):
    assert report["device_count"] == 4
    losses = {int(n): np.array(v) for n, v in report["ssd_losses"].items()}
    assert len(losses[1]) == 20 and np.all(np.isfinite(losses[1]))
    assert np.ptp(losses[1]) > 1e-3 * np.abs(losses[1]).max()  # a trajectory, not a constant
    for devices in (2, 4):
        np.testing.assert_allclose(losses[devices], losses[1], rtol=LOSS_RTOL)
    assert_same_params(leaves(outputs / "ssd4.npz"), leaves(outputs / "ssd1.npz"))


def test_a_checkpoint_of_four_devices_resumes_on_one(report, outputs):
    resume = report["resume"]
    assert resume["checkpoint_step"] == 10  # the kill at step 12 lost steps 11 and 12
    assert resume["first_resumed_step"] == 10 and resume["resumed_steps"] == 20
    np.testing.assert_allclose(resume["losses"], report["ssd_losses"]["1"], rtol=LOSS_RTOL)
    assert_same_params(leaves(outputs / "resumed.npz"), leaves(outputs / "ssd1.npz"))


def test_counts_that_do_not_divide_among_the_devices_are_refused(report):
    refused = report["refusals"]
    assert refused["batch"].startswith("SSD's batch_size 6 does not divide among the 4 devices")
    assert "choose a multiple of 4" in refused["batch"]
    assert refused["devices"] == "--devices 5: this process has 4 local cpu device(s); choose from 1 to 4"
    assert refused["virdo_points"].startswith("VIRDO's main.points_per_step 250 does not divide among the 4")


def test_virdo_splits_its_query_points_without_changing_the_run(report):
    """Drawn points (pretraining) and every row of a scene laid out surface-first (the main
    stage, whose surface and other rows are each split among the devices): the same losses on 1
    and 4 devices. A line per epoch, and one at each checkpoint (the smoke main stage: steps 8,
    10 and 16)."""
    one, four = (report["virdo_losses"][n] for n in ("1", "4"))
    assert {stage: len(losses) for stage, losses in one.items()} == {"pretrain": 3, "main": 3}
    for stage in one:
        assert np.all(np.isfinite(one[stage]))
        np.testing.assert_allclose(four[stage], one[stage], rtol=LOSS_RTOL)


def test_two_processes_each_pack_their_half_and_end_as_one_process(outputs):
    records = [json.loads((outputs / f"process{i}.json").read_text()) for i in range(2)]
    assert all(r["process_count"] == 2 and r["local_devices"] == 1 for r in records)
    packed = [[row for call in r["packed"] for row in call["rows"]] for r in records]
    assert packed == [list(range(0, 5)), list(range(5, 10))]  # the tiny data's 10 scenes, halved
    job = ssd_train.load_run(outputs / "job")  # restored here, on one device
    assert job.steps == 12  # smoke: 4 epochs of 3 steps
    assert_same_params([np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(job.params)],
                       leaves(outputs / "job_reference.npz"))
    assert (outputs / "job" / "cli.json").exists()  # written by process 0


def test_slice_batches_draw_each_share_from_its_own_range():
    config = ssd_config.preset("smoke", nominal_repeats=3, batch_size=4)
    pool = np.concatenate([[0, 0, 0], np.arange(1, 6), [6, 6, 6], np.arange(7, 12)]).astype(np.int32)
    ranges = ssd_train.process_scene_ranges(pool, 12, 2)
    assert ranges == [range(0, 6), range(6, 12)]  # 8 of the 16 entries each
    pools = [pool[(pool >= r.start) & (pool < r.stop)] for r in ranges]
    steps_per_epoch, _ = ssd_train.schedule(len(pool), config)
    seen = [[], []]
    for step in range(steps_per_epoch):
        shares = ssd_train.slice_batches(step, pools, config)
        assert [len(share) for share in shares] == [2, 2]
        for p, share in enumerate(shares):
            assert set(share) <= set(ranges[p])
            seen[p].extend(share)
    assert [sorted(s) for s in seen] == [sorted(p) for p in pools]  # an epoch: every entry once


def test_one_pool_is_the_one_device_sampler():
    config = ssd_config.preset("smoke", batch_size=4)
    pool = np.arange(10, dtype=np.int32)
    for step in range(8):
        epoch, position = divmod(step, 3)
        order = np.resize(np.random.default_rng([config.seed, epoch]).permutation(10), 12)
        expected = order[4 * position: 4 * position + 4]
        np.testing.assert_array_equal(ssd_train.batch_indices(step, pool, config), expected)


def test_device_rows_follow_the_mesh_order():
    shares = [np.array([3, 1, 4, 2]), np.array([7, 9, 8, 6])]  # processes 0 and 1, scenes 0-4 and 5-9
    rows = ssd_train.device_index_rows(shares, starts=[0, 5], owners=[0, 0, 1, 1])
    np.testing.assert_array_equal(rows, [[3, 1], [4, 2], [2, 4], [3, 1]])


def test_job_settings_come_from_flags_then_the_environment():
    environment = {"JAX_COORDINATOR_ADDRESS": "head:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    assert distributed.cluster_settings(environ={}) == distributed.ClusterSettings()
    assert not distributed.cluster_settings(environ={}).is_distributed
    assert distributed.cluster_settings(environ=environment) == distributed.ClusterSettings("head:1234", 4, 3)
    assert distributed.cluster_settings(process_id=0, environ=environment).process_id == 0
    assert distributed.cluster_settings(environ={"SSD_JAX_CLUSTER_AUTO": "1"}).is_distributed


@pytest.mark.parametrize("flags, message", [
    ({"num_processes": 2, "process_id": 0}, "missing --coordinator-address (or $JAX_COORDINATOR_ADDRESS)"),
    ({"coordinator_address": "head:1", "num_processes": 2, "process_id": 2}, "--process-id 2 with --num-processes 2"),
    ({"coordinator_address": "head", "num_processes": 2, "process_id": 0}, "expected HOST:PORT"),
    ({"coordinator_address": "head:1", "num_processes": "two", "process_id": 0}, "--num-processes (or $JAX_NUM"),
])
def test_incomplete_or_inconsistent_job_settings_are_refused(flags, message):
    with pytest.raises(distributed.ClusterSettingsError, match=re.escape(message)):
        distributed.cluster_settings(environ={}, **flags)
