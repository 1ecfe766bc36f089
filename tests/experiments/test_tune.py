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


def test_the_seed_summary_averages_each_setting_over_its_seeds():
    def row(name, seed, validation, train):
        summary = lambda cd: {"cd_mean": cd, "fscore": {"0.01": {"mean": 0.5}}, "normal_consistency": {"mean": 0.9}}  # noqa: E731
        return {"name": name, "seed": seed, "validation": summary(validation), "deformed_train": summary(train),
                "nominal_train": summary(train)}

    rows = [row("base", 0, 0.1, 0.06), row("base s1", 1, 0.3, 0.08), row("alone", 0, 9.0, 9.0)]
    text = tune.seed_summary(rows)
    assert "| base | 0, 1 | 0.2 ± 0.1 |" in text  # mean and population std of 0.1 and 0.3
    assert "| 0.07 ± 0.01 |" in text and "alone" not in text  # a setting of one seed is left out
    assert tune.seed_summary([rows[2]]) == ""
