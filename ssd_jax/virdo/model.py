"""VIRDO's networks: object SDF hyper-network, deformation hyper-network, force encoder.

Facts of VIRDO's public code (DESIGN.md, "The VIRDO baseline"):

* Object SDF. A ReLU main net 3 -> 256 -> 256 -> 256 -> 1 (linear output)
  whose every weight and bias is the output of its own hyper-network head
  Linear(6 -> 256) + ReLU -> Linear(256 -> numel), fed the object code.
* Deformation. The same construction for a main net 3 -> 256 -> 256 -> 3
  giving a displacement d(x), with hyper-input [force code (12), object
  code (6)]. The deformed SDF is f_obj(x + d(x)).
* Force encoder. PointNet over the contact points: an STN3d predicts a 3x3
  transform (3 -> 64 -> 128 -> 1024 per point, max pool, 1024 -> 512 -> 256
  -> 9, plus the identity); the transformed points go through 3 -> 64 -> 128
  -> 64 per point (ReLU but after the last), mean pool, Linear(64 -> 4) +
  ReLU = the contact code; Linear([contact code, reaction force] 7 -> 12) =
  the force code. This is VIRDO's own encoder, kept here as part of the
  baseline.

Initialisation follows VIRDO: a head's first layer is Kaiming normal (fan
in, ReLU) with PyTorch's default bias; its last layer is Kaiming normal / 100,
with bias U(+-1/fan_in of the main-net layer) for a generated weight and
U(+-1/256) for a generated bias; PointNet layers use PyTorch's default
U(+-1/sqrt(fan_in)). Object codes start N(0, 0.1^2).

Layout. A main net's parameters are the pytree of the Flax module ``ReluMLP``,
``{'Dense_i': {'kernel': (fan_in, fan_out), 'bias': (fan_out,)}}``; a
hyper-network returns exactly that pytree, so ``ReluMLP.apply`` runs the main
net on generated weights. The whole model is one parameter pytree:

    {'object_codes': (num_objects, 6),
     'object_net':   object SDF hyper-network,
     'deform_net':   deformation hyper-network,
     'force_net':    force encoder}
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ssd_jax.virdo.config import VirdoConfig

Params = Any
PARTS = ("object_codes", "object_net", "deform_net", "force_net")


class ReluMLP(nn.Module):
    """Main ("hypo") network: Dense layers with ReLU between them, linear output.

    ``features`` are the output widths; inputs (..., in) -> (..., features[-1]).
    """

    features: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, width in enumerate(self.features):
            x = nn.Dense(width, name=f"Dense_{i}")(x)
            if i < len(self.features) - 1:
                x = nn.relu(x)
        return x


def main_net_shapes(in_features: int, features: Sequence[int]) -> dict[str, dict[str, tuple]]:
    """The pytree of shapes of ``ReluMLP(features)`` on ``in_features`` inputs."""
    shapes = {}
    fan_in = in_features
    for i, width in enumerate(features):
        shapes[f"Dense_{i}"] = {"kernel": (fan_in, width), "bias": (width,)}
        fan_in = width
    return shapes


class HyperHead(nn.Module):
    """One hyper-network head: code -> one main-net parameter, flattened.

    Linear(in -> hidden) + ReLU -> Linear(hidden -> numel); submodules
    ``hidden`` and ``output``.
    """

    numel: int
    hidden: int

    @nn.compact
    def __call__(self, code: jax.Array) -> jax.Array:
        hidden = nn.relu(nn.Dense(self.hidden, name="hidden")(code))
        return nn.Dense(self.numel, name="output")(hidden)


class HyperNetwork(nn.Module):
    """Generates every parameter of a ``ReluMLP`` from a code, one head per parameter.

    ``__call__(code: (in_features,))`` returns the main net's parameter pytree
    (``main_net_shapes(main_in, main_features)``), float32.
    """

    main_in: int
    main_features: Sequence[int]
    hidden: int

    @nn.compact
    def __call__(self, code: jax.Array) -> dict:
        generated = {}
        for layer, shapes in main_net_shapes(self.main_in, self.main_features).items():
            generated[layer] = {}
            for name, shape in shapes.items():
                head = HyperHead(math.prod(shape), self.hidden, name=head_name(layer, name))
                generated[layer][name] = head(code).reshape(shape)
        return generated


def head_name(layer: str, param: str) -> str:
    """Name of the head that generates ``param`` ('kernel'/'bias') of main-net ``layer``."""
    return f"{layer}_{param}"


def _masked_max(values: jax.Array, mask: jax.Array) -> jax.Array:
    """(n, f), (n,) bool -> (f,) max over real rows."""
    return jnp.max(jnp.where(mask[:, None], values, -jnp.inf), axis=0)


def _masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """(n, f), (n,) bool -> (f,) mean over real rows."""
    weights = mask.astype(values.dtype)[:, None]
    return jnp.sum(values * weights, axis=0) / jnp.maximum(jnp.sum(weights), 1.0)


class STN3d(nn.Module):
    """PointNet's spatial transformer: (n, 3) points, (n,) mask -> (3, 3) transform."""

    @nn.compact
    def __call__(self, points: jax.Array, mask: jax.Array) -> jax.Array:
        x = points
        for width in (64, 128, 1024):
            x = nn.relu(nn.Dense(width)(x))
        x = _masked_max(x, mask)
        x = nn.relu(nn.Dense(512)(x))
        x = nn.relu(nn.Dense(256)(x))
        x = nn.Dense(9)(x)
        return x.reshape(3, 3) + jnp.eye(3, dtype=x.dtype)


class ForceEncoder(nn.Module):
    """VIRDO's force module: contact points and reaction force -> force code.

    ``__call__(contact: (C, 3), contact_mask: (C,) bool, force: (3,))`` returns
    ``(force_code: (force_code_size,), contact_code: (contact_code_size,))``.
    A scene without contact points (a nominal one) has no force code.
    """

    contact_code_size: int
    force_code_size: int

    @nn.compact
    def __call__(self, contact: jax.Array, contact_mask: jax.Array, force: jax.Array):
        transform = STN3d(name="stn")(contact, contact_mask)
        x = contact @ transform
        x = nn.relu(nn.Dense(64)(x))
        x = nn.relu(nn.Dense(128)(x))
        x = nn.Dense(64)(x)
        pooled = _masked_mean(x, contact_mask)
        contact_code = nn.relu(nn.Dense(self.contact_code_size, name="contact")(pooled))
        joined = jnp.concatenate([contact_code, force.astype(contact_code.dtype)])
        force_code = nn.Dense(self.force_code_size, name="force")(joined)
        return force_code, contact_code


@dataclasses.dataclass(frozen=True)
class VirdoNetworks:
    """The modules of one VIRDO model, built from a config; pure functions over its params."""

    config: VirdoConfig

    @property
    def sdf_features(self) -> tuple[int, ...]:
        c = self.config
        return (c.sdf_hidden,) * (c.sdf_hidden_layers + 1) + (1,)

    @property
    def deform_features(self) -> tuple[int, ...]:
        c = self.config
        return (c.deform_hidden,) * (c.deform_hidden_layers + 1) + (3,)

    @property
    def sdf_mlp(self) -> ReluMLP:
        return ReluMLP(self.sdf_features)

    @property
    def deform_mlp(self) -> ReluMLP:
        return ReluMLP(self.deform_features)

    @property
    def object_hyper(self) -> HyperNetwork:
        return HyperNetwork(3, self.sdf_features, self.config.hyper_hidden)

    @property
    def deform_hyper(self) -> HyperNetwork:
        return HyperNetwork(3, self.deform_features, self.config.hyper_hidden)

    @property
    def force_encoder(self) -> ForceEncoder:
        return ForceEncoder(self.config.contact_code_size, self.config.force_code_size)

    def layout(self, num_objects: int) -> Params:
        """The parameter pytree as ShapeDtypeStructs (traced only: nothing runs or is allocated)."""
        c = self.config

        def init_all(key):
            keys = jax.random.split(key, 3)
            return {
                "object_codes": jnp.zeros((num_objects, c.object_code_size)),
                "object_net": self.object_hyper.init(keys[0], jnp.zeros(c.object_code_size))["params"],
                "deform_net": self.deform_hyper.init(
                    keys[1], jnp.zeros(c.force_code_size + c.object_code_size)
                )["params"],
                "force_net": self.force_encoder.init(
                    keys[2], jnp.zeros((4, 3)), jnp.ones(4, bool), jnp.zeros(3)
                )["params"],
            }

        return jax.eval_shape(init_all, jax.random.PRNGKey(0))

    def init(self, seed: int, num_objects: int) -> Params:
        """A fresh parameter pytree (see the module docstring) for ``num_objects`` objects.

        Drawn on the host with numpy (compiling some 200 random initializers
        would take longer than drawing 52M numbers), then put on the device.
        """
        c = self.config
        layout = self.layout(num_objects)
        rng = np.random.default_rng(seed)
        params = {
            "object_codes": 0.1 * rng.standard_normal((num_objects, c.object_code_size)),
            "object_net": _init_hyper(
                layout["object_net"], main_net_shapes(3, self.sdf_features), c.last_layer_scale, rng
            ),
            "deform_net": _init_hyper(
                layout["deform_net"], main_net_shapes(3, self.deform_features), c.last_layer_scale, rng
            ),
            "force_net": _init_torch_default(layout["force_net"], rng),
        }
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), params)

    def object_weights(self, params: Params, object_code: jax.Array) -> dict:
        """Object code (6,) -> the object SDF main net's parameter pytree."""
        return self.object_hyper.apply({"params": params["object_net"]}, object_code)

    def deform_weights(self, params: Params, force_code: jax.Array, object_code: jax.Array) -> dict:
        """Force code (12,), object code (6,) -> the deformation main net's parameter pytree."""
        hyper_input = jnp.concatenate([force_code, object_code])
        return self.deform_hyper.apply({"params": params["deform_net"]}, hyper_input)

    def force_code(self, params: Params, contact, contact_mask, force):
        """(C, 3), (C,) bool, (3,) -> (force code (12,), contact code (4,))."""
        return self.force_encoder.apply({"params": params["force_net"]}, contact, contact_mask, force)

    def sdf(self, object_weights: dict, points: jax.Array) -> jax.Array:
        """Nominal SDF: (N, 3) -> (N,)."""
        return self.sdf_mlp.apply({"params": object_weights}, points)[..., 0]

    def displacement(self, deform_weights: dict, points: jax.Array) -> jax.Array:
        """Displacement d(x): (N, 3) -> (N, 3)."""
        return self.deform_mlp.apply({"params": deform_weights}, points)

    def deformed_sdf(self, object_weights: dict, deform_weights: dict, points: jax.Array):
        """f_obj(x + d(x)): (N, 3) -> (sdf (N,), displacement (N, 3))."""
        displacement = self.displacement(deform_weights, points)
        return self.sdf(object_weights, points + displacement), displacement


def _uniform(rng: np.random.Generator, shape: tuple, bound: float) -> np.ndarray:
    return rng.uniform(-bound, bound, size=shape).astype(np.float32)


def _kaiming_normal(rng: np.random.Generator, shape: tuple, scale: float = 1.0) -> np.ndarray:
    """Kaiming normal for ReLU on fan-in: N(0, 2 / fan_in) x scale^2; kernel shape (fan_in, fan_out)."""
    return (scale * math.sqrt(2.0 / shape[0]) * rng.standard_normal(shape)).astype(np.float32)


def _init_hyper(layout: dict, main_shapes: dict, last_layer_scale: float, rng) -> dict:
    """VIRDO's hyper-network init: per head, a Kaiming-normal hidden layer with PyTorch's default
    bias, and a Kaiming-normal x ``last_layer_scale`` output layer whose bias is U(+-1/fan_in of
    the main-net layer) for a generated weight and U(+-1/hidden) for a generated bias."""
    params = {}
    for layer, shapes in main_shapes.items():
        for name in shapes:
            head = layout[head_name(layer, name)]
            hidden_kernel, output_kernel = head["hidden"]["kernel"].shape, head["output"]["kernel"].shape
            code_size, hidden = hidden_kernel
            bound = 1.0 / shapes["kernel"][0] if name == "kernel" else 1.0 / hidden
            params[head_name(layer, name)] = {
                "hidden": {
                    "kernel": _kaiming_normal(rng, hidden_kernel),
                    "bias": _uniform(rng, (hidden,), 1.0 / math.sqrt(code_size)),
                },
                "output": {
                    "kernel": _kaiming_normal(rng, output_kernel, last_layer_scale),
                    "bias": _uniform(rng, (output_kernel[1],), bound),
                },
            }
    return params


def _init_torch_default(layout: dict, rng) -> dict:
    """PyTorch's default Linear/Conv1d init for every Dense in ``layout``: U(+-1/sqrt(fan_in))."""
    if "kernel" in layout:
        fan_in, fan_out = layout["kernel"].shape
        bound = 1.0 / math.sqrt(fan_in)
        return {"kernel": _uniform(rng, (fan_in, fan_out), bound), "bias": _uniform(rng, (fan_out,), bound)}
    return {name: _init_torch_default(child, rng) for name, child in layout.items()}


def count_parameters(tree) -> int:
    """Number of scalars in a pytree of arrays or ShapeDtypeStructs."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree)))


def parameter_counts(config: VirdoConfig, num_objects: int) -> dict[str, int]:
    """Parameters per part and ``total``, counted from shapes without allocating them."""
    shapes = VirdoNetworks(config).layout(num_objects)
    counts = {part: count_parameters(shapes[part]) for part in PARTS}
    counts["total"] = sum(counts.values())
    return counts
