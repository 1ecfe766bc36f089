"""VIRDO's state estimate: its recipe lowers its own loss, mean |SDF| at the observations."""

from __future__ import annotations

import importlib

import jax.numpy as jnp

from tests.helpers import plane_points

virdo_estimate = importlib.import_module("ssd_jax.virdo.estimate")


def test_virdo_recipe_lowers_the_mean_absolute_sdf():
    from ssd_jax.virdo import config as virdo_configs
    from ssd_jax.virdo import model as virdo_model

    config = virdo_configs.preset("smoke")
    params = virdo_model.fresh_params(config, 1)
    observed = jnp.asarray(plane_points(0.1, 256))
    start = jnp.full((config.main.contact_code_size,), 0.01)
    loss_at_start = virdo_estimate.mean_abs_sdf(params, jnp.int32(0), jnp.ones(3), observed, start)
    _, loss_after = virdo_estimate.fit_contact_code(params, jnp.int32(0), jnp.ones(3), observed, start, 60, 3e-2)
    assert float(loss_after) < float(loss_at_start)
