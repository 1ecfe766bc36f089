"""Data-parallel scaling: train steps and scenes per second at 1, 2 and 4 devices and 6, 24 and 96 objects.

    python -m benchmarks.scaling [--devices 1,2,4] [--objects 6,24,96] [--methods ssd,virdo]
                                 [--data-preset paper] [--preset cpu] [--repeats 10]
                                 [--json PATH] [--table PATH] [--quick]

Each figure is the median of ``--repeats`` steps (after warm-up, each waited
on with ``block_until_ready``) of the step training runs: for SSD
(``ssd_jax.ssd.train.train_step`` with its ``step_batches``), a batch of
``batch_size`` scenes split among the devices; for VIRDO
(``ssd_jax.virdo.train.main_step``, its main stage), one scene per step as its
code, the scene's query points split among the devices. Steps per second,
scenes per second (SSD: batch_size per step; VIRDO: one), and the speed-up
over one device at the same object count.

Devices: the machine's own where it has several (GPUs); on a CPU, JAX's
forced host devices (``jax_num_cpu_devices``), which share the same cores,
so that their figures show the cost of the split rather than a gain. A count
above what the machine has is skipped and listed. The host devices are asked
for only where the user left the choice open (``host_device_request``): not
under ``JAX_PLATFORMS`` naming another platform first, nor over a CPU device
count of the user's own (``--xla_force_host_platform_device_count`` in
``XLA_FLAGS``, ``JAX_NUM_CPU_DEVICES``). With no platform named, JAX may still
pick a GPU; the request then shapes only the CPU backend, which the steps do
not use, and the JSON's ``forced_host_devices`` is false.

Objects: the simulator's objects replicated with new seeds: 24 objects of
the ``paper`` data are its 6 utensils simulated with seeds 0 to 3 (each
seed's dataset cached on first use), renumbered. ``--quick``: the ``tiny``
data (2 utensils a seed), the ``smoke`` presets, 1 and 2 devices, 2 and 4
objects, 2 repeats: it checks that the script works, in seconds of steps.

Writes the JSON (``--json``) and the markdown table (``--table``; it is
printed either way), with the same run's matmul reference (``machine``).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from benchmarks.common import machine_info, markdown_table, write_json
from ssd_jax import host_memory, sim, training
from ssd_jax.data import Dataset, load
from ssd_jax.io import write_text
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import train as ssd_train
from ssd_jax.ssd.template import object_templates
from ssd_jax.virdo import config as virdo_config
from ssd_jax.virdo import data as virdo_data
from ssd_jax.virdo import model as virdo_model
from ssd_jax.virdo import train as virdo_train

METHODS = ("ssd", "virdo")
QUICK = {"devices": (1, 2), "objects": (2, 4), "data_preset": "tiny", "preset": "smoke", "repeats": 2}
WARMUP = 2
TABLE_HEADER = ["method", "devices", "objects", "scenes", "scenes/step", "step ms", "steps/s", "scenes/s",
                "speed-up"]


def counts(text: str) -> tuple[int, ...]:
    """An argparse type: comma-separated positive integers, e.g. ``1,2,4``."""
    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def replicated_objects(data_preset: str, num_objects: int) -> Dataset:
    """The first ``num_objects`` objects of the simulator's datasets of seeds 0, 1, ... (each seed
    gives every utensil of the preset once), renumbered: seed s's object j is object s * U + j (U
    utensils a seed), its deformation ids shifted past those of the seeds before it."""
    scenes, names = [], []
    seed = 0
    while len(names) < num_objects:
        dataset = load(sim.default_dataset_path(data_preset, seed))
        per_seed = dataset.num_objects
        id_span = 1 + max((s.deform_id for s in dataset if s.deform_id is not None), default=0)
        for scene in dataset:
            object_id = seed * per_seed + scene.object_id
            if object_id < num_objects:
                deform_id = None if scene.deform_id is None else seed * id_span + scene.deform_id
                scenes.append(scene.replace(object_id=object_id, deform_id=deform_id))
        labels = dataset.object_names or tuple(f"object{j}" for j in range(per_seed))
        names += [f"{label}/seed{seed}" for label in labels][: num_objects - len(names)]
        seed += 1
    return Dataset(tuple(scenes), tuple(names))


def median_step_ms(step_fn, state, batch_of_step, repeats: int) -> float:
    """Median wall time (ms) of ``state, _ = step_fn(state, batch_of_step(k))`` after ``WARMUP``
    steps; the batch is built inside the timed span, as training builds it."""
    samples = []
    for k in range(WARMUP + repeats):
        start = time.perf_counter()
        state, stats = step_fn(state, batch_of_step(k))
        jax.block_until_ready((state, stats))
        if k >= WARMUP:
            samples.append((time.perf_counter() - start) * 1e3)
    return float(np.median(samples))


def ssd_step_ms(dataset: Dataset, preset: str, mesh, repeats: int) -> tuple[float, int]:
    """(median step ms, scenes per step) of SSD's train step on ``mesh`` (None: one device)."""
    config = ssd_config.preset(preset)
    training.check_divides(config.batch_size, mesh, f"SSD's batch_size {config.batch_size}")
    pool = ssd_train.epoch_pool(dataset, config)
    _, num_steps = ssd_train.schedule(len(pool), config)
    state = training.put_replicated(ssd_train.fresh_state(config, dataset.num_objects, num_steps), mesh)
    batches = ssd_train.step_batches(dataset, ssd_train.trivial_contacts(dataset, config),
                                     object_templates(dataset, config), config, pool, mesh)
    return median_step_ms(ssd_train.train_step(config, num_steps, mesh), state, batches, repeats), config.batch_size


def virdo_step_ms(dataset: Dataset, preset: str, mesh, repeats: int) -> tuple[float, int]:
    """(median step ms, 1) of VIRDO's main-stage step on ``mesh`` (None: one device), from fresh
    parameters (the step's cost does not depend on what pretraining learnt)."""
    config = virdo_config.preset(preset)
    virdo_train.check_point_split(config, mesh)
    params = virdo_model.fresh_params(config, dataset.num_objects)
    nominal = [s for s in dataset if s.is_nominal]
    deformed = [s for s in dataset if not s.is_nominal]
    row_of_object = {s.object_id: k for k, s in enumerate(nominal)}
    points_per_step = config.main.points_per_step
    packed = virdo_train.step_rows(virdo_data.pack(deformed, [row_of_object[s.object_id] for s in deformed]),
                                   mesh, points_per_step)
    step_fn, optimizer = virdo_train.main_step(config, mesh)
    trainable = {part: params[part] for part in virdo_train.MAIN_PARTS}
    state = training.put_replicated(training.create_state(trainable, optimizer, config.seed + 1), mesh)
    fixed = training.put_replicated({"data": packed,
                                     "nominal": virdo_train.step_rows(virdo_data.pack(nominal), None, points_per_step),
                                     "frozen": {part: params[part] for part in virdo_train.PRETRAIN_PARTS}}, mesh)

    def batch_of_step(step: int) -> dict:
        return {**fixed, "index": virdo_train.scene_index(step, packed.num_scenes, mesh)}

    return median_step_ms(step_fn, state, batch_of_step, repeats), 1


STEP_MS = {"ssd": ssd_step_ms, "virdo": virdo_step_ms}


def measure(method: str, dataset: Dataset, preset: str, devices: int, repeats: int) -> dict:
    """One row of the results: the method's step on ``devices`` local devices."""
    step_ms, scenes_per_step = STEP_MS[method](dataset, preset, training.data_parallel_mesh(devices), repeats)
    return {"method": method, "devices": devices, "objects": dataset.num_objects, "scenes": len(dataset),
            "scenes_per_step": scenes_per_step, "step_ms": step_ms, "steps_per_second": 1e3 / step_ms,
            "scenes_per_second": scenes_per_step * 1e3 / step_ms}


def with_speedups(results: list[dict]) -> list[dict]:
    """Each row with ``speedup``: its steps per second over the 1-device row of its method and
    object count (None where that row was not measured)."""
    single = {(r["method"], r["objects"]): r["steps_per_second"] for r in results if r["devices"] == 1}
    return [{**r, "speedup": (r["steps_per_second"] / single[(r["method"], r["objects"])]
                              if (r["method"], r["objects"]) in single else None)} for r in results]


def table(results: list[dict]) -> str:
    """The markdown table of the results."""
    rows = [[r["method"], r["devices"], r["objects"], r["scenes"], r["scenes_per_step"], round(r["step_ms"], 2),
             round(r["steps_per_second"], 3), round(r["scenes_per_second"], 3),
             "" if r["speedup"] is None else f"{r['speedup']:.2f}x"] for r in results]
    return markdown_table(TABLE_HEADER, rows)


def host_device_request(count: int, platforms: str | None, xla_flags: str, num_cpu_devices: int) -> int | None:
    """The CPU device count to ask JAX for: ``count``, or None where the choice is the user's.

    ``platforms``: ``jax_platforms`` (``JAX_PLATFORMS``; None or '' = JAX's own
    choice); None when it names another platform first ('cuda', 'cuda,cpu').
    ``xla_flags``: ``XLA_FLAGS``; None when it sets
    ``--xla_force_host_platform_device_count``. ``num_cpu_devices``:
    ``jax_num_cpu_devices`` (``JAX_NUM_CPU_DEVICES``, -1 = unset); None when set.
    """
    first = (platforms or "").split(",")[0].strip()
    if first not in ("", "cpu"):
        return None
    if "--xla_force_host_platform_device_count" in xla_flags or num_cpu_devices >= 0:
        return None
    return count


def force_host_devices(count: int) -> bool:
    """Asks JAX for ``count`` CPU devices before its backend starts, where ``host_device_request`` says so;
    False where it did not (the user's choice, or a backend already started)."""
    wanted = host_device_request(count, jax.config.jax_platforms, os.environ.get("XLA_FLAGS", ""),
                                 jax.config.jax_num_cpu_devices)
    if wanted is None:
        return False
    try:
        jax.config.update("jax_num_cpu_devices", wanted)
    except RuntimeError:
        return False
    return True


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.scaling", description=__doc__.split("\n")[0])
    parser.add_argument("--devices", type=counts, default=(1, 2, 4), help="device counts, e.g. 1,2,4")
    parser.add_argument("--objects", type=counts, default=(6, 24, 96), help="object counts, e.g. 6,24,96")
    parser.add_argument("--methods", default="ssd,virdo", help="comma-separated: ssd, virdo")
    parser.add_argument("--data-preset", default="paper", help="simulator preset of the objects")
    parser.add_argument("--preset", default="cpu", help="the methods' training preset")
    parser.add_argument("--repeats", type=int, default=10, help="timed steps per figure")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--table", help="write the markdown table here")
    parser.add_argument("--quick", action="store_true", help="tiny data, smoke presets, 1-2 devices, 2-4 objects")
    args = parser.parse_args(argv)
    settings = {"devices": args.devices, "objects": args.objects, "data_preset": args.data_preset,
                "preset": args.preset, "repeats": args.repeats}
    settings.update(QUICK if args.quick else {})
    methods = tuple(name.strip() for name in args.methods.split(","))
    unknown = [name for name in methods if name not in METHODS]
    if unknown:
        parser.error(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    forced = force_host_devices(max(settings["devices"])) and jax.default_backend() == "cpu"
    available = jax.local_device_count()
    machine = machine_info()
    results, skipped = [], []
    for num_objects in settings["objects"]:
        dataset = replicated_objects(settings["data_preset"], num_objects)
        for method in methods:
            for devices in settings["devices"]:
                if devices > available:
                    skipped.append({"method": method, "devices": devices, "objects": num_objects,
                                    "reason": f"{available} local device(s)"})
                    continue
                results.append(measure(method, dataset, settings["preset"], devices, settings["repeats"]))
                row = results[-1]
                print(f"{method} on {devices} device(s), {num_objects} objects: {row['step_ms']:.1f} ms a step, "
                      f"{row['scenes_per_second']:.2f} scenes/s", flush=True)
    results = with_speedups(results)
    report = {"machine": machine, "backend": jax.default_backend(), "local_devices": available,
              "forced_host_devices": forced, "settings": settings, "methods": list(methods),
              "results": results, "skipped": skipped}
    markdown = table(results)
    print(markdown, end="")
    for entry in skipped:
        print(f"skipped {entry['method']} on {entry['devices']} devices, {entry['objects']} objects: {entry['reason']}")
    write_json(report, args.json, "benchmarks.scaling")
    if args.table:
        write_text(markdown, args.table)
    return report


if __name__ == "__main__":
    host_memory.retain_freed_buffers()
    main()
