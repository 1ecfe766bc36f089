"""VIRDO training on tiny analytic spheres: fitted zero level set, loss per stage, run folders.

The sphere of object 0 in ``tests.helpers`` has centre 0 and radius 0.4 and
exact sdf and normals, so a fitted SDF's marching-cubes mesh is compared with
the analytic sphere, never with the code's own output.
"""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from ssd_jax import training, virdo
from ssd_jax.chamfer import chamfer_distance
from ssd_jax.data import DataError, Dataset
from ssd_jax.methods import ReconstructionFailure
from ssd_jax.virdo import model
from ssd_jax.virdo.data import pack
from ssd_jax.virdo.reconstruct import render_nominal
from ssd_jax.virdo.train import MAIN_PARTS, PRETRAIN_PARTS, RUN_FILE, main_step, pretrain_step
from tests.helpers import make_dataset, make_sphere_scene, sphere_points

SMOKE = virdo.configs.preset("smoke")
RADIUS = 0.4  # object 0's sphere in tests.helpers, centred at the origin
COMPARISON_POINTS = 8000

# Stage 1 at VIRDO's own learning rate (1e-4) and loss weights, narrow networks, every query
# point in every step. On a 32^3 grid the exact SDF |x| - 0.4 meshes to a Chamfer of ~9e-5
# against the sphere; fits of this schedule (seeds 0-3) give 1.9e-4 to 5.4e-4 with a mean vertex
# radius 0.386-0.394 and no vertex farther than 0.05 from the sphere. A mesh off by a radius
# error e has Chamfer ~e^2, so the bound 1e-3 allows a surface error of about 0.03.
SPHERE_FIT = virdo.configs.preset(
    "smoke",
    pretrain={"sdf_hidden": 32, "hyper_hidden": 16, "lr": 1e-4, "epochs": 1500,
              "points_per_step": None, "checkpoint_every": 1500, "log_every": 100},
    main={"epochs": 0},
    render={"resolution": 32},
)
CHAMFER_BOUND = 1e-3
MEAN_RADIUS_TOLERANCE = 0.03
MAX_RADIAL_ERROR = 0.1


def sphere_scene(num_surface: int, num_off: int):
    """Object 0's nominal sphere with ``num_surface`` on- and ``num_off`` off-surface points."""
    return make_sphere_scene(0, None, np.zeros(3), np.random.default_rng(0), num_surface, num_off)


def chamfer_to_sphere(mesh: trimesh.Trimesh) -> float:
    """Chamfer (mean of both one-way mean squared distances) of points sampled on the mesh's
    surface to points of the exact sphere."""
    on_mesh = trimesh.sample.sample_surface(mesh, COMPARISON_POINTS, seed=0)[0]
    on_sphere = RADIUS * sphere_points(np.random.default_rng(1), COMPARISON_POINTS)
    return float(chamfer_distance(jnp.asarray(on_mesh, jnp.float32), jnp.asarray(on_sphere)))


def copy_tree(tree):
    """Host copies of a pytree's arrays (the training step donates the state it is given)."""
    return jax.tree_util.tree_map(np.array, tree)


def any_leaf_changed(before, after) -> bool:
    """Whether any array of pytree ``after`` differs from its counterpart in ``before``."""
    leaves = zip(jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(after))
    return any(not np.array_equal(a, b) for a, b in leaves)


def run_steps(step_fn, state, batch, count: int) -> tuple[list[float], training.TrainState]:
    """``count`` steps on one batch: the loss each step saw (before its update), the final state."""
    losses = []
    for _ in range(count):
        state, stats = step_fn(state, batch)
        losses.append(float(stats["loss"]))
    return losses, state


def test_pretrained_sphere_sdf_has_its_zero_level_set_on_the_sphere(tmp_path):
    # 2,048 off-surface points put ~90 of them inside the sphere; with far fewer the interior is
    # barely constrained and the fit can grow a spurious inner surface.
    scene = sphere_scene(num_surface=256, num_off=2048)
    fitted = virdo.fit(Dataset((scene,)), tmp_path, SPHERE_FIT, progress=False)
    assert fitted.epochs == SPHERE_FIT.pretrain.epochs

    (mesh,) = virdo.reconstruct(fitted, [scene])
    assert not isinstance(mesh, ReconstructionFailure), mesh.reason
    radii = np.linalg.norm(mesh.vertices, axis=1)
    assert chamfer_to_sphere(mesh) < CHAMFER_BOUND
    assert abs(radii.mean() - RADIUS) < MEAN_RADIUS_TOLERANCE
    assert np.abs(radii - RADIUS).max() < MAX_RADIAL_ERROR

    untrained = render_nominal(model.fresh_params(SPHERE_FIT, 1), 0, SPHERE_FIT.render)
    # The fresh network's SDF is a near-constant ~1e-3: no surface at all, or a far one.
    assert (
        isinstance(untrained, ReconstructionFailure)
        or chamfer_to_sphere(untrained) > 10 * CHAMFER_BOUND
    )


def test_a_pretrain_step_lowers_the_loss():
    config = virdo.configs.preset("smoke", pretrain={"points_per_step": None})  # one loss a step
    params = model.fresh_params(config, num_objects=1)
    step_fn, optimizer = pretrain_step(config)
    initial = copy_tree({k: params[k] for k in PRETRAIN_PARTS})
    state = training.create_state(jax.tree_util.tree_map(jnp.asarray, initial), optimizer, seed=0)
    batch = {"data": pack([sphere_scene(num_surface=32, num_off=32)]), "index": jnp.int32(0)}

    losses, state = run_steps(step_fn, state, batch, count=2)
    assert all(np.isfinite(losses))
    assert losses[1] < losses[0]
    for part in PRETRAIN_PARTS:
        assert any_leaf_changed(initial[part], state.params[part]), part


def test_a_main_step_lowers_the_loss_of_the_force_and_deformation_nets():
    """Stage 2 trains the MAIN_PARTS; the shape net (a fresh one) is frozen data of the step."""
    config = virdo.configs.preset("smoke", main={"points_per_step": None})
    params = model.fresh_params(config, num_objects=1)
    rng = np.random.default_rng(0)
    nominal = make_sphere_scene(0, None, np.zeros(3), rng, num_surface=32, num_off=32)
    deformed = make_sphere_scene(0, 0, np.array([0.0, 2.0, 0.0]), rng, num_surface=32, num_off=32)
    step_fn, optimizer = main_step(config)
    initial = copy_tree({k: params[k] for k in MAIN_PARTS})
    state = training.create_state(jax.tree_util.tree_map(jnp.asarray, initial), optimizer, seed=1)
    batch = {
        "data": pack([deformed], [0]),
        "nominal": pack([nominal]),
        "frozen": {k: params[k] for k in PRETRAIN_PARTS},
        "index": jnp.int32(0),
    }

    losses, state = run_steps(step_fn, state, batch, count=2)
    assert all(np.isfinite(losses))
    assert losses[1] < losses[0]
    for part in MAIN_PARTS:  # the gradient reaches the force encoder through the deformation net
        assert any_leaf_changed(initial[part], state.params[part]), part


def test_fit_writes_both_stages_a_refit_reuses_them_and_load_reads_them_back(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=2)
    fitted = virdo.fit(dataset, tmp_path, "smoke", progress=False)
    stages = ("pretrain", "main")
    for stage in stages:
        assert (tmp_path / stage / training.CONFIG_FILE).exists()
        assert (tmp_path / stage / training.CHECKPOINT_DIR).is_dir()
    summary = json.loads((tmp_path / RUN_FILE).read_text())
    assert summary["pretrain_epochs"] == SMOKE.pretrain.epochs
    assert summary["main_epochs"] == SMOKE.main.epochs
    assert summary["object_ids"] == [0, 1] and summary["config"]["preset"] == "smoke"
    assert fitted.epochs == SMOKE.epochs
    assert fitted.num_params == model.parameter_counts(SMOKE, 2)["total"]
    logs = {stage: (tmp_path / stage / training.LOG_FILE).read_text() for stage in stages}
    # one line per epoch: 2 nominal scenes per pretraining epoch, 4 deformed per main epoch
    assert [json.loads(line)["step"] for line in logs["pretrain"].splitlines()] == [2, 4]
    assert [json.loads(line)["step"] for line in logs["main"].splitlines()] == [4]

    again = virdo.fit(dataset, tmp_path, "smoke", progress=False)
    assert again.train_seconds == fitted.train_seconds
    for stage, log in logs.items():
        assert (tmp_path / stage / training.LOG_FILE).read_text() == log, stage
    assert not any_leaf_changed(fitted.params, again.params)

    loaded = virdo.load(tmp_path)
    assert loaded.config == fitted.config
    assert (loaded.epochs, loaded.num_params, loaded.train_seconds) == (
        fitted.epochs, fitted.num_params, fitted.train_seconds)
    assert loaded.extras == fitted.extras
    assert not any_leaf_changed(fitted.params, loaded.params)


def test_a_pretraining_run_is_reused_when_only_main_stage_settings_change(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=2)
    fitted = virdo.fit(dataset, tmp_path, SMOKE, progress=False)
    pretrain_log = (tmp_path / "pretrain" / training.LOG_FILE).read_text()
    shutil.rmtree(tmp_path / "main")

    longer_main = virdo.configs.preset("smoke", main={"epochs": 2, "lr": 1e-4},
                                       render={"resolution": 16})
    again = virdo.fit(dataset, tmp_path, longer_main, progress=False)
    assert (tmp_path / "pretrain" / training.LOG_FILE).read_text() == pretrain_log
    for part in PRETRAIN_PARTS:
        assert not any_leaf_changed(fitted.params[part], again.params[part]), part
    main_log = (tmp_path / "main" / training.LOG_FILE).read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in main_log] == [1, 2]

    other_weight = virdo.configs.preset("smoke", pretrain={"k_sdf": 1.0}, main={"epochs": 2})
    with pytest.raises(training.RunMismatchError, match="k_sdf"):
        virdo.fit(dataset, tmp_path, other_weight, progress=False)
    with pytest.raises(training.RunMismatchError, match="seed"):
        virdo.fit(dataset, tmp_path, "smoke", seed=1, progress=False)


def test_every_trained_object_needs_its_nominal_scene(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=1)
    without = dataset.select(lambda s: not (s.object_id == 1 and s.is_nominal))
    with pytest.raises(DataError, match="object 1 .* no nominal scene"):
        virdo.fit(without, tmp_path, "smoke", progress=False)


def test_load_refuses_an_unfinished_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a finished VIRDO run"):
        virdo.load(tmp_path)
