"""Render latency: SSD template displacement against VIRDO marching cubes, on this machine.

    python -m benchmarks.render_latency [--json PATH] [--quick]

SSD: one reconstruction = (object id, contact points, force) -> displaced
template vertices (force code, hyper-network and OD on every vertex), timed
for templates of about 2.5k, 10k and 40k vertices, median of ``--repeats``
runs after warm-up with ``block_until_ready``; batched rendering of
``--batch`` shapes in one call, reported per shape. Its achieved GFLOP/s
counts the network's multiply-adds (2 flops each) from the parameter shapes.

VIRDO: one reconstruction = the deformed SDF f(x + d(x)) of a full-size
network evaluated densely on the resolution^3 grid over [-1, 1]^3 (as its
public code does) plus marching cubes of that grid, at 256 (and 128).
Network values do not change the cost of the grid evaluation, so both
methods are timed with freshly initialised parameters; marching cubes runs
on the grid of an analytic shape of the data's size (a thin slab with the
utensils' proportions) so it meets a real surface.

The reference is the same run's jitted float32 matmul throughput.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from skimage import measure

from benchmarks.common import machine_info, markdown_table, ssd_render_flops, time_call, write_json
from ssd_jax import host_memory
from ssd_jax.ssd.reconstruct import render_vertices
from ssd_jax.ssd.template import cylinder_template
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import model as ssd_model
from ssd_jax.virdo import config as virdo_config
from ssd_jax.virdo import model as virdo_model
from ssd_jax.virdo.reconstruct import evaluate_on_grid as virdo_evaluate_on_grid

SSD_VERTEX_COUNTS = (2_500, 10_000, 40_000)
VIRDO_RESOLUTIONS = (256, 128)


def _ssd_inputs(config, num_shapes: int, num_contacts: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    contacts = rng.uniform(-0.2, 0.2, (num_shapes, num_contacts, 3)).astype(np.float32)
    masks = np.ones((num_shapes, num_contacts), bool)
    forces = rng.normal(0.0, 2.0, (num_shapes, 3)).astype(np.float32)
    ids = (np.arange(num_shapes) % 6).astype(np.int32)
    return jnp.asarray(ids), jnp.asarray(contacts), jnp.asarray(masks), jnp.asarray(forces)


def bench_ssd(preset: str, repeats: int, batch: int, vertex_counts, reference_gflops: float) -> dict:
    """SSD single-shape latency per template size, batched per-shape time, achieved GFLOP/s."""
    config = ssd_config.preset(preset)
    params = ssd_model.init(jax.random.PRNGKey(0), config, num_objects=6)
    num_contacts = config.max_contact_points
    rows = []
    for count in vertex_counts:
        template = jnp.asarray(cylinder_template(count).vertices, jnp.float32)
        inputs = _ssd_inputs(config, 1, num_contacts)
        timing = time_call(lambda: render_vertices(params, template, *inputs), repeats)
        flops = ssd_render_flops(params, template.shape[0], num_contacts)
        gflops = flops / (timing["median_ms"] * 1e-3) / 1e9
        rows.append({
            "vertices": int(template.shape[0]),
            "single_ms": timing["median_ms"],
            "min_ms": timing["min_ms"],
            "gflop_per_render": flops / 1e9,
            "gflops": gflops,
            "fraction_of_matmul": gflops / reference_gflops,
        })
    default = min(rows, key=lambda r: abs(r["vertices"] - config.template_vertices))
    template = jnp.asarray(cylinder_template(config.template_vertices).vertices, jnp.float32)
    breakdown = render_breakdown(params, template, _ssd_inputs(config, 1, num_contacts), repeats)
    batch_inputs = _ssd_inputs(config, batch, num_contacts)
    batch_timing = time_call(
        lambda: render_vertices(params, template, *batch_inputs), max(3, repeats // 4)
    )
    batch_flops = batch * ssd_render_flops(params, template.shape[0], num_contacts)
    batch_gflops = batch_flops / (batch_timing["median_ms"] * 1e-3) / 1e9
    return {
        **default,
        "contact_points": num_contacts,
        "sizes": rows,
        "batch": batch,
        "batch_ms": batch_timing["median_ms"],
        "batch_per_shape_ms": batch_timing["median_ms"] / batch,
        "batch_gflops": batch_gflops,
        "batch_fraction_of_matmul": batch_gflops / reference_gflops,
        "breakdown_ms": breakdown,
        "repeats": repeats,
    }


def render_breakdown(params: dict, template: jax.Array, inputs, repeats: int) -> dict:
    """Where one render's time goes: the force code alone, OD on the template alone, and both."""
    ids, contacts, masks, forces = inputs
    force_code = jax.jit(ssd_model.force_code)
    displace = jax.jit(ssd_model.displace)
    z = force_code(params, contacts[0], masks[0], forces[0])
    return {
        "force code (F on the contacts, once)": time_call(
            lambda: force_code(params, contacts[0], masks[0], forces[0]), repeats)["median_ms"],
        "OD on every vertex (Psi once + OD)": time_call(
            lambda: displace(params, ids[0], z, template), repeats)["median_ms"],
        "whole render": time_call(
            lambda: render_vertices(params, template, *inputs), repeats)["median_ms"],
    }


def slab_sdf_grid(resolution: int) -> np.ndarray:
    """(R, R, R) float32 signed distance of a 1.6 x 0.1 x 0.5 box, centred, on the [-1,1]^3 grid."""
    axis = np.linspace(-1.0, 1.0, resolution, dtype=np.float32)
    half = np.array([0.25, 0.05, 0.8], np.float32)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    q = np.stack([np.abs(x), np.abs(y), np.abs(z)], -1) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return (outside + inside).astype(np.float32)


def bench_virdo(preset: str, resolutions, repeats: int) -> list[dict]:
    """VIRDO dense grid evaluation of the deformed SDF + marching cubes, per resolution."""
    config = virdo_config.preset(preset)
    params = virdo_model.fresh_params(config, num_objects=6)
    object_weights = jax.jit(virdo_model.object_weights)(params, params["object_codes"][0])
    force_code, _ = jax.jit(virdo_model.force_code)(
        params, jnp.zeros((64, 3)), jnp.ones(64, bool), jnp.ones(3)
    )
    deform_weights = jax.jit(virdo_model.deform_weights)(
        params, force_code, params["object_codes"][0]
    )
    deformed = jax.jit(
        lambda points: virdo_model.deformed_sdf(object_weights, deform_weights, points)[0]
    )
    chunk = config.render.chunk
    rows = []
    for resolution in resolutions:
        virdo_evaluate_on_grid(deformed, resolution, chunk)  # compile
        grid_seconds, cubes_seconds = [], []
        slab = slab_sdf_grid(resolution)
        spacing = (2.0 / (resolution - 1),) * 3
        for _ in range(repeats):
            start = time.perf_counter()
            virdo_evaluate_on_grid(deformed, resolution, chunk)
            grid_seconds.append(time.perf_counter() - start)
            start = time.perf_counter()
            measure.marching_cubes(slab, level=0.0, spacing=spacing)
            cubes_seconds.append(time.perf_counter() - start)
        grid_ms = float(np.median(grid_seconds)) * 1e3
        cubes_ms = float(np.median(cubes_seconds)) * 1e3
        rows.append({
            "resolution": resolution,
            "single_ms": grid_ms + cubes_ms,
            "grid_eval_ms": grid_ms,
            "marching_cubes_ms": cubes_ms,
            "repeats": repeats,
        })
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the results as JSON here")
    parser.add_argument("--repeats", type=int, default=20, help="timed SSD runs per size (median)")
    parser.add_argument("--batch", type=int, default=64, help="SSD shapes in one batched call")
    parser.add_argument("--virdo-repeats", type=int, default=3, help="timed VIRDO runs per resolution")
    parser.add_argument(
        "--quick", action="store_true",
        help="tiny sizes and networks (a check that the benchmark runs, not a measurement)",
    )
    args = parser.parse_args(argv)
    vertex_counts, resolutions = SSD_VERTEX_COUNTS, VIRDO_RESOLUTIONS
    repeats, batch, virdo_repeats = args.repeats, args.batch, args.virdo_repeats
    preset = "paper"
    if args.quick:
        vertex_counts, resolutions, repeats, batch, virdo_repeats = (600,), (24,), 2, 2, 1
        preset = "smoke"
    machine = machine_info(256 if args.quick else 1024)
    ssd = bench_ssd(preset, repeats, batch, vertex_counts, machine["matmul_gflops"])
    virdo_rows = bench_virdo(preset, resolutions, virdo_repeats)
    virdo = {**virdo_rows[0], "resolutions": virdo_rows}
    result = {
        "machine": machine,
        "ssd": ssd,
        "virdo": virdo,
        "ssd_speedup_over_virdo": virdo["single_ms"] / ssd["single_ms"],
        "preset": preset,
        "quick": args.quick,
    }
    print(f"matmul reference: {machine['matmul_gflops']:.1f} GFLOP/s ({machine['cpu_count']} CPUs)")
    print(markdown_table(
        ["method", "size", "ms / shape", "GFLOP/s", "of matmul"],
        [["SSD", f"{r['vertices']} vertices", r["single_ms"], r["gflops"], r["fraction_of_matmul"]]
         for r in ssd["sizes"]]
        + [["SSD batched", f"{batch} x {ssd['vertices']}", ssd["batch_per_shape_ms"],
            ssd["batch_gflops"], ssd["batch_fraction_of_matmul"]]]
        + [["VIRDO", f"{r['resolution']}^3 grid", r["single_ms"], "", ""] for r in virdo_rows],
    ))
    print("SSD render breakdown (ms): "
          + ", ".join(f"{k} {v:.2f}" for k, v in ssd["breakdown_ms"].items()))
    print(f"SSD ({ssd['vertices']} vertices) is {result['ssd_speedup_over_virdo']:.0f}x faster than "
          f"VIRDO at {virdo['resolution']}^3")
    write_json(result, args.json, "benchmarks.render_latency")
    return result


if __name__ == "__main__":
    host_memory.retain_freed_buffers()
    main()
