"""Shared benchmark tools: timing with warm-up, the machine's matmul reference, flop counts, JSON.

Every benchmark reports its figures next to the same run's jitted float32
matmul throughput, so ratios (fraction of the machine's best) stay meaningful
on a noisy or shared machine.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ssd_jax import io
from ssd_jax.provenance import provenance
from ssd_jax.io import markdown_table  # noqa: F401  (re-exported for the benchmarks)


def time_call(fn: Callable[[], Any], repeats: int = 20, warmup: int = 2) -> dict:
    """Median and spread of ``fn()`` wall time in milliseconds, after ``warmup`` calls.

    ``fn`` must return JAX arrays (or a pytree of them); each call is waited on
    with ``jax.block_until_ready`` so asynchronous dispatch is not mistaken for
    speed.
    """
    for _ in range(warmup):
        jax.block_until_ready(fn())
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        samples.append((time.perf_counter() - start) * 1e3)
    return {
        "median_ms": statistics.median(samples),
        "min_ms": min(samples),
        "max_ms": max(samples),
        "repeats": repeats,
    }


def matmul_gflops(size: int = 1024, repeats: int = 30, warmup: int = 10) -> float:
    """Jitted float32 (size x size) @ (size x size) throughput in GFLOP/s (2 size^3 flops a call).

    The median of ``repeats`` calls after ``warmup``: the first few calls of a process run up to
    25 % slower (its heap and caches still filling), which two warm-up calls did not cover.
    """
    key_a, key_b = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(key_a, (size, size), jnp.float32)
    b = jax.random.normal(key_b, (size, size), jnp.float32)
    matmul = jax.jit(jnp.matmul)
    timing = time_call(lambda: matmul(a, b), repeats=repeats, warmup=warmup)
    return 2.0 * size**3 / (timing["median_ms"] * 1e-3) / 1e9


def stream_gbps(numbers: int = 1 << 24, repeats: int = 20, warmup: int = 5) -> float:
    """Jitted float32 ``a * 0.5 + b`` over ``numbers`` elements each, in GB/s of memory traffic
    (two arrays read, one written: 12 bytes an element): the rate of a pass no cache holds
    (64 MB an array by default)."""
    key_a, key_b = jax.random.split(jax.random.PRNGKey(1))
    a = jax.random.normal(key_a, (numbers,), jnp.float32)
    b = jax.random.normal(key_b, (numbers,), jnp.float32)
    scaled_sum = jax.jit(lambda x, y: x * 0.5 + y)
    timing = time_call(lambda: scaled_sum(a, b), repeats=repeats, warmup=warmup)
    return 12.0 * numbers / (timing["median_ms"] * 1e-3) / 1e9


def compiled_cost(jitted: Callable, *args) -> dict:
    """XLA's own count for one call of ``jitted(*args)``: ``gflop`` and ``gb_accessed``
    (``Compiled.cost_analysis``; lowering and compiling run nothing and donate nothing)."""
    cost = jitted.lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {"gflop": float(cost["flops"]) / 1e9, "gb_accessed": float(cost["bytes accessed"]) / 1e9}


def machine_info(matmul_size: int = 1024) -> dict:
    """The machine's description and its matmul reference, measured now."""
    return {
        "matmul_gflops": matmul_gflops(matmul_size),
        "matmul_size": matmul_size,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "jax_backend": jax.default_backend(),
        "jax_version": jax.__version__,
    }


def write_json(payload: dict, path: str | os.PathLike | None, module: str) -> None:
    """Writes ``payload`` as indented JSON to ``path``, atomically (no-op for None), with the
    ``provenance`` of benchmark ``module`` (e.g. "benchmarks.render_latency": its commit and code
    fingerprint, ``ssd_jax.provenance``)."""
    if path is not None:
        io.write_json({**payload, "provenance": provenance((module,))}, path, sort_keys=True)


def kernel_macs(layers) -> int:
    """Multiply-adds per input row of a chain of dense layers (sum of kernel sizes)."""
    return int(sum(np.prod(layer["kernel"].shape) for layer in layers))


def ssd_render_flops(params: dict, num_vertices: int, num_contacts: int) -> int:
    """Flops (2 per multiply-add) of one SSD shape: F on the contacts, Psi once, OD per vertex."""
    force = params["force"]
    per_contact = kernel_macs(force["stn_points"]) + kernel_macs(force["pointnet"])
    once = (
        kernel_macs(force["stn_head"]) + 9 * num_contacts  # STN head, then the 3x3 transform
        + kernel_macs([force["contact_code"], force["force_code"]])
        + kernel_macs(params["hyper"])
    )
    per_vertex = kernel_macs([*params["od"]["hidden"], params["od"]["output"]])
    return 2 * (per_contact * num_contacts + once + per_vertex * num_vertices)
