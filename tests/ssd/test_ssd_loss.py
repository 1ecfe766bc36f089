"""Reference test of the SSD loss (the paper, Sec. III-E) on a case small enough to compute by hand.

OD's last layer is set to a zero kernel and a bias d, so OD(x) = d for every
x; Psi's last layer to a zero kernel and a bias b, so theta = b for every
shape. Each scene has one real query point (two padded rows that must be
ignored), one surface point, and its object's template one vertex v_o (a
padded row after it that must be ignored too), so every point draw picks the
same point and each term has a closed form:

    L_vec   = mean_scenes ||x + d - p*||^2
    L_CD    = mean_scenes ||v_o + d - s||^2    (both one-way terms are equal)
    L_alpha = mean(alpha^2)
    L_w     = (sum of OD's kernels^2 + sum(b^2)) / (number of kernel entries + len(b))
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssd_jax.ssd import config as ssd_config
from ssd_jax.ssd import loss as ssd_loss
from ssd_jax.ssd import model


def test_every_term_matches_its_closed_form():
    check_closed_form(dataclasses.replace(ssd_config.preset("smoke"), lambda_shape=3.0, lambda_reg=7.0))


def test_the_template_vertex_term_matches_its_closed_form():
    check_closed_form(dataclasses.replace(ssd_config.preset("smoke"), lambda_shape=3.0, lambda_reg=7.0,
                                          template_vec_weight=0.5))


def check_closed_form(config):
    """The loss of the module docstring's case under ``config``, term by term; L_tv (w_tv > 0) is
    mean_scenes ||v_o + d - q||^2 with q the scene's given closest point of its one template vertex."""
    params = model.init(jax.random.PRNGKey(1), config, num_objects=2)
    d = np.array([0.1, -0.2, 0.05], np.float32)
    b = np.linspace(-0.3, 0.4, model.theta_size(config)).astype(np.float32)
    params["od"]["output"] = {"kernel": jnp.zeros_like(params["od"]["output"]["kernel"]), "bias": jnp.asarray(d)}
    params["hyper"][-1] = {"kernel": jnp.zeros_like(params["hyper"][-1]["kernel"]), "bias": jnp.asarray(b)}

    x = np.array([[0.3, 0.1, -0.2], [-0.5, 0.4, 0.6]], np.float32)  # the one query point per scene
    p_star = np.array([[0.35, 0.0, -0.1], [-0.4, 0.2, 0.7]], np.float32)
    s = np.array([[0.0, 0.2, 0.9], [0.1, -0.3, -0.8]], np.float32)  # the one surface point
    v = np.array([[0.5, 0.0, 0.2], [-0.3, 0.6, 0.1]], np.float32)  # object o's template: the one vertex v[o]
    templates = {"vertices": np.concatenate([v[:, None], np.full((2, 1, 3), 9.0, np.float32)], 1),
                 "counts": np.array([1, 1], np.int32)}
    garbage = np.full((2, 2, 3), 9.0, np.float32)  # padded rows, never drawn
    scenes = {
        "object_id": np.array([0, 1], np.int32),
        "points": np.concatenate([x[:, None], garbage], 1),
        "closest": np.concatenate([p_star[:, None], garbage], 1),
        "num_points": np.array([1, 1], np.int32),
        "surface": np.concatenate([s[:, None], garbage], 1),
        "num_surface": np.array([1, 1], np.int32),
        "contact": np.zeros((2, 4, 3), np.float32) + np.array([0.0, 0.1, 0.5], np.float32),
        "contact_mask": np.array([[True, True, False, False]] * 2),
        "force": np.array([[1.0, 2.0, 0.0], [0.0, -1.0, 3.0]], np.float32),
    }
    q = np.array([[0.45, 0.1, 0.25], [-0.2, 0.5, 0.0]], np.float32)  # each scene's closest point of v[o]
    if config.template_vec_weight > 0:
        scenes["template_closest"] = np.concatenate([q[:, None], np.full((2, 1, 3), 9.0, np.float32)], 1)
    total, stats = ssd_loss.loss(params, config, scenes, templates, jax.random.PRNGKey(0))

    l_vec = np.mean(np.sum((x + d - p_star) ** 2, axis=1))
    l_cd = np.mean(np.sum((v + d - s) ** 2, axis=1))
    l_alpha = np.mean(np.asarray(params["alpha"]) ** 2)
    kernels = [np.asarray(layer["kernel"]) for layer in params["od"]["hidden"]]
    kernel_count = sum(k.size for k in kernels) + params["od"]["output"]["kernel"].size
    l_w = (sum(np.sum(k**2) for k in kernels) + np.sum(b**2)) / (kernel_count + b.size)
    assert float(stats["loss/vec"]) == pytest.approx(l_vec, rel=1e-5)
    assert float(stats["loss/cd"]) == pytest.approx(l_cd, rel=1e-5)
    assert float(stats["loss/alpha"]) == pytest.approx(l_alpha, rel=1e-5)
    assert float(stats["loss/w"]) == pytest.approx(l_w, rel=1e-5)
    l_tv = np.mean(np.sum((v + d - q) ** 2, axis=1)) if config.template_vec_weight > 0 else 0.0
    if config.template_vec_weight > 0:
        assert float(stats["loss/tv"]) == pytest.approx(l_tv, rel=1e-5)
    else:
        assert "loss/tv" not in stats
    shape = l_vec + l_cd + config.template_vec_weight * l_tv
    assert float(total) == pytest.approx(3.0 * shape + 7.0 * (l_alpha + l_w), rel=1e-5)
