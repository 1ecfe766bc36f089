"""The tuning entry point trains on a split's training set minus validation scenes, never on test scenes."""

import json

from experiments import tune
from ssd_jax.data import load, splits
from ssd_jax.sim import default_dataset_path


def test_a_setting_is_scored_on_validation_scenes_carved_from_the_training_set(tmp_path, monkeypatch):
    monkeypatch.setenv("SSD_JAX_CACHE", str(tmp_path / "cache"))
    argv = ["--split", "highest", "--preset", "smoke", "--quiet", "--out", str(tmp_path / "tune"),
            "--set", "epochs=2", "--set", "lr_networks=0.001", "--name", "short"]
    row = tune.main(argv)
    dataset = load(default_dataset_path("tiny"))
    split = splits.make("highest", dataset, num_withheld=1)
    carved = splits.validation("highest", split.train, num_withheld=1)
    assert row["num_validation_scenes"] == len(carved.test) == len(dataset.object_ids)
    assert row["num_train_scenes"] == len(carved.train) == len(split.train) - len(carved.test)
    assert row["epochs"] == 2 and row["overrides"] == {"epochs": 2, "lr_networks": 0.001}
    assert row["validation"]["num_scenes"] == len(carved.test) and row["validation"]["cd_mean"] > 0
    assert row["nominal_train"]["num_scenes"] == len(dataset.object_ids)
    assert row["deformed_train"]["num_scenes"] == len(carved.train) - len(dataset.object_ids)
    assert row["provenance"]["code_fingerprint"]
    logged = [json.loads(line) for line in (tmp_path / "tune" / "highest" / "ablation.jsonl").read_text().splitlines()]
    assert logged == [row]
    assert "| short | 0 | 2 |" in (tmp_path / "tune" / "highest" / "ablation.md").read_text()
