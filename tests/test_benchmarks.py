"""The benchmarks run on tiny sizes and write JSON with the keys other tools read."""

import json
import math

from benchmarks import render_latency
from benchmarks.common import time_call


def _positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def test_time_call_waits_for_the_result():
    timing = time_call(lambda: __import__("jax").numpy.ones(4) * 2, repeats=3, warmup=1)
    assert timing["repeats"] == 3
    assert 0 < timing["min_ms"] <= timing["median_ms"] <= timing["max_ms"]


def test_render_flops_count_matches_layer_shapes():
    params = {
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
