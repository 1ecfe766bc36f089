"""VIRDO parameters set by hand: an exactly linear SDF, an exactly affine displacement, fixed codes.

A hyper-network head whose output kernel is zero outputs its output bias
whatever the code, so setting that bias to a flattened tensor makes the
generated main net exactly that tensor. With it:

    plane_sdf_layers(n, c)       3 -> 6 -> 1 ReLU net equal to n.x - c everywhere
                                 (relu(n.x - c) - relu(c - n.x); four units unused)
    octahedron_sdf_layers(r)     3 -> 6 -> 1 ReLU net equal to |x|_1 - r everywhere
                                 (relu(x) + relu(-x) summed over the axes, minus r)
    affine_layers(A, t)          3 -> 6 -> 3 ReLU net equal to A x + t everywhere
                                 (A relu(x) - A relu(-x) + t)
    handmade_params(...)         a whole parameter pytree for CONFIG with those
                                 nets and a force encoder whose contact code is
                                 ``contact_code`` and whose force code is
                                 [contact_code, force] @ K + b
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ssd_jax.virdo import config as configs
from ssd_jax.virdo import model

CONFIG = configs.preset(
    "smoke",
    pretrain={"sdf_hidden": 6, "sdf_hidden_layers": 0, "hyper_hidden": 4},
    main={"deform_hidden": 6, "deform_hidden_layers": 0, "hyper_hidden": 4},
)


def plane_sdf_layers(normal: np.ndarray, offset: float) -> list[dict]:
    """Layers of a 3 -> 6 -> 1 ReLU net computing normal . x - offset."""
    normal = np.asarray(normal, np.float64)
    kernel = np.zeros((3, 6))
    kernel[:, 0], kernel[:, 1] = normal, -normal
    return [
        {"kernel": kernel, "bias": np.array([-offset, offset, 0.0, 0.0, 0.0, 0.0])},
        {"kernel": np.array([[1.0], [-1.0], [0.0], [0.0], [0.0], [0.0]]), "bias": np.zeros(1)},
    ]


def octahedron_sdf_layers(radius: float) -> list[dict]:
    """Layers of a 3 -> 6 -> 1 ReLU net computing |x|_1 - radius (a solid octahedron)."""
    eye = np.eye(3)
    return [
        {"kernel": np.concatenate([eye, -eye], 1), "bias": np.zeros(6)},
        {"kernel": np.ones((6, 1)), "bias": np.array([-radius])},
    ]


def affine_layers(matrix: np.ndarray, shift: np.ndarray) -> list[dict]:
    """Layers of a 3 -> 6 -> 3 ReLU net computing matrix @ x + shift."""
    eye = np.eye(3)
    return [
        {"kernel": np.concatenate([eye, -eye], 1), "bias": np.zeros(6)},
        {"kernel": np.concatenate([matrix.T, -matrix.T], 0), "bias": np.asarray(shift, np.float64)},
    ]


def fixed_hyper(hyper: list[dict], layers: list[dict]) -> list[dict]:
    """``hyper`` with each head's output kernel zeroed and output bias set to its layer's tensor."""
    fixed = []
    for heads, layer in zip(hyper, layers, strict=True):
        fixed.append({
            name: {"hidden": heads[name]["hidden"],
                   "output": {"kernel": jnp.zeros_like(heads[name]["output"]["kernel"]),
                              "bias": jnp.asarray(np.reshape(layer[name], -1), jnp.float32)}}
            for name in ("kernel", "bias")
        })
    return fixed


def handmade_params(object_codes: np.ndarray, object_layers: list[dict], deform_layers: list[dict],
                    contact_code: np.ndarray, force_kernel: np.ndarray,
                    force_bias: np.ndarray) -> dict:
    """A CONFIG parameter pytree with the given codes, main nets and force encoder heads."""
    params = model.fresh_params(CONFIG, len(object_codes))
    force_net = dict(params["force_net"])
    force_net["contact_code"] = {
        "kernel": jnp.zeros_like(force_net["contact_code"]["kernel"]),
        "bias": jnp.asarray(contact_code, jnp.float32),  # relu(bias) = bias for bias >= 0
    }
    force_net["force_code"] = {"kernel": jnp.asarray(force_kernel, jnp.float32),
                               "bias": jnp.asarray(force_bias, jnp.float32)}
    return {
        "object_codes": jnp.asarray(object_codes, jnp.float32),
        "object_net": fixed_hyper(params["object_net"], object_layers),
        "deform_net": fixed_hyper(params["deform_net"], deform_layers),
        "force_net": force_net,
    }
