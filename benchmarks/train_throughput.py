"""Training throughput: one SSD train step and VIRDO's two train steps, against this machine's matmul.

    python -m benchmarks.train_throughput [--json PATH] [--data PATH] [--quick]

Each step is the jitted, state-donating step the trainers run
(``ssd_jax.ssd.train.train_step``, ``ssd_jax.virdo.train.pretrain_step`` and
``main_step``) on real scenes: the simulator's ``paper`` dataset by default
(cached; generated on first use), or ``--data``. The median of ``--repeats``
steps after warm-up, each waited on with ``block_until_ready``.

SSD, at the default (``cpu``) preset: scenes and query points per second;
achieved GFLOP/s, counting 3x the forward multiply-adds (forward + the
backward's two products per layer; the max-pooled STN layer's backward as the
pool's, ``ssd_step_flops``) of the force encoder on the contact set,
the hyper-network once, OD on the query and template points, and the
Chamfer term's distance matrix; the same step split into forward only,
forward + backward (also for the force encoder's and OD's weights alone), and
the whole step with Adam, to show where the time goes;
and, from this step time, the wall time of the preset's own schedule on the
benchmark's data (``preset_minutes``) and of 500 epochs (``paper_preset_*``,
the published epoch count) over it.

VIRDO, one scene per step as its public code: stage 1 (object SDF
hyper-network) and stage 2 (force encoder and deformation hyper-network) at
the default preset (2,048 query points per step) and at the ``paper`` preset
(every query point of the scene), and the ``paper`` schedule's wall time
(10,000 pretraining epochs over the nominal scenes + 4,000 main epochs over the
deformed ones; an upper bound, since VIRDO's pretraining may stop early). At
the paper preset also the steps on the scenes' rows as packed (``rows_as_packed``:
the point gradients and neighbour search on every row, before the
surface-first layout of ``ssd_jax.virdo.data``) and a breakdown of one scene's
loss, gradient and correspondence Chamfer (``breakdown_ms``), and each step's floor on this
machine (``floor``, ``virdo_floor``): XLA's FLOP count of the compiled step at the matmul
reference, plus Adam's least memory traffic at the streaming rate, both rates measured then.

Host memory: the package sets glibc's malloc to keep freed buffers
(``ssd_jax.host_memory``); the benchmark then runs itself again in a child
process with ``SSD_JAX_HOST_ALLOCATOR=system`` (glibc's defaults, the step
before that setting) and puts the child's step times under
``system_allocator`` (``--no-baseline`` skips it; ``--quick`` never runs it).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks.common import (compiled_cost, machine_info, markdown_table, matmul_gflops, ssd_render_flops,
                               stream_gbps, time_call, write_json)
from ssd_jax import host_memory, training
from ssd_jax.chamfer import one_way
from ssd_jax.data import Dataset, load
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd.template import object_templates, stacked_rows
from ssd_jax.ssd import train as ssd_train
from ssd_jax.virdo import config as virdo_config
from ssd_jax.virdo import data as virdo_data
from ssd_jax.virdo import loss as virdo_loss
from ssd_jax.virdo import model as virdo_model
from ssd_jax.virdo import train as virdo_train
from ssd_jax.virdo.config import VirdoConfig


def time_steps(step_fn, state, batch_of_step, repeats: int, warmup: int = 2) -> dict:
    """Median wall time (ms) of ``state, _ = step_fn(state, batch_of_step(k))``, state threaded through.

    The state is donated by the step, so each call takes the previous call's
    output; every call is waited on before the clock stops.
    """
    samples = []
    for k in range(warmup + repeats):
        batch = batch_of_step(k)
        start = time.perf_counter()
        state, stats = step_fn(state, batch)
        jax.block_until_ready((state, stats))
        if k >= warmup:
            samples.append((time.perf_counter() - start) * 1e3)
    return {"median_ms": statistics.median(samples), "min_ms": min(samples), "repeats": repeats}


def ssd_step_flops(params: dict, config: ssd_config.SSDConfig, num_contacts: int) -> int:
    """Flops of one SSD train step: 3x the forward of every scene of the batch, less what the
    max-pooled STN layer's backward skips (``ssd_jax.layers.max_pooled_relu_dense``: 2 K F
    multiply-adds a contact set, where a dense layer's backward takes 2 C K F).

    Forward per scene: the render's count (``ssd_render_flops``) with OD applied
    to ``query_points + template_points`` points, plus the Chamfer distance
    matrix (3 multiply-adds per template-surface pair).
    """
    od_points = config.query_points + config.template_points
    forward = ssd_render_flops(params, od_points, num_contacts)
    forward += 2 * 3 * config.template_points * config.surface_points
    pooled = params["force"]["stn_points"][-1]["kernel"].size  # the max-pooled STN layer's K x F
    sparse_backward = 2 * 2 * pooled * (num_contacts - 1)  # its backward: 2 K F multiply-adds, not 2 C K F
    return config.batch_size * (3 * forward - sparse_backward)


def bench_ssd(dataset: Dataset, preset: str, repeats: int, reference_gflops: float,
              paper_epochs: int) -> dict:
    """SSD step throughput, achieved GFLOP/s, time breakdown and the paper-preset wall time."""
    config = ssd_config.preset(preset)
    patches = ssd_train.trivial_contacts(dataset, config)
    scenes = ssd_train.scene_arrays(dataset, patches, config)
    template_rows = jax.device_put(stacked_rows(object_templates(dataset, config), dataset.num_objects))
    pool = ssd_train.epoch_pool(dataset, config)
    steps_per_epoch, num_steps = ssd_train.schedule(len(pool), config)

    def batch_of_step(step: int) -> dict:
        index = ssd_train.batch_indices(step, pool, config)
        return {"scenes": scenes, "template": template_rows, "index": index}

    state = ssd_train.fresh_state(config, dataset.num_objects, num_steps)
    params = state.params
    batch = batch_of_step(0)
    key = jax.random.PRNGKey(0)
    loss_only = jax.jit(lambda p, b: ssd_train.batch_loss(config, p, b, key)[0])
    grads = jax.jit(jax.grad(lambda p, b: ssd_train.batch_loss(config, p, b, key)[0]))
    forward_ms = time_call(lambda: loss_only(params, batch), repeats)["median_ms"]
    backward_ms = time_call(lambda: grads(params, batch), repeats)["median_ms"]
    part_ms = {}
    for part in ("force", "od"):  # the gradient of one part's parameters only
        part_grad = jax.jit(jax.grad(
            lambda q, p, b, part=part: ssd_train.batch_loss(config, {**p, part: q}, b, key)[0]))
        part_ms[part] = time_call(lambda: part_grad(params[part], params, batch), repeats)["median_ms"]
    step = time_steps(ssd_train.train_step(config, num_steps),
                      ssd_train.fresh_state(config, dataset.num_objects, num_steps), batch_of_step, repeats)
    num_contacts = int(scenes["contact"].shape[1])
    flops = ssd_step_flops(params, config, num_contacts)
    step_ms = step["median_ms"]
    gflops = flops / (step_ms * 1e-3) / 1e9
    paper_steps = paper_epochs * steps_per_epoch
    return {
        "preset": preset,
        "batch_size": config.batch_size,
        "query_points_per_scene": config.query_points,
        "contact_points": num_contacts,
        "step_ms": step_ms,
        "step_min_ms": step["min_ms"],
        "scenes_per_s": config.batch_size / (step_ms * 1e-3),
        "query_points_per_s": config.batch_size * config.query_points / (step_ms * 1e-3),
        "gflop_per_step": flops / 1e9,
        "gflops": gflops,
        "fraction_of_matmul": gflops / reference_gflops,
        "breakdown_ms": {
            "forward (loss)": forward_ms,
            "forward + backward": backward_ms,
            "forward + backward, force encoder weights only": part_ms["force"],
            "forward + backward, OD weights only": part_ms["od"],
            "whole step (+ Adam, donation)": step_ms,
        },
        "paper_preset_steps": paper_steps,
        "paper_preset_minutes": paper_steps * step_ms * 1e-3 / 60,
        "paper_preset_scenes": len(dataset),
        "preset_epochs": config.epochs,
        "preset_steps": num_steps,
        "preset_minutes": num_steps * step_ms * 1e-3 / 60,
        "repeats": step["repeats"],
    }


def _virdo_packs(config: VirdoConfig, nominal, deformed, surface_first: bool = True):
    """(stage 1's nominal scenes, stage 2's deformed scenes, stage 2's nominal targets), packed and laid
    out as the trainers do (``virdo_train.step_rows``), or as packed with ``surface_first=False``."""
    def rows(packed, points_per_step):
        return virdo_train.step_rows(packed, None, points_per_step) if surface_first else packed

    row_of_object = {s.object_id: i for i, s in enumerate(nominal)}
    return (rows(virdo_data.pack(nominal), config.pretrain.points_per_step),
            rows(virdo_data.pack(deformed, [row_of_object[s.object_id] for s in deformed]),
                 config.main.points_per_step),
            rows(virdo_data.pack(nominal), config.main.points_per_step))


def _virdo_steps(config: VirdoConfig, params: dict, nominal, deformed, surface_first: bool = True) -> dict:
    """{"pretrain": ..., "main": ...}, each (the trainer's jitted step, its optimiser, a fresh state
    of its own copies of the stage's trainable parts, batch_of_step) on the rows the trainers lay out
    (``virdo_train.step_rows``), or, with ``surface_first=False``, on the scenes' rows as packed."""
    packed_nominal, packed_deformed, main_nominal = _virdo_packs(config, nominal, deformed, surface_first)

    def fresh(parts, optimizer, seed):  # copies: each step donates its state
        return training.create_state(
            jax.tree_util.tree_map(jnp.copy, {k: params[k] for k in parts}), optimizer, seed)

    pre_step, pre_optimizer = virdo_train.pretrain_step(config)
    main_fn, main_optimizer = virdo_train.main_step(config)
    frozen = {k: params[k] for k in virdo_train.PRETRAIN_PARTS}
    return {
        "pretrain": (pre_step, pre_optimizer, fresh(virdo_train.PRETRAIN_PARTS, pre_optimizer, 0),
                     lambda k: {"data": packed_nominal, "index": jnp.int32(k % packed_nominal.num_scenes)}),
        "main": (main_fn, main_optimizer, fresh(virdo_train.MAIN_PARTS, main_optimizer, 1),
                 lambda k: {"data": packed_deformed, "nominal": main_nominal, "frozen": frozen,
                            "index": jnp.int32(k % packed_deformed.num_scenes)}),
    }


def _virdo_stage(config: VirdoConfig, params: dict, nominal, deformed, repeats: int,
                 surface_first: bool = True) -> dict:
    """Median step times (ms) of VIRDO's stage 1 and stage 2 for one config (``_virdo_steps``;
    ``surface_first=False``: every row's point gradient and neighbour search, the step before the
    surface-first layout)."""
    return {f"{stage}_step_ms": time_steps(step_fn, state, batch_of_step, repeats)["median_ms"]
            for stage, (step_fn, _, state, batch_of_step) in
            _virdo_steps(config, params, nominal, deformed, surface_first).items()}


def optimizer_update_ms(optimizer: optax.GradientTransformation, state: training.TrainState,
                        repeats: int) -> float:
    """Median ms of a trainer's optimiser update and its application alone, from ``state``'s
    parameters and optimiser state (jitted, both donated: ``state`` is used up; a constant
    gradient): the optimiser's share of a step."""

    @functools.partial(jax.jit, donate_argnums=(0, 1))
    def update(params, opt_state, grads):
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    grads = jax.tree_util.tree_map(lambda leaf: jnp.full_like(leaf, 1e-3), state.params)
    carry = [state.params, state.opt_state]

    def one():
        carry[0], carry[1] = update(carry[0], carry[1], grads)
        return carry

    return time_call(one, repeats)["median_ms"]


def virdo_floor(config: VirdoConfig, params: dict, nominal, deformed, repeats: int,
                rate_sizes: tuple[int, int] = (1024, 1 << 24)) -> dict:
    """The least time each of VIRDO's steps could take on this machine, from rates measured now.

    Per stage: XLA's FLOP count of the compiled step (``compiled_cost``) over the matmul
    reference (``compute_floor_ms``: every flop at the best dense rate), plus Adam's least memory
    traffic, 24 bytes a trainable parameter (its value and two moments read and written, the
    gradient fused in), over the streaming rate (``optimizer_floor_ms``); and the stage's Adam
    update timed alone (``adam_update_ms``, ``optimizer_update_ms``). ``rate_sizes``: the matmul's
    side and the streamed arrays' length (smaller for ``--quick``). At the paper's sizes, where
    neither the activations nor the parameters fit in cache, no step of the same arithmetic takes
    less than ``floor_ms``.
    """
    matmul_size, stream_numbers = rate_sizes
    rates = {"matmul_gflops": matmul_gflops(matmul_size), "stream_gbps": stream_gbps(stream_numbers)}
    floor = {"rates": rates}
    for stage, (step_fn, optimizer, state, batch_of_step) in _virdo_steps(config, params, nominal, deformed).items():
        cost = compiled_cost(step_fn, state, batch_of_step(0))
        count = sum(leaf.size for leaf in jax.tree_util.tree_leaves(state.params))
        compute = cost["gflop"] / rates["matmul_gflops"] * 1e3
        traffic = 24 * count / (rates["stream_gbps"] * 1e9) * 1e3
        floor[stage] = {
            "gflop_per_step": cost["gflop"], "xla_gb_accessed": cost["gb_accessed"],
            "trainable_parameters": count, "compute_floor_ms": compute,
            "optimizer_floor_ms": traffic, "floor_ms": compute + traffic,
            "adam_update_ms": optimizer_update_ms(optimizer, state, repeats),
        }
    return floor


def _virdo_breakdown(config: VirdoConfig, params: dict, nominal, deformed, repeats: int) -> dict:
    """Where VIRDO's stage-2 and stage-1 time goes (ms, one scene, the trainers' rows): the loss
    alone, the loss and its gradient, the correspondence Chamfer's gradient alone (its neighbour
    search is most of it), and stage 1's loss and gradient."""
    key = jax.random.PRNGKey(0)
    packed_nominal, packed, main_nominal = _virdo_packs(config, nominal, deformed)
    scene = virdo_data.scene_batch(packed, main_nominal, jnp.int32(0), key, config.main.points_per_step)
    shape = virdo_data.scene_batch(packed_nominal, None, jnp.int32(0), key, config.pretrain.points_per_step)
    frozen = {k: params[k] for k in virdo_train.PRETRAIN_PARTS}
    trainable = {k: params[k] for k in virdo_train.MAIN_PARTS}
    main_loss = jax.jit(lambda t, b: virdo_loss.main_loss(t, frozen, b, config)[0])
    main_grad = jax.jit(jax.grad(lambda t, b: virdo_loss.main_loss(t, frozen, b, config)[0]))
    surface = scene.rows_with_surface
    on = (scene.mask & (scene.sdf == 0.0))[:surface]

    def chamfer(points, batch):
        return (one_way(points, batch.nominal_points, on, batch.nominal_mask)
                + one_way(batch.nominal_points, points, batch.nominal_mask, on))

    chamfer_grad = jax.jit(jax.grad(chamfer))
    pre_loss = jax.jit(lambda t, b: virdo_loss.pretrain_loss(t, {}, b, config)[0])
    pre_grad = jax.jit(jax.grad(lambda t, b: virdo_loss.pretrain_loss(t, {}, b, config)[0]))
    return {
        "main: loss": time_call(lambda: main_loss(trainable, scene), repeats)["median_ms"],
        "main: loss + gradient": time_call(lambda: main_grad(trainable, scene), repeats)["median_ms"],
        "main: correspondence Chamfer + gradient": time_call(
            lambda: chamfer_grad(scene.points[:surface], scene), repeats)["median_ms"],
        "pretrain: loss": time_call(lambda: pre_loss(frozen, shape), repeats)["median_ms"],
        "pretrain: loss + gradient": time_call(lambda: pre_grad(frozen, shape), repeats)["median_ms"],
        "surface rows of the timed scene": surface,
    }


def bench_virdo(dataset: Dataset, preset: str, paper_preset: str, repeats: int,
                paper_repeats: int, rate_sizes: tuple[int, int] = (1024, 1 << 24)) -> dict:
    """VIRDO per-stage step times at the default and the paper preset; paper-schedule wall time;
    at the paper preset the breakdown and the floor (``virdo_floor``, its rates at ``rate_sizes``)."""
    nominal = [s for s in dataset.scenes if s.is_nominal]
    deformed = [s for s in dataset.scenes if not s.is_nominal]
    rows = {}
    for name, count in {preset: repeats, paper_preset: paper_repeats}.items():  # once if the same
        config = virdo_config.preset(name)
        params = virdo_model.fresh_params(config, dataset.num_objects)  # the loop's last: the paper's
        times = _virdo_stage(config, params, nominal, deformed, count)
        points = config.main.points_per_step or int(
            np.median([len(s.points) for s in dataset.scenes])
        )
        rows[name] = {
            **times,
            "query_points_per_step": points,
            "scenes_per_s": 1e3 / times["main_step_ms"],
            "query_points_per_s": points * 1e3 / times["main_step_ms"],
            "pretrain_epochs": config.pretrain.epochs,
            "main_epochs": config.main.epochs,
            "schedule_minutes": (
                config.pretrain.epochs * len(nominal) * times["pretrain_step_ms"]
                + config.main.epochs * len(deformed) * times["main_step_ms"]
            ) * 1e-3 / 60,
            "repeats": count,
        }
    rows[paper_preset]["rows_as_packed"] = _virdo_stage(  # before the surface-first layout
        config, params, nominal, deformed, paper_repeats, surface_first=False)
    rows[paper_preset]["breakdown_ms"] = _virdo_breakdown(config, params, nominal, deformed, paper_repeats)
    rows[paper_preset]["floor"] = virdo_floor(config, params, nominal, deformed, max(paper_repeats, 3),
                                              rate_sizes)
    default, paper = rows[preset], rows[paper_preset]
    return {
        "preset": preset,
        "scenes_per_s": default["scenes_per_s"],
        "query_points_per_s": default["query_points_per_s"],
        "pretrain_step_ms": default["pretrain_step_ms"],
        "main_step_ms": default["main_step_ms"],
        "default_preset_minutes": default["schedule_minutes"],
        "paper_preset_minutes": paper["schedule_minutes"],
        "presets": rows,
        "nominal_scenes": len(nominal),
        "deformed_scenes": len(deformed),
    }


def _dataset(path: str | None, quick: bool) -> tuple[Dataset, str]:
    """The benchmark's data and its name in the results (no path of this machine)."""
    from ssd_jax import sim

    if path is not None:
        return load(path), sim.portable_data_path(path)
    if quick:
        return sim.generate("tiny", progress=False), "simulator preset 'tiny' (in memory)"
    default = sim.default_dataset_path("paper")
    return load(default), sim.portable_data_path(default)


def system_allocator_baseline(argv: list[str]) -> dict:
    """The same benchmark in a child process with glibc's malloc defaults: its matmul reference,
    SSD's step and breakdown, and VIRDO's step times per preset."""
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "baseline.json")
        env = {**os.environ, host_memory.ENV_ALLOCATOR: "system"}
        subprocess.run([sys.executable, "-m", "benchmarks.train_throughput", *argv, "--no-baseline",
                        "--json", path], env=env, check=True, stdout=subprocess.DEVNULL)
        with open(path) as handle:
            child = json.load(handle)
    return {
        "host_allocator": child["machine"]["host_allocator"],
        "matmul_gflops": child["machine"]["matmul_gflops"],
        "ssd": {key: child["ssd"][key] for key in ("step_ms", "fraction_of_matmul", "breakdown_ms")},
        "virdo": {name: {key: row[key] for key in ("pretrain_step_ms", "main_step_ms")}
                  for name, row in child["virdo"]["presets"].items()},
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the results as JSON here")
    parser.add_argument("--data", help="dataset (.npz or VIRDO pickle); default: the simulator's paper data")
    parser.add_argument("--repeats", type=int, default=20, help="timed SSD steps (median)")
    parser.add_argument("--virdo-repeats", type=int, default=5,
                        help="timed VIRDO steps per stage at the default preset")
    parser.add_argument("--virdo-paper-repeats", type=int, default=2,
                        help="timed VIRDO steps per stage at the paper preset (every query point)")
    parser.add_argument("--quick", action="store_true",
                        help="tiny data and networks (a check that the benchmark runs, not a measurement)")
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the child run with glibc's malloc defaults (system_allocator)")
    args = parser.parse_args(argv)
    dataset, data_name = _dataset(args.data, args.quick)
    if args.quick:
        ssd_preset, virdo_preset, virdo_paper = "smoke", "smoke", "smoke"
        repeats, virdo_repeats, paper_repeats = 2, 1, 1
    else:
        ssd_preset, virdo_preset, virdo_paper = "cpu", "cpu", "paper"
        repeats, virdo_repeats, paper_repeats = args.repeats, args.virdo_repeats, args.virdo_paper_repeats
    machine = {**machine_info(256 if args.quick else 1024), "host_allocator": host_memory.state()}
    paper_epochs = ssd_config.preset("paper").epochs
    ssd = bench_ssd(dataset, ssd_preset, repeats, machine["matmul_gflops"], paper_epochs)
    virdo = bench_virdo(dataset, virdo_preset, virdo_paper, virdo_repeats, paper_repeats,
                        (256, 1 << 16) if args.quick else (1024, 1 << 24))
    result = {"machine": machine, "ssd": ssd, "virdo": virdo, "data": data_name, "quick": args.quick}
    if not (args.quick or args.no_baseline):
        forwarded = [f"--repeats={args.repeats}", f"--virdo-repeats={args.virdo_repeats}",
                     f"--virdo-paper-repeats={args.virdo_paper_repeats}"]
        result["system_allocator"] = system_allocator_baseline(
            forwarded + ([f"--data={args.data}"] if args.data else []))
    print(f"data: {data_name} ({len(dataset)} scenes)")
    print(f"matmul reference: {machine['matmul_gflops']:.1f} GFLOP/s ({machine['cpu_count']} CPUs)")
    print(markdown_table(
        ["method / step", "ms / step", "scenes / s", "query points / s", "GFLOP/s", "of matmul"],
        [[f"SSD ({ssd_preset}, batch {ssd['batch_size']})", ssd["step_ms"], ssd["scenes_per_s"],
          ssd["query_points_per_s"], ssd["gflops"], ssd["fraction_of_matmul"]]]
        + [[f"VIRDO {stage} ({name}, {row['query_points_per_step']} points)", row[f"{stage}_step_ms"],
            1e3 / row[f"{stage}_step_ms"], row["query_points_per_step"] * 1e3 / row[f"{stage}_step_ms"],
            "", ""]
           for name, row in virdo["presets"].items() for stage in ("pretrain", "main")]
        + [[f"VIRDO {stage} ({virdo_paper}, rows as packed: before)",
            virdo["presets"][virdo_paper]["rows_as_packed"][f"{stage}_step_ms"], "", "", "", ""]
           for stage in ("pretrain", "main")],
    ))
    print("SSD step breakdown (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in ssd["breakdown_ms"].items()))
    print(f"VIRDO {virdo_paper} breakdown (ms): " + ", ".join(
        f"{k} {v:.1f}" for k, v in virdo["presets"][virdo_paper]["breakdown_ms"].items()))
    floor = virdo["presets"][virdo_paper]["floor"]
    print(f"VIRDO {virdo_paper} floor at {floor['rates']['matmul_gflops']:.0f} GFLOP/s and "
          f"{floor['rates']['stream_gbps']:.1f} GB/s (ms): " + "; ".join(
              f"{stage} {row['gflop_per_step']:.1f} GFLOP -> {row['compute_floor_ms']:.1f} + Adam's "
              f"{row['trainable_parameters'] / 1e6:.1f}M parameters {row['optimizer_floor_ms']:.1f} = "
              f"{row['floor_ms']:.1f} (Adam alone {row['adam_update_ms']:.1f}; step "
              f"{virdo['presets'][virdo_paper][stage + '_step_ms']:.1f})"
              for stage, row in floor.items() if stage != "rates"))
    print(f"paper-preset training estimate: SSD {ssd['paper_preset_minutes']:.1f} min "
          f"({ssd['paper_preset_steps']} steps); VIRDO {virdo['paper_preset_minutes']:.0f} min "
          f"(no early stop)")
    if "system_allocator" in result:
        base = result["system_allocator"]
        print(f"with glibc's malloc defaults (SSD_JAX_HOST_ALLOCATOR=system): SSD step "
              f"{base['ssd']['step_ms']:.1f} ms ({base['ssd']['fraction_of_matmul']:.0%} of matmul); "
              + "; ".join(f"VIRDO {name} pretrain {row['pretrain_step_ms']:.1f} ms, main {row['main_step_ms']:.1f} ms"
                          for name, row in base["virdo"].items()))
    write_json(result, args.json, "benchmarks.train_throughput")
    return result


if __name__ == "__main__":
    host_memory.retain_freed_buffers()
    main()
