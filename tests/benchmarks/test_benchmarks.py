"""The benchmarks run on tiny sizes and write JSON with the keys other tools read."""

import json
import math

import jax
import jax.numpy as jnp
import pytest

from benchmarks import render_latency, train_throughput
from benchmarks.common import compiled_cost, stream_gbps, time_call
from ssd_jax.virdo import config as virdo_config
from ssd_jax.virdo import model as virdo_model


def _positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def test_time_call_waits_for_the_result():
    timing = time_call(lambda: jnp.ones(4) * 2, repeats=3, warmup=1)
    assert timing["repeats"] == 3
    assert 0 < timing["min_ms"] <= timing["median_ms"] <= timing["max_ms"]


def test_compiled_cost_counts_a_matmuls_flops_and_bytes():
    """(64 x 32) @ (32 x 16): 2 m k n flops; both operands read and the product written."""
    cost = compiled_cost(jax.jit(jnp.matmul), jnp.ones((64, 32)), jnp.ones((32, 16)))
    assert cost["gflop"] == pytest.approx(2 * 64 * 32 * 16 / 1e9)
    assert cost["gb_accessed"] == pytest.approx(4 * (64 * 32 + 32 * 16 + 64 * 16) / 1e9)


def test_stream_rate_is_a_finite_positive_rate():
    assert _positive(stream_gbps(numbers=1 << 16, repeats=3, warmup=1))


def tiny_ssd_params() -> dict:
    """SSD parameter kernels of hand-picked shapes (the flop counts only read shapes)."""
    return {
        "force": {
            "stn_points": [{"kernel": _zeros(3, 4)}],
            "stn_head": [{"kernel": _zeros(4, 9)}],
            "pointnet": [{"kernel": _zeros(3, 5)}],
            "contact_code": {"kernel": _zeros(5, 4)},
            "force_code": {"kernel": _zeros(7, 12)},
        },
        "hyper": [{"kernel": _zeros(18, 8)}],
        "od": {"hidden": [{"kernel": _zeros(3, 6)}], "output": {"kernel": _zeros(6, 3)}},
    }


def test_render_flops_count_matches_layer_shapes():
    params = tiny_ssd_params()
    # per contact 3*4 + 3*5 = 27; once 4*9 + 9*C + 5*4 + 7*12 + 18*8; per vertex 3*6 + 6*3 = 36
    contacts, vertices = 10, 100
    expected = 2 * (27 * contacts + 36 + 9 * contacts + 20 + 84 + 144 + 36 * vertices)
    assert render_latency.ssd_render_flops(params, vertices, contacts) == expected


def _zeros(rows: int, cols: int):
    import numpy as np

    return np.zeros((rows, cols), np.float32)


def test_render_latency_quick_writes_valid_json(tmp_path):
    path = tmp_path / "render.json"
    render_latency.main(["--quick", "--json", str(path)])
    result = json.loads(path.read_text())
    assert _positive(result["machine"]["matmul_gflops"])
    ssd, virdo = result["ssd"], result["virdo"]
    for key in ("single_ms", "gflops", "fraction_of_matmul", "batch_per_shape_ms"):
        assert _positive(ssd[key]), key
    assert ssd["vertices"] > 0 and isinstance(ssd["vertices"], int)
    assert _positive(virdo["single_ms"]) and virdo["resolution"] == 24
    assert virdo["single_ms"] >= virdo["grid_eval_ms"]


def test_train_step_flops_count_three_forward_passes_less_the_max_pools_backward():
    from ssd_jax.ssd import config as ssd_config

    params = tiny_ssd_params()
    config = ssd_config.preset("smoke", batch_size=2, query_points=10, template_points=5,
                               surface_points=7)
    contacts = 4
    # one scene's forward: the render's count on 15 OD points + 3 multiply-adds per Chamfer pair
    forward = 2 * (27 * contacts + 36 + 9 * contacts + 20 + 84 + 144 + 36 * 15) + 2 * 3 * 5 * 7
    # the max-pooled STN layer (3 x 4): its backward takes 2 * 3 * 4 multiply-adds, not 2 * 4 * 3 * 4
    skipped = 2 * (2 * contacts * 12 - 2 * 12)
    assert train_throughput.ssd_step_flops(params, config, contacts) == 2 * (3 * forward - skipped)


def test_train_throughput_quick_writes_valid_json(tmp_path):
    path = tmp_path / "train.json"
    train_throughput.main(["--quick", "--json", str(path)])
    result = json.loads(path.read_text())
    assert _positive(result["machine"]["matmul_gflops"])
    ssd, virdo = result["ssd"], result["virdo"]
    for key in ("scenes_per_s", "query_points_per_s", "fraction_of_matmul", "paper_preset_minutes"):
        assert _positive(ssd[key]), key
    assert ssd["scenes_per_s"] == pytest.approx(ssd["batch_size"] / (ssd["step_ms"] * 1e-3))
    assert ssd["breakdown_ms"]["forward (loss)"] > 0
    for key in ("scenes_per_s", "pretrain_step_ms", "main_step_ms", "paper_preset_minutes"):
        assert _positive(virdo[key]), key
    floor = virdo["presets"]["smoke"]["floor"]
    assert _positive(floor["rates"]["matmul_gflops"]) and _positive(floor["rates"]["stream_gbps"])
    for stage in ("pretrain", "main"):
        row = floor[stage]
        for key in ("gflop_per_step", "compute_floor_ms", "optimizer_floor_ms", "adam_update_ms"):
            assert _positive(row[key]), (stage, key)
        assert row["floor_ms"] == pytest.approx(row["compute_floor_ms"] + row["optimizer_floor_ms"])
        assert row["optimizer_floor_ms"] == pytest.approx(
            24 * row["trainable_parameters"] / (floor["rates"]["stream_gbps"] * 1e9) * 1e3)
    counts = virdo_model.parameter_counts(virdo_config.preset("smoke"), virdo["nominal_scenes"])
    assert floor["pretrain"]["trainable_parameters"] == counts["object_codes"] + counts["object_net"]
    assert floor["main"]["trainable_parameters"] == counts["force_net"] + counts["deform_net"]
