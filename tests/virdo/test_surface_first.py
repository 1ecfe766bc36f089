"""The surface-first layout of whole-scene steps: the same rows, the same losses and gradients.

Scenes whose on- and off-surface rows are interleaved (shuffled sphere scenes
of ``tests.helpers``) are laid out by ``surface_first``; the layout must keep
every real row, put each on-surface row before ``surface_rows``, and leave
both VIRDO losses and their gradients as they are on the rows as packed (whose
terms ``tests.virdo.test_loss`` checks against closed forms).
"""

import dataclasses

import jax
import numpy as np
import pytest

from ssd_jax import virdo
from ssd_jax.virdo import model
from ssd_jax.virdo.data import pack, scene_batch, surface_first
from ssd_jax.virdo.loss import main_loss, pretrain_loss
from ssd_jax.virdo.train import MAIN_PARTS, PRETRAIN_PARTS, step_rows
from tests.helpers import make_sphere_scene

CONFIG = virdo.configs.preset("smoke", pretrain={"points_per_step": None},
                              main={"points_per_step": None})


def shuffled(scene, seed: int):
    """The scene with its query rows in a random order (on- and off-surface rows interleaved)."""
    order = np.random.default_rng(seed).permutation(len(scene.points))
    return dataclasses.replace(scene, points=scene.points[order], sdf=scene.sdf[order],
                               normals=scene.normals[order], closest=scene.closest[order])


def scenes():
    """(nominal scenes of objects 0 and 1, deformed scenes of both): on-surface counts 24 and 40."""
    rng = np.random.default_rng(0)
    nominal = [shuffled(make_sphere_scene(k, None, np.zeros(3), rng, num_surface=n, num_off=30), k)
               for k, n in ((0, 24), (1, 40))]
    deformed = [shuffled(make_sphere_scene(k, k, np.array([0.0, 2.0, 1.0]), rng, num_surface=n,
                                           num_off=50 - n), 10 + k)
                for k, n in ((0, 40), (1, 24))]
    return nominal, deformed


def rows_of(packed, scene: int) -> set:
    """The real rows of one packed scene as a set of (point, sdf, normal) tuples."""
    mask = np.asarray(packed.mask[scene])
    values = np.concatenate([np.asarray(packed.points[scene]), np.asarray(packed.sdf[scene])[:, None],
                             np.asarray(packed.normals[scene])], axis=1)[mask]
    return {tuple(row) for row in values}


@pytest.mark.parametrize("multiple", [1, 4])
def test_surface_first_keeps_every_row_and_puts_the_surface_rows_first(multiple):
    _, deformed = scenes()
    packed = pack(deformed, [0, 1])
    laid_out = surface_first(packed, multiple)
    assert laid_out.surface_rows == -(-40 // multiple) * multiple
    assert laid_out.points.shape[1] % multiple == 0 and laid_out.points.shape[1] >= packed.points.shape[1] == 50
    for scene in range(2):
        assert rows_of(laid_out, scene) == rows_of(packed, scene)
        on = np.asarray(laid_out.mask[scene]) & (np.asarray(laid_out.sdf[scene]) == 0.0)
        assert not on[laid_out.surface_rows:].any()
        assert on.sum() == (40, 24)[scene]
    assert np.array_equal(laid_out.count, packed.count)


def losses_and_gradients(nominal_packed, deformed_packed, params):
    key = jax.random.PRNGKey(0)
    frozen = {k: params[k] for k in PRETRAIN_PARTS}
    trainable = {k: params[k] for k in MAIN_PARTS}
    shape = scene_batch(nominal_packed, None, np.int32(1), key, None)
    scene = scene_batch(deformed_packed, nominal_packed, np.int32(0), key, None)
    pre = jax.jit(jax.value_and_grad(lambda t: pretrain_loss(t, {}, shape, CONFIG)[0]))(frozen)
    main = jax.jit(jax.value_and_grad(lambda t: main_loss(t, frozen, scene, CONFIG), has_aux=True))(trainable)
    (main_value, stats), main_grad = main
    return pre, (main_value, main_grad), stats, scene


def test_both_losses_and_their_gradients_are_those_of_the_rows_as_packed():
    nominal, deformed = scenes()
    params = model.fresh_params(CONFIG, num_objects=2)
    plain = losses_and_gradients(pack(nominal), pack(deformed, [0, 1]), params)
    laid_out = losses_and_gradients(step_rows(pack(nominal), None, None),
                                    step_rows(pack(deformed, [0, 1]), None, None), params)
    assert plain[3].surface_rows is None and laid_out[3].surface_rows == 40
    assert laid_out[3].nominal_points.shape[0] == 40  # the nominal target: its surface rows only
    for name, value in plain[2].items():
        assert float(laid_out[2][name]) == pytest.approx(float(value), rel=1e-5), name
    for (plain_loss, plain_grad), (loss, grad) in zip(plain[:2], laid_out[:2]):
        assert float(loss) == pytest.approx(float(plain_loss), rel=1e-5)
        for a, b in zip(jax.tree_util.tree_leaves(plain_grad), jax.tree_util.tree_leaves(grad)):
            np.testing.assert_allclose(b, a, rtol=2e-4, atol=1e-6 * float(np.max(np.abs(a))) + 1e-12)


def test_a_step_that_draws_points_keeps_the_rows_as_packed():
    _, deformed = scenes()
    packed = pack(deformed, [0, 1])
    assert step_rows(packed, None, 16) is packed
    batch = scene_batch(step_rows(packed, None, None), None, np.int32(0), jax.random.PRNGKey(0), 16)
    assert batch.surface_rows is None and batch.rows_with_surface == 16
