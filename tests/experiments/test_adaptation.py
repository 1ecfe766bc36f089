"""New objects without retraining, as the harness runs them: ``object_gen --adapt`` with hand-set SSD and
VIRDO models whose adapted answers are known, and the refusals of scenes that are not one new object."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from experiments import adaptation, common, object_gen, report
from ssd_jax import methods
from ssd_jax.data import DataError, Dataset, save
from ssd_jax.ssd.adapt import AdaptConfig, adapt
from ssd_jax.virdo.adapt import adapt as virdo_adapt
from tests.helpers import plane_scene
from tests.ssd.test_ssd_estimate import plane_ssd
from tests.virdo.test_adapt import plane_virdo
from tests.virdo.test_reconstruct import octahedron_model


@pytest.mark.parametrize("adapt_fn, trained", [(adapt, plane_ssd), (virdo_adapt, plane_virdo)],
                         ids=["ssd", "virdo"])
@pytest.mark.parametrize("scenes, message", [
    ((plane_scene(0, None, 0.1),), "already has a trained code"),
    ((plane_scene(1, 3, 0.1),), "nominal scene first"),
    ((plane_scene(1, None, 0.1), plane_scene(2, 3, 0.1)), "must be object 1's"),
])
def test_adapt_refuses_scenes_that_are_not_a_new_object(adapt_fn, trained, scenes, message):
    with pytest.raises(DataError, match=message):
        adapt_fn(trained(), scenes[0], scenes[1:])


class HandSetMethod:
    """A method whose fit returns a hand-set planar model (object 0 trained); the rest is its own."""

    def __init__(self, module, trained):
        self.module, self.trained = module, trained

    def fit(self, train, out_dir, preset="cpu", seed=0, fresh=False, progress=True, **options):
        assert {s.object_id for s in train} == {0}  # the base run never sees the target
        return self.trained()

    def reconstruct(self, model, scenes):
        return self.module.reconstruct(model, scenes)


def planes_data(path):
    """Objects 0 and 1 as the planes z = 0.1 and z = 0.25, each nominal and with 4 deformations."""
    scenes = [plane_scene(obj, None, height) for obj, height in ((0, 0.1), (1, 0.25))]
    scenes += [plane_scene(obj, obj * 10 + j, height) for obj, height in ((0, 0.1), (1, 0.25)) for j in range(4)]
    return scenes, save(Dataset(tuple(scenes)), path)


def test_object_gen_adapt_fits_the_target_without_retraining(tmp_path, monkeypatch):
    scenes, data = planes_data(tmp_path / "planes.npz")
    plane = HandSetMethod(methods.get("ssd"), lambda: plane_ssd(height_from="object code"))
    monkeypatch.setattr(adaptation.methods, "get", lambda name: plane)
    # fewer and shorter candidates than the experiment's, of each kind: the code alone, every
    # parameter, the force encoder frozen, the code and the networks at once
    monkeypatch.setattr(adaptation, "CANDIDATES", (
        AdaptConfig(), AdaptConfig(finetune_steps=20, finetune_lr=1e-5),
        AdaptConfig(finetune_steps=20, finetune_lr=1e-4, finetune_parts=adaptation.NO_FORCE_ENCODER),
        AdaptConfig(code_steps=0, finetune_steps=300, finetune_lr=1e-6, finetune_code_lr=1e-2)))
    out = tmp_path / "k2"
    (document,) = object_gen.main(["--k", "2", "--target", "1", "--adapt", "--preset", "smoke", "--data", str(data),
                                   "--out", str(out), "--quiet"])
    assert document == json.loads((out / common.METRICS_FILE).read_text())  # --out, exactly
    entry = document["methods"]["ssd"]
    assert entry["num_scenes"] == document["num_test_scenes"] == 2 and entry["num_failures"] == 0
    # the disc it renders on z = 0.25 against the square test surfaces; a plane 0.05 off would add 2.5 alone,
    # the base object's height (0.1) 22.5
    assert entry["cd_mean"] < 0.05**2 * 1e3
    validation = document["adaptation"]["validation"]  # chosen on the last deformed training scene
    tested = {s.label for s in scenes if (s.object_id, s.deform_id) in
              {(e["object_id"], e["deform_id"]) for e in entry["per_scene"]}}
    target_deformed = {s.label for s in scenes if s.object_id == 1 and not s.is_nominal}
    assert validation["held_out"] in target_deformed - tested  # a training scene, never a test one
    assert len(validation["candidates"]) == len(adaptation.CANDIDATES)
    assert all(candidate["seconds"] > 0 for candidate in validation["candidates"])
    best = min(validation["candidates"], key=lambda c: c["validation_cd"])
    assert document["adaptation"]["adapt_config"] == best["config"]
    assert document["adaptation"]["retraining"] is None  # no retrained run of the split in --out
    assert "not run" in (out / common.TABLE_FILE).read_text()
    row = next(line for line in report.build_report(tmp_path).splitlines() if line.startswith("| SSD | 1 | 2 |"))
    cells = [cell.strip() for cell in row.split("|")]
    chosen = document["adaptation"]["adapt_config"]
    parts = {("alpha", "force", "hyper", "od"): "",
             ("alpha", "hyper", "od"): " (every parameter but the force encoder)"}
    if not chosen["finetune_steps"]:
        fitted = "code only"
    elif chosen["finetune_code_lr"] is not None:
        fitted = (f"code and networks, {chosen['finetune_steps']} joint steps at {chosen['finetune_lr']:g} "
                  f"(code at {chosen['finetune_code_lr']:g})")
    else:
        fitted = (f"code, then {chosen['finetune_steps']} fine-tuning steps at {chosen['finetune_lr']:g}"
                  f"{parts[tuple(chosen['finetune_parts'])]}")
    assert cells[4] == fitted and cells[5].startswith(f"{entry['cd_mean']:.4g}") and "not run" in row


def octahedron_virdo():
    """The hand-set VIRDO of tests/virdo/test_reconstruct.py (an octahedron, whatever the code; shifted
    under any force) with object 0 trained: every scene it reconstructs is a closed mesh."""
    return dataclasses.replace(octahedron_model(), extras={"trained_objects": frozenset({0})})


def test_object_gen_adapt_fits_virdos_code_beside_ssds(tmp_path, monkeypatch):
    _, data = planes_data(tmp_path / "planes.npz")
    octahedron = HandSetMethod(methods.get("virdo"), octahedron_virdo)
    monkeypatch.setattr(adaptation.methods, "get", lambda name: octahedron)
    (document,) = object_gen.main(["--k", "2", "--target", "1", "--adapt", "--method", "virdo", "--preset", "smoke",
                                   "--data", str(data), "--out", str(tmp_path / "k2"), "--quiet"])
    assert document == json.loads((tmp_path / "k2" / common.METRICS_FILE).read_text())  # --out, exactly
    assert list(document["methods"]) == ["virdo"] and not (tmp_path / "k2_adapt_virdo").exists()
    entry = document["methods"]["virdo"]
    assert entry["num_scenes"] == document["num_test_scenes"] == 2 and entry["num_failures"] == 0
    facts = document["adaptation"]
    assert facts["adapt_config"] == {"code_steps": 300, "code_lr": 0.01, "seed": 0}  # the code alone
    assert facts["validation"]["candidates"] == [] and facts["retraining"] is None
    assert entry["run_dir"] == str(Path("..") / "adapt_base_target1" / "runs" / "virdo")
    row = next(line for line in report.build_report(tmp_path).splitlines() if line.startswith("| VIRDO | 1 | 2 |"))
    assert "| code only |" in row and "`k2`" in row


def test_object_gen_adapt_refuses_the_lookup():
    with pytest.raises(SystemExit):
        object_gen.main(["--k", "2", "--adapt", "--method", "nearest", "--preset", "smoke"])
