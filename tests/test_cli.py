"""The command line (``python -m ssd_jax``) end to end with SSD on tiny data: train, render, evaluate, refusals."""

import json

import numpy as np
import pytest
import trimesh

from ssd_jax import __main__ as cli
from ssd_jax import run_folder
from ssd_jax.ssd.template import cylinder_template
from ssd_jax.data import save
from ssd_jax.ssd import config as ssd_config
from tests.helpers import make_dataset


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli")
    data = folder / "spheres.npz"
    save(make_dataset(num_objects=2, num_deformations=3), data)
    run = folder / "run"
    cli.main(["train", "--data", str(data), "--split", "known", "--out", str(run),
              "--preset", "smoke"])
    return folder, run


def test_train_writes_a_resumable_run_marked_as_this_programs(trained_run):
    _, run = trained_run
    assert (run / "config.json").is_file() and (run / "checkpoints").is_dir()
    assert json.loads((run / cli.CLI_FILE).read_text())["split"] == "known"
    assert json.loads((run / run_folder.MARKER_FILE).read_text())["written_by"] == "ssd_jax"


def test_render_writes_a_watertight_template_mesh(trained_run):
    folder, run = trained_run
    out = folder / "shape.ply"
    cli.main(["render", "--run", str(run), "--object", "1", "--force", "0.5,1.0,0", "--out", str(out)])
    mesh = trimesh.load(out, force="mesh", process=False)
    template = cylinder_template(ssd_config.preset("smoke").template_vertices)
    assert mesh.is_watertight
    assert len(mesh.faces) == len(template.faces) and len(mesh.vertices) == len(template.vertices)


def test_render_with_a_contact_file(trained_run):
    folder, run = trained_run
    contact = folder / "contact.txt"
    np.savetxt(contact, [[0.1, 0.0, 0.4], [0.12, 0.0, 0.41]])
    out = folder / "pressed.ply"
    cli.main(["render", "--run", str(run), "--object", "0", "--force", "0,2,0", "--contact", str(contact),
              "--out", str(out)])
    assert trimesh.load(out, force="mesh", process=False).is_watertight


def test_evaluate_scores_every_test_scene(trained_run):
    _, run = trained_run
    cli.main(["evaluate", "--run", str(run), "--points", "500"])
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["nominal"]["num_scenes"] == 2 and metrics["deformed"]["num_scenes"] == 6
    assert all(entry["cd"] > 0 for entry in metrics["per_scene"])
    assert all(0.0 <= entry["fscore"]["0.01"] <= 1.0 for entry in metrics["per_scene"])


@pytest.mark.parametrize("arguments, message", [
    (["--object", "5", "--force", "0,1,0"], "object 5 has no trained code"),
    (["--object", "0", "--force", "0,1"], "three"),
    (["--object", "0", "--force", "0,nan,0"], "finite"),
])
def test_render_refuses_bad_input_naming_it(trained_run, arguments, message, capsys):
    folder, run = trained_run
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["render", "--run", str(run), *arguments, "--out", str(folder / "bad.ply")])
    assert message in str(exit_info.value) + capsys.readouterr().err
    assert not (folder / "bad.ply").exists()


def test_render_refuses_a_malformed_contact_file(trained_run):
    folder, run = trained_run
    contact = folder / "flat.txt"
    np.savetxt(contact, [[0.1, 0.0], [0.2, 0.1]])
    with pytest.raises(SystemExit, match="contact points must be a non-empty"):
        cli.main(["render", "--run", str(run), "--object", "0", "--force", "0,1,0",
                  "--contact", str(contact), "--out", str(folder / "bad.ply")])


@pytest.mark.parametrize("method", ["nearest", "virdo"])
def test_every_registered_method_trains_renders_and_evaluates(tmp_path, method):
    data = tmp_path / "spheres.npz"
    save(make_dataset(num_objects=2, num_deformations=3), data)
    run = tmp_path / "run"
    cli.main(["train", "--method", method, "--data", str(data), "--split", "known", "--out", str(run),
              "--preset", "smoke"])
    assert json.loads((run / cli.CLI_FILE).read_text())["method"] == method
    out = tmp_path / "shape.ply"
    try:
        cli.main(["render", "--run", str(run), "--object", "1", "--force", "0,0,0", "--out", str(out)])
        assert out.is_file()
    except SystemExit as refusal:  # a smoke-trained SDF may have no zero level set: said, no file
        assert method == "virdo" and "no mesh for object 1" in str(refusal) and not out.exists()
    cli.main(["evaluate", "--run", str(run), "--points", "300"])
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["method"] == method
    assert metrics["num_scenes"] == 8 and len(metrics["per_scene"]) + len(metrics["failures"]) == 8
