"""``experiments.tracking`` end to end on the simulator's tiny data, and ``python -m ssd_jax track`` on its run.

* The experiment trains the lookup and SSD (smoke presets), tracks a test scene's sequence at two noise
  levels with stray points, and writes the harness's metrics.json and table.md, the CD and latency
  figure, the GIF and the sequence file; a method run later keeps the earlier one's entry; data that
  is not the simulator's of the seed asked is refused before anything runs.
* The command line writes a PLY per frame and the latencies, and reports bad frames by number while
  the track goes on.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from experiments import common, tracking
from ssd_jax.__main__ import main as cli_main
from ssd_jax.data import save
from ssd_jax.data.sequence import read_sequence, write_sequence
from ssd_jax.io import written_by_export_mesh
from ssd_jax.sim import generate

FRAMES = 4  # --up 3 --down 1


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    root = tmp_path_factory.mktemp("tracking")
    data = save(generate("tiny", seed=0, progress=False), root / "tiny.npz")
    argv = ["--preset", "smoke", "--data", str(data), "--out", str(root / "out"), "--quiet", "--noise", "0", "0.01",
            "--outliers", "0.05", "--up", "3", "--down", "1", "--sequences", "1", "--tuning-sequences", "1"]
    tracking.main(argv + ["--method", "nearest"])
    document = tracking.main(argv + ["--method", "ssd"])
    return root, argv, document


def test_the_experiment_writes_every_method_noise_level_and_frame(experiment):
    root, _, document = experiment
    out = root / "out"
    assert document == json.loads((out / common.METRICS_FILE).read_text())
    assert list(document["methods"]) == ["ssd", "nearest"]  # the lookup's entry kept from the first run
    for name, entry in document["methods"].items():
        assert set(entry["noise"]) == {"0.0", "0.01"}
        assert len(entry["per_frame"]) + len(entry["failures"]) == 2 * FRAMES
        for level in entry["noise"].values():
            assert 0 < level["latency_median_s"] <= level["latency_p95_s"] and level["cd_mean"] > 0
        assert entry["track_config"]["label"] in entry["tuning"]
        assert entry["matmul_gflops"]["before"] > 0 and entry["provenance"]["code_fingerprint"]
    assert document["methods"]["ssd"]["noise"]["0.0"]["watertight_share"] == 1.0
    assert document["methods"]["nearest"]["noise"]["0.0"]["watertight_share"] == 0.0  # points, not a mesh
    table = (out / common.TABLE_FILE).read_text()
    assert "| SSD | 0.01 |" in table and "| Nearest scene | 0.0 |" in table and "latency p95 (ms)" in table
    assert document["figures"] == ["figures/cd_latency.png", "figures/track.gif"]
    assert Image.open(out / "figures" / "track.gif").n_frames == FRAMES
    sequence = read_sequence(out / document["sequence_file"])
    assert len(sequence) == FRAMES and sequence.noise_std == 0.0 and sequence.outlier_fraction == 0.05


def test_data_of_another_simulator_seed_is_refused_before_anything_runs(experiment, tmp_path):
    root, argv, _ = experiment
    argv = [a if a != str(root / "out") else str(tmp_path / "other") for a in argv]
    with pytest.raises(ValueError, match="not the simulator's .preset 'tiny', seed 1"):
        tracking.main(argv + ["--method", "nearest", "--data-seed", "1"])
    assert not (tmp_path / "other" / common.METRICS_FILE).exists()


def test_the_command_line_writes_a_ply_per_frame_and_reports_bad_frames(experiment, tmp_path, capsys):
    root, _, document = experiment
    run = root / "out" / "runs" / "ssd"
    sequence = read_sequence(root / "out" / document["sequence_file"])
    observed = list(sequence.observed)
    observed[1] = np.zeros((0, 3), np.float32)  # an empty frame
    force = sequence.force.copy()
    force[2] = [0.0, 1e3, 0.0]  # far past twice the largest training force
    bad = write_sequence(dataclasses.replace(sequence, observed=tuple(observed), force=force), tmp_path / "bad.npz")
    out = tmp_path / "meshes"
    cli_main(["track", "--run", str(run), "--object", str(sequence.object_id), "--sequence", str(bad),
              "--out", str(out)])
    captured = capsys.readouterr()
    assert "warning: frame 1: no observed point" in captured.err
    assert "warning: frame 2: |force| = 1000 N is outside the range" in captured.err
    assert "refused frames 1, 2" in captured.out
    assert [written_by_export_mesh(out / f"frame_{f:04d}.ply") for f in (0, 3)] == [True, True]
    assert not (out / "frame_0001.ply").exists()
    latencies = json.loads((out / "latencies.json").read_text())
    assert latencies["refused_frames"] == [1, 2] and len(latencies["frames"]) == FRAMES
    assert latencies["after_first_frame"]["median_s"] > 0
    cli_main(["track", "--run", str(run), "--object", str(sequence.object_id), "--sequence", str(bad),
              "--out", str(out)])  # its own files are replaced
    (out / "frame_0000.ply").write_text("a user's file")
    for arguments, message in (([], "not written by ssd_jax"), (["--object", "7"], "not --object 7"),
                               (["--out", str(run / "meshes")], "inside the run folder")):
        base = {"--run": str(run), "--object": str(sequence.object_id), "--sequence": str(bad), "--out": str(out)}
        base.update(dict(zip(arguments[::2], arguments[1::2])))
        with pytest.raises(SystemExit, match=message):
            cli_main(["track", *[item for pair in base.items() for item in pair]])
