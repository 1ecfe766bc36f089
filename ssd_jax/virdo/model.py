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

from ssd_jax.virdo.config import VirdoConfig

Params = Any
PARTS = ("object_codes", "object_net", "deform_net", "force_net")


def _uniform(bound: float):
    """Initializer U(-bound, bound), any shape."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _kaiming_normal(scale: float = 1.0):
    """Kaiming normal for ReLU on fan-in (std sqrt(2 / fan_in)), times ``scale``."""
    return nn.initializers.variance_scaling(2.0 * scale**2, "fan_in", "normal")


_TORCH_DEFAULT_KERNEL = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def _torch_default_dense(features: int, fan_in: int, name: str | None = None) -> nn.Dense:
    """Dense with PyTorch's default Linear/Conv1d init: U(+-1/sqrt(fan_in)) weights and bias."""
    return nn.Dense(
        features,
        kernel_init=_TORCH_DEFAULT_KERNEL,
        bias_init=_uniform(1.0 / math.sqrt(fan_in)),
        name=name,
    )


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

    Linear(in -> hidden) + ReLU -> Linear(hidden -> numel). ``output_bias_bound``
    is the half-width of the last layer's uniform bias init.
    """

    numel: int
    hidden: int
    in_features: int
    output_bias_bound: float
    last_layer_scale: float

    @nn.compact
    def __call__(self, code: jax.Array) -> jax.Array:
        hidden = nn.Dense(
            self.hidden,
            kernel_init=_kaiming_normal(),
            bias_init=_uniform(1.0 / math.sqrt(self.in_features)),
            name="hidden",
        )(code)
        return nn.Dense(
            self.numel,
            kernel_init=_kaiming_normal(self.last_layer_scale),
            bias_init=_uniform(self.output_bias_bound),
            name="output",
        )(nn.relu(hidden))


class HyperNetwork(nn.Module):
    """Generates every parameter of a ``ReluMLP`` from a code, one head per parameter.

    ``__call__(code: (in_features,))`` returns the main net's parameter pytree
    (``main_net_shapes(main_in, main_features)``), float32.
    """

    main_in: int
    main_features: Sequence[int]
    in_features: int
    hidden: int
    last_layer_scale: float

    @nn.compact
    def __call__(self, code: jax.Array) -> dict:
        generated = {}
        for layer, shapes in main_net_shapes(self.main_in, self.main_features).items():
            fan_in = shapes["kernel"][0]
            generated[layer] = {}
            for name, shape in shapes.items():
                bias_bound = 1.0 / fan_in if name == "kernel" else 1.0 / self.hidden
                head = HyperHead(
                    numel=math.prod(shape),
                    hidden=self.hidden,
                    in_features=self.in_features,
                    output_bias_bound=bias_bound,
                    last_layer_scale=self.last_layer_scale,
                    name=f"{layer}_{name}",
                )
                generated[layer][name] = head(code).reshape(shape)
        return generated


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
        for width, fan_in in ((64, 3), (128, 64), (1024, 128)):
            x = nn.relu(_torch_default_dense(width, fan_in)(x))
        x = _masked_max(x, mask)
        x = nn.relu(_torch_default_dense(512, 1024)(x))
        x = nn.relu(_torch_default_dense(256, 512)(x))
        x = _torch_default_dense(9, 256)(x)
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
        x = nn.relu(_torch_default_dense(64, 3)(x))
        x = nn.relu(_torch_default_dense(128, 64)(x))
        x = _torch_default_dense(64, 128)(x)
        pooled = _masked_mean(x, contact_mask)
        contact_code = nn.relu(_torch_default_dense(self.contact_code_size, 64, "contact")(pooled))
        joined = jnp.concatenate([contact_code, force.astype(contact_code.dtype)])
        force_code = _torch_default_dense(
            self.force_code_size, self.contact_code_size + 3, "force"
        )(joined)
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
        c = self.config
        return HyperNetwork(3, self.sdf_features, c.object_code_size, c.hyper_hidden, c.last_layer_scale)

    @property
    def deform_hyper(self) -> HyperNetwork:
        c = self.config
        return HyperNetwork(
            3,
            self.deform_features,
            c.force_code_size + c.object_code_size,
            c.hyper_hidden,
            c.last_layer_scale,
        )

    @property
    def force_encoder(self) -> ForceEncoder:
        return ForceEncoder(self.config.contact_code_size, self.config.force_code_size)

    def init(self, key: jax.Array, num_objects: int) -> Params:
        """A fresh parameter pytree (see the module docstring) for ``num_objects`` objects."""
        c = self.config
        k_codes, k_object, k_deform, k_force = jax.random.split(key, 4)
        object_code = jnp.zeros((c.object_code_size,))
        deform_code = jnp.zeros((c.force_code_size + c.object_code_size,))
        contact = jnp.zeros((4, 3))
        return {
            "object_codes": 0.1 * jax.random.normal(k_codes, (num_objects, c.object_code_size)),
            "object_net": self.object_hyper.init(k_object, object_code)["params"],
            "deform_net": self.deform_hyper.init(k_deform, deform_code)["params"],
            "force_net": self.force_encoder.init(
                k_force, contact, jnp.ones(4, bool), jnp.zeros(3)
            )["params"],
        }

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


def count_parameters(tree) -> int:
    """Number of scalars in a pytree of arrays or ShapeDtypeStructs."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree)))


def parameter_counts(config: VirdoConfig, num_objects: int) -> dict[str, int]:
    """Parameters per part and ``total``, counted from shapes without allocating them."""
    networks = VirdoNetworks(config)
    shapes = jax.eval_shape(lambda key: networks.init(key, num_objects), jax.random.PRNGKey(0))
    counts = {part: count_parameters(shapes[part]) for part in PARTS}
    counts["total"] = sum(counts.values())
    return counts
