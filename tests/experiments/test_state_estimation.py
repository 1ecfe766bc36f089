"""``experiments.state_estimation``: a row per method and estimate strategy, on oracles whose answers are
known and on a smoke run of the real methods.

* Oracles whose estimate is the known sphere grown by OFFSET (SSD's ``template`` strategy by twice that):
  every level's Chamfer x 1e3 is at least OFFSET^2 x 1e3 and only a sampling term above it.
* A smoke run of SSD and the lookup: SSD's two strategies and the lookup's best fit are separate rows; the
  lookup's rows are its own estimates, and the anchored strategy answers with points, the template with meshes.
"""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
import trimesh

from experiments import common, report, state_estimation
from ssd_jax import methods, scoring
from ssd_jax.data import Dataset, load, partial, save, splits
from ssd_jax.methods import TrainedModel
from ssd_jax.ssd import config as ssd_configs
from tests.helpers import make_forces, make_sphere_scene

OFFSET = 0.1


class OracleEstimator:
    """A stand-in method: its estimate is the known sphere of (object, force), grown by OFFSET times the
    growth of its strategy (``strategies``; a method without them grows by OFFSET)."""

    def __init__(self, name: str, strategies: dict[str, float] | None = None):
        self.name, self.presets, self.growth = name, [], strategies
        if strategies is not None:
            self.ESTIMATE_STRATEGIES = {strategy: f"grows by {g} x OFFSET" for strategy, g in strategies.items()}

    def fit(self, train, out_dir, preset="cpu", seed=0, fresh=False, progress=True, **options):
        self.presets.append(preset)
        return self.load(out_dir)

    def load(self, run_dir):
        return TrainedModel(self.name, params={}, config=None, num_params=7, train_seconds=1.5, epochs=2,
                            out_dir=str(run_dir))

    def estimate(self, model, object_id, force, observed, **strategy):
        growth = 1.0 if self.growth is None else self.growth[strategy["strategy"]]
        mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.4 + 0.1 * object_id + growth * OFFSET)
        return mesh.apply_translation(0.05 * np.asarray(force, np.float64))


def sphere_data(path):
    rng = np.random.default_rng(0)
    scenes = []
    for obj in range(2):
        scenes.append(make_sphere_scene(obj, None, np.zeros(3), rng, num_surface=1000))
        scenes += [make_sphere_scene(obj, obj * 4 + j, f, rng, num_surface=1000)
                   for j, f in enumerate(make_forces(4, rng))]
    return save(Dataset(tuple(scenes)), path)


def test_state_estimation_experiment_scores_every_strategy_and_level(tmp_path, monkeypatch):
    data = sphere_data(tmp_path / "spheres.npz")
    oracles = {"ssd": OracleEstimator("ssd", {"anchored": 1.0, "template": 2.0}), "nearest": OracleEstimator("nearest")}
    monkeypatch.setattr(state_estimation.methods, "get", lambda name: oracles[name])
    monkeypatch.setattr(state_estimation, "SSD_TRAINING_OVERRIDES", {"template_radius": 0.3})
    out = tmp_path / "out"
    argv = ["--preset", "smoke", "--data", str(data), "--out", str(out), "--quiet"]
    document = state_estimation.main(argv + ["--method", "ssd"])
    document = state_estimation.main(argv + ["--method", "nearest"])  # keeps SSD's entry of the same run
    assert set(document["methods"]) == {"ssd", "nearest"}
    assert list(document["methods"]["ssd"]["strategies"]) == ["anchored", "template"]
    assert list(document["methods"]["nearest"]["strategies"]) == [state_estimation.UNNAMED]
    # SSD trains with the smoke preset but the experiment's template; the other methods with their preset
    assert oracles["ssd"].presets == [dataclasses.replace(ssd_configs.preset("smoke"), template_radius=0.3)]
    assert oracles["nearest"].presets == ["smoke"]
    assert document["methods"]["ssd"]["training_overrides"] == {"template_radius": 0.3}
    assert "training_overrides" not in document["methods"]["nearest"]
    assert document == json.loads((out / common.METRICS_FILE).read_text())
    for name, strategy, entry in state_estimation.table_rows(document):
        growth = 2.0 if strategy == "template" else 1.0
        assert set(entry["visibility"]) == set(partial.VISIBILITY_LEVELS)
        for level, summary in entry["visibility"].items():
            rows = [e for e in entry["per_scene"] if e["visibility"] == level]
            assert len(rows) == summary["num_scenes"] == document["num_test_scenes"] == 2
            floor = (growth * OFFSET) ** 2 * 1e3
            assert floor <= summary["cd_mean"] < 1.3 * floor
            assert summary["seconds_median"] > 0
    assert len(document["figures"]) == 2 * len(partial.VISIBILITY_LEVELS)  # the smoke preset's 2 scenes
    assert all((out / figure).exists() for figure in document["figures"])
    table = (out / common.TABLE_FILE).read_text()
    assert "occluded visibility" in table and "| SSD, anchored |" in table and "| SSD, template |" in table
    assert "- SSD, template: grows by 2.0 x OFFSET" in table
    page = report.build_report(tmp_path)
    assert "## State estimation, random split (`out`)" in page
    cd = document["methods"]["nearest"]["strategies"][state_estimation.UNNAMED]["visibility"]["occluded"]["cd_mean"]
    assert f"| Nearest scene | {cd:.4f}" in page.split("## State estimation")[1]
    with pytest.raises(common.OutputConflictError, match="--fresh"):
        state_estimation.main(argv + ["--method", "ssd", "--noise", "0.01"])


def test_a_smoke_run_reports_the_lookup_and_ssds_two_strategies_as_rows(tmp_path):
    data = sphere_data(tmp_path / "spheres.npz")
    out = tmp_path / "out"
    argv = ["--preset", "smoke", "--data", str(data), "--out", str(out), "--quiet", "--visibility", "camera"]
    state_estimation.main(argv + ["--method", "nearest"])
    document = state_estimation.main(argv + ["--method", "ssd"])
    rows = [(name, strategy) for name, strategy, _ in state_estimation.table_rows(document)]
    assert rows == [("ssd", "anchored"), ("ssd", "template"), ("nearest", "best_fit")]
    table = (out / common.TABLE_FILE).read_text()
    for label in ("SSD, anchored", "SSD, template", "Nearest scene, best_fit"):
        assert re.search(rf"\| {label} \| \d+\.\d+ ± \d+\.\d+ \(", table), label
    # each row is its method's own estimate under its strategy, scored as the harness scores it
    split = splits.make("random", load(data), num_withheld=1, seed=0)
    for name, strategy, entry in state_estimation.table_rows(document):
        module = methods.get(name)
        model = module.load(out / "runs" / name)
        for scene in split.test:
            answer = module.estimate(model, scene.object_id, scene.force, partial.observe(scene, "camera", seed=0),
                                     strategy=strategy)
            kind = trimesh.Trimesh if strategy == "template" else methods.SurfacePoints
            assert isinstance(answer, kind)
            (scored,) = [e for e in entry["per_scene"] if (e["object_id"], e["deform_id"]) == scene.key]
            assert scored["cd"] == pytest.approx(scoring.score(answer, scene, 500)["cd"], rel=1e-5)
