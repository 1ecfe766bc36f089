"""Tests of SSD training on tiny analytic data: a real step, resume, input refusal, fit/reconstruct."""

import dataclasses
import functools

import jax
import numpy as np
import pytest

from ssd_jax import ssd, training
from ssd_jax.ssd.template import cylinder_template, object_templates, stacked_rows
from ssd_jax.data import DataError, Dataset
from ssd_jax.methods import ReconstructionFailure
from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import train as ssd_train
from tests.helpers import make_dataset, make_sphere_scene

SMOKE = ssd_config.preset("smoke")


def test_one_training_step_lowers_the_loss(small_dataset):
    config = dataclasses.replace(SMOKE, lr_networks=1e-3, lr_object_codes=1e-3)
    patches = ssd_train.trivial_contacts(small_dataset, config)
    data = ssd_train.scene_arrays(small_dataset, patches, config)
    template = stacked_rows(object_templates(small_dataset, config), small_dataset.num_objects)
    batch = {"scenes": data, "template": template, "index": np.arange(config.batch_size, dtype=np.int32)}
    loss_fn = jax.jit(functools.partial(ssd_train.batch_loss, config))
    state = ssd_train.fresh_state(config, small_dataset.num_objects, num_steps=10)
    key = jax.random.fold_in(state.rng, 0)
    (before, _), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(state.params, batch, key)
    optimizer = ssd_train.make_optimizer(config, num_steps=10)
    updates, _ = optimizer.update(grads, state.opt_state, state.params)
    after, stats = loss_fn(jax.tree_util.tree_map(lambda p, u: p + u, state.params, updates), batch, key)
    assert float(after) < float(before)
    assert set(stats) >= {"loss/vec", "loss/cd", "loss/alpha", "loss/w"}
    assert all(np.isfinite(float(v)) for v in stats.values())


def test_killed_run_resumes_to_the_uninterrupted_parameters(small_dataset, tmp_path, monkeypatch):
    config = dataclasses.replace(SMOKE, epochs=2, checkpoint_every=3)  # 21 scenes: 6 steps per epoch
    whole = ssd_train.train_ssd(small_dataset, tmp_path / "whole", config, progress=False)
    assert whole.steps == 12

    original = ssd_train.batch_indices

    def killed_at_step_8(step, *args):
        if step == 8:
            raise KeyboardInterrupt
        return original(step, *args)

    monkeypatch.setattr(ssd_train, "batch_indices", killed_at_step_8)
    with pytest.raises(KeyboardInterrupt):
        ssd_train.train_ssd(small_dataset, tmp_path / "split", config, progress=False)
    monkeypatch.setattr(ssd_train, "batch_indices", original)
    assert ssd_train.load_run(tmp_path / "split").steps == 6
    resumed = ssd_train.train_ssd(small_dataset, tmp_path / "split", config, progress=False)
    for a, b in zip(jax.tree_util.tree_leaves(whole.params), jax.tree_util.tree_leaves(resumed.params)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_fit_and_reconstruct_give_watertight_template_meshes(small_dataset, tmp_path):
    model = ssd.fit(small_dataset, tmp_path, preset="smoke", progress=False)
    assert model.method == "ssd" and model.epochs == SMOKE.epochs
    assert model.num_params == sum(np.size(x) for x in jax.tree_util.tree_leaves(model.params))
    template = cylinder_template(SMOKE.template_vertices)
    unknown = make_sphere_scene(7, 99, np.array([1.0, 0.0, 0.0]), np.random.default_rng(0))
    scenes = [small_dataset.nominal(0), small_dataset.deformed(1)[0], unknown]
    meshes = ssd.reconstruct(model, scenes)
    for mesh in meshes[:2]:
        assert mesh.is_watertight
        assert len(mesh.faces) == len(template.faces)
    assert isinstance(meshes[2], ReconstructionFailure) and "object 7" in meshes[2].reason
    again = ssd.fit(small_dataset, tmp_path, preset="smoke", progress=False)  # reused, not retrained
    assert again.train_seconds == pytest.approx(model.train_seconds)


def test_bad_training_sets_are_refused_naming_the_scene(tmp_path):
    with pytest.raises(DataError, match="no scenes"):
        ssd_train.train_ssd(Dataset(()), tmp_path, SMOKE, progress=False)
    rng = np.random.default_rng(0)
    still = make_sphere_scene(0, 5, np.zeros(3), rng)
    with pytest.raises(DataError, match="object 0, deformation 5.*zero force"):
        ssd_train.train_ssd(Dataset((still,)), tmp_path, SMOKE, progress=False)
    scene = make_dataset(1, 1).deformed()[0]
    with pytest.raises(DataError, match="object 0, deformation 0.*'force'.*NaN"):
        scene.replace(force=np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(DataError, match="object 0, deformation 0.*'contact' is empty"):
        scene.replace(contact=np.zeros((0, 3)))
    with pytest.raises(DataError, match="object 0, deformation 0.*'surface' is empty"):
        scene.replace(surface=np.zeros((0, 3)))
    assert not (tmp_path / training.CHECKPOINT_DIR).exists()


def test_trivial_contact_is_an_on_surface_patch_fixed_by_the_seed(small_dataset):
    patches = ssd_train.trivial_contacts(small_dataset, SMOKE)
    again = ssd_train.trivial_contacts(small_dataset, SMOKE)
    other = ssd_train.trivial_contacts(small_dataset, dataclasses.replace(SMOKE, seed=5))
    for object_id, patch in patches.items():
        nominal = small_dataset.nominal(object_id)
        assert len(patch) == 5  # the median contact size of the deformed scenes
        radius = 0.4 + 0.1 * object_id  # tests/helpers.py: nominal spheres at the origin
        np.testing.assert_allclose(np.linalg.norm(patch, axis=1), radius, rtol=1e-5)
        assert np.isin(patch, nominal.points).all()
        np.testing.assert_array_equal(patch, again[object_id])
    assert any(not np.array_equal(patches[k], other[k]) for k in patches)


def test_cosine_schedule_warms_up_linearly_then_decays_to_its_floor():
    config = dataclasses.replace(SMOKE, lr_schedule="cosine", warmup_fraction=0.1, final_lr_fraction=0.05)
    rate = ssd_train.learning_rate(2e-3, config, num_steps=100)
    values = np.array([float(rate(step)) for step in range(100)])
    np.testing.assert_allclose(values[:10], 2e-3 * np.arange(1, 11) / 10, rtol=1e-6)  # warm-up
    assert values[10] == pytest.approx(2e-3)
    # Half a cosine from the peak to 5 % of it over the remaining 90 steps.
    expected = 1e-4 + (2e-3 - 1e-4) * 0.5 * (1 + np.cos(np.pi * (np.arange(10, 100) - 10) / 90))
    np.testing.assert_allclose(values[10:], expected, rtol=1e-5)
    constant = ssd_train.learning_rate(2e-3, SMOKE, num_steps=100)
    assert float(constant(0)) == float(constant(99)) == pytest.approx(2e-3)


def test_each_epoch_visits_every_deformed_scene_once_and_each_nominal_scene_repeatedly(small_dataset):
    config = dataclasses.replace(SMOKE, nominal_repeats=3, batch_size=4)
    pool = ssd_train.epoch_pool(small_dataset, config)
    steps_per_epoch, _ = ssd_train.schedule(len(pool), config)
    visited = np.concatenate([ssd_train.batch_indices(step, pool, config) for step in range(steps_per_epoch)])
    counts = np.bincount(visited[: len(pool)], minlength=len(small_dataset))
    for index, scene in enumerate(small_dataset):
        assert counts[index] == (3 if scene.is_nominal else 1)
