"""Subprocess side of tests/test_data_parallel.py: training on several (forced) CPU devices.

Run by the tests with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
(the rest of the suite keeps one device), never imported by them:

    python -m tests.data_parallel_worker devices OUT DATA
        one process with 4 CPU devices: SSD on 1, 2 and 4 devices, a 4-device run killed and
        resumed on 1, the refusals of device counts, VIRDO on 1 and 4 devices, and the
        one-device reference of the 2-process job below; writes OUT/devices.json and .npz files
    python -m tests.data_parallel_worker process OUT DATA RUN PORT ID
        process ID of a 2-process job (``python -m ssd_jax train`` with the job's flags) training
        SSD's smoke preset into RUN; writes OUT/process<ID>.json: the scenes it packed

Parameters are written as ``.npz`` of the pytree's leaves in ``jax.tree_util`` order.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np

from ssd_jax import training, virdo
from ssd_jax.data import load
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import train as ssd_train
from ssd_jax.ssd.template import object_templates, stacked_rows

# Tiny data: 10 scenes, 2 of them nominal; 6 repeats make 20 entries per epoch: 5 steps of 4 scenes,
# 4 epochs, 20 steps.
PARITY = dataclasses.replace(ssd_config.preset("smoke"), nominal_repeats=6, log_every=1, checkpoint_every=10)
KILLED_AT = 12  # the 4-device run dies at this step, after its checkpoint at step 10
JOB_PROCESSES = 2


def save_params(params, path: Path) -> None:
    """The pytree's leaves as ``arr_0``, ``arr_1``, ... of an .npz."""
    np.savez(path, *[np.asarray(leaf) for leaf in jax.tree_util.tree_leaves(params)])


def logged_losses(run_dir: Path) -> list[float]:
    """The loss of every logged step of a run (``log_every=1``: every step)."""
    return [json.loads(line)["loss"] for line in (run_dir / training.LOG_FILE).read_text().splitlines()]


def refusal(call) -> str:
    """The message of the ``DeviceCountError`` ``call()`` raises (an empty string if it trains)."""
    try:
        call()
    except training.DeviceCountError as error:
        return str(error)
    return ""


def device_parity(dataset, out: Path) -> dict:
    """SSD on 1, 2 and 4 devices: each run's losses; the parameters of 1 and 4 devices saved."""
    losses = {}
    for devices in (1, 2, 4):
        run = ssd_train.train_ssd(dataset, out / f"ssd{devices}", PARITY, progress=False, devices=devices)
        losses[devices] = logged_losses(out / f"ssd{devices}")
        save_params(run.params, out / f"ssd{devices}.npz")
    return losses


def killed_and_resumed(dataset, out: Path) -> dict:
    """A 4-device run killed at step 12 and resumed on 1 device: the step its checkpoint holds and
    the first step the resumed session trains; its final parameters saved."""
    config = PARITY  # the parity runs' config: their compiled steps are reused
    run_dir = out / "resumed"
    sampler = ssd_train.slice_batches

    def dies_at_step_12(step, *args):
        if step == KILLED_AT:
            raise KeyboardInterrupt
        return sampler(step, *args)

    ssd_train.slice_batches = dies_at_step_12
    try:
        ssd_train.train_ssd(dataset, run_dir, config, progress=False, devices=4)
    except KeyboardInterrupt:
        pass
    finally:
        ssd_train.slice_batches = sampler
    checkpoint_step = ssd_train.load_run(run_dir).steps
    trained_steps = []
    one_device_sampler = ssd_train.batch_indices

    def recording(step, *args):
        trained_steps.append(step)
        return one_device_sampler(step, *args)

    ssd_train.batch_indices = recording
    try:
        resumed = ssd_train.train_ssd(dataset, run_dir, config, progress=False, devices=1)
    finally:
        ssd_train.batch_indices = one_device_sampler
    save_params(resumed.params, out / "resumed.npz")
    return {"checkpoint_step": checkpoint_step, "first_resumed_step": min(trained_steps),
            "resumed_steps": resumed.steps, "losses": logged_losses(run_dir)}


def refusals(dataset, out: Path) -> dict:
    """The messages of a batch, a device count and a VIRDO point count that do not fit 4 devices."""
    return {
        "batch": refusal(lambda: ssd_train.train_ssd(
            dataset, out / "refused", dataclasses.replace(PARITY, batch_size=6), progress=False, devices=4)),
        "devices": refusal(lambda: ssd_train.train_ssd(dataset, out / "refused", PARITY, progress=False, devices=5)),
        "virdo_points": refusal(lambda: virdo.fit(
            dataset, out / "refused_virdo", virdo.configs.preset("smoke", main={"points_per_step": 250}),
            progress=False, devices=4)),
    }


def virdo_parity(dataset, out: Path) -> dict:
    """VIRDO's smoke training on 1 and on 4 devices: the logged losses of each stage, for
    pretraining steps that draw 256 points (3 epochs over the 2 nominal scenes) and main-stage
    steps on every row of a scene, laid out surface-first (2 epochs)."""
    config = virdo.configs.preset(
        "smoke", pretrain={"epochs": 3, "log_every": 1, "sdf_hidden_layers": 0},
        main={"epochs": 2, "log_every": 1, "points_per_step": None})
    losses = {}
    for devices in (1, 4):
        run = out / f"virdo{devices}"
        virdo.fit(dataset, run, config, progress=False, devices=devices)
        losses[str(devices)] = {stage: logged_losses(run / stage) for stage in ("pretrain", "main")}
    return losses


def job_reference(dataset, out: Path) -> None:
    """The 2-process job's training on one device: the smoke preset, each step's batch the two
    processes' shares side by side (process 0's, then process 1's); parameters saved."""
    config = ssd_config.preset("smoke")
    pool = ssd_train.epoch_pool(dataset, config)
    pools = [pool[(pool >= r.start) & (pool < r.stop)]
             for r in ssd_train.process_scene_ranges(pool, len(dataset), JOB_PROCESSES)]
    _, num_steps = ssd_train.schedule(len(pool), config)
    data = ssd_train.scene_arrays(dataset, ssd_train.trivial_contacts(dataset, config), config)
    template = stacked_rows(object_templates(dataset, config), dataset.num_objects)
    step_fn = ssd_train.train_step(config, num_steps)
    state = ssd_train.fresh_state(config, dataset.num_objects, num_steps)
    for step in range(num_steps):
        index = np.concatenate(ssd_train.slice_batches(step, pools, config))
        state, _ = step_fn(state, {"scenes": data, "template": template, "index": index})
    save_params(state.params, out / "job_reference.npz")


def devices_task(out: Path, data_path: str) -> None:
    """Every one-process check; writes OUT/devices.json."""
    dataset = load(data_path)
    report = {"device_count": jax.device_count(), "ssd_losses": device_parity(dataset, out),
              "resume": killed_and_resumed(dataset, out), "refusals": refusals(dataset, out),
              "virdo_losses": virdo_parity(dataset, out)}
    job_reference(dataset, out)
    (out / "devices.json").write_text(json.dumps(report))


def process_task(out: Path, data_path: str, run_dir: str, port: str, process_id: str) -> None:
    """One process of the 2-process job, through the command line; records the scenes it packs."""
    from ssd_jax.__main__ import main

    packed = []
    scene_rows = ssd_train.scene_rows

    def recording(dataset, patches, config, rows=None, templates=None):
        arrays = scene_rows(dataset, patches, config, rows, templates)
        packed.append({"rows": list(rows), "object_ids": arrays["object_id"].tolist()})
        return arrays

    ssd_train.scene_rows = recording
    main(["train", "--data", data_path, "--preset", "smoke", "--out", run_dir,
          "--coordinator-address", f"localhost:{port}", "--num-processes", str(JOB_PROCESSES),
          "--process-id", process_id])
    (out / f"process{process_id}.json").write_text(json.dumps(
        {"packed": packed, "process_count": jax.process_count(), "local_devices": jax.local_device_count()}))


if __name__ == "__main__":
    task, out_dir, *rest = sys.argv[1:]
    {"devices": devices_task, "process": process_task}[task](Path(out_dir), *rest)
