"""The lookup's rule is chosen on validation scenes carved from each split's training set, never on test
scenes: ``python -m experiments.tune --method nearest`` on sphere scenes, checked against a brute-force
recomputation of every rule's validation score."""

from __future__ import annotations

import json
import types

import pytest

from experiments import common, force_gen, tune
from ssd_jax import scoring
from ssd_jax.data import load, save, splits
from ssd_jax.data.kept_surface import kept_surface
from ssd_jax.methods import SurfacePoints
from ssd_jax.nearest import configs
from tests.helpers import make_dataset
from tests.test_retrieval import brute_force_row


def test_every_rule_is_scored_on_validation_scenes_and_the_best_is_chosen(tmp_path, monkeypatch):
    data = save(make_dataset(num_objects=2, num_deformations=6), tmp_path / "spheres.npz")
    argv = ["--method", "nearest", "--preset", "smoke", "--data", str(data), "--out", str(tmp_path), "--quiet"]
    document = tune.main(argv)
    assert document == json.loads((tmp_path / "nearest" / tune.NEAREST_FILE).read_text())
    assert len(document["rules"]) == len(tune.nearest_rules()) == 2 * 2 * len(tune.CONTACT_WEIGHTS)
    assert document["chosen"] == min(document["rules"], key=lambda row: row["geometric_mean"])
    assert "| geometric mean |" in (tmp_path / "nearest" / "validation.md").read_text()
    dataset, config = load(data), configs.preset("smoke")
    settings = types.SimpleNamespace(preset=common.EXPERIMENT_PRESETS["smoke"], seed=0)
    chamfer = scoring.chamfer_x1e3
    for name in force_gen.SPLITS:
        scored = []
        monkeypatch.setattr(scoring, "chamfer_x1e3", lambda answer, scene, *a: scored.append(scene.key)
                            or chamfer(answer, scene, *a))
        alone = tune.main(argv + ["--split", name, "--out", str(tmp_path / name)])
        options = force_gen.split_options(name, settings)
        split = splits.make(name, dataset, **options)
        carved = splits.validation(name, split.train, **{**options, "num_withheld": 1})
        assert scored and not {s.key for s in split.test} & set(scored)  # no test scene is ever scored
        assert alone["splits"][name]["num_validation_scenes"] == len(carved.test)
        kept = {s.key: s for s in carved.train}
        for row, both in zip(alone["rules"], document["rules"]):
            assert row["validation_cd"][name] == both["validation_cd"][name]
        for row in alone["rules"][:: len(tune.CONTACT_WEIGHTS) - 1]:  # a few rules of each kind, by brute force
            rule = tune.FeatureRule(**row["rule"])
            expected = 0.0
            for scene in carved.test:
                points, normals = kept_surface(kept[brute_force_row(carved.train, scene, rule)],
                                               config.surface_points, config.seed)
                expected += chamfer(SurfacePoints(points, normals), scene, 500) / len(carved.test)
            assert row["validation_cd"][name] == pytest.approx(expected, rel=1e-9)
