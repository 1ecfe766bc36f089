"""VIRDO's networks as pure functions over a parameter pytree.

Facts of VIRDO's public code (DESIGN.md, "The VIRDO baseline"):

* Object SDF. A ReLU main net 3 -> 256 -> 256 -> 256 -> 1 (linear output)
  whose every weight and bias is the output of its own hyper-network head
  Linear(6 -> 256) + ReLU -> Linear(256 -> numel), fed the object code.
* Deformation. The same construction for a main net 3 -> 256 -> 256 -> 3
  giving a displacement d(x), with hyper-input [force code (12), object
  code (6)]. The deformed SDF is f_obj(x + d(x)).
* Force encoder. VIRDO's PointNet (STN3d, per-point 3 -> 64 -> 128 -> 64,
  mean pool, 64 -> 4 contact code, [contact code, force] 7 -> 12 force code):
  ``ssd_jax.layers.force_encoder`` with the widths of ``MainConfig``.

Initialisation follows VIRDO: a head's first layer is Kaiming normal (fan
in, ReLU) with PyTorch's default bias U(+-1/sqrt(code size)); its last layer
is Kaiming normal x ``last_layer_scale`` (VIRDO: / 100), with bias U(+-1/fan_in
of the main-net layer) for a generated weight and U(+-1/hidden width of the
head) for a generated bias; the force encoder uses PyTorch's default
U(+-1/sqrt(fan_in)); object codes start N(0, 0.1^2). Each part draws from its
own key split from the seed's, so the object networks' initial values do not
depend on the main stage's settings.

Layout. A main net is a list of dense layers ``{'kernel': (fan_in, fan_out),
'bias': (fan_out,)}`` (``ssd_jax.layers``); a hyper-network is a list of the
same length of ``{'kernel': head, 'bias': head}``, each head
``{'hidden': dense layer, 'output': dense layer}`` producing that tensor,
flattened row-major. The whole model is one pytree:

    {'object_codes': (num_objects, object_code_size),
     'object_net':   object SDF hyper-network,
     'deform_net':   deformation hyper-network,
     'force_net':    force encoder (``ssd_jax.layers.force_encoder_init``)}
"""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp

from ssd_jax import layers
from ssd_jax.virdo.config import VirdoConfig

Params = dict
PARTS = ("object_codes", "object_net", "deform_net", "force_net")


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4))
def hyper_init(key: jax.Array, code_size: int, main_widths: tuple[int, ...], hidden: int,
               last_layer_scale: float) -> list[dict]:
    """A hyper-network generating a ReLU main net of ``main_widths`` (input to output) from a code.

    Returns one ``{'kernel': head, 'bias': head}`` per main-net layer; see the
    module docstring for the layout and the initial values. Jitted, the sizes
    static. Every head's hidden layer has the same shape and every output
    kernel the same fan-in, so each kind of tensor is drawn once for all heads
    and then split: four random draws instead of four per head keep the
    compilation short.
    """
    pairs = list(zip(main_widths[:-1], main_widths[1:]))
    numels, bounds = [], []  # per head, in order: layer 0 kernel, layer 0 bias, layer 1 kernel, ...
    for fan_in, fan_out in pairs:
        numels += [fan_in * fan_out, fan_out]
        bounds += [1.0 / fan_in, 1.0 / hidden]  # output bias of a weight head, of a bias head
    heads = len(numels)
    hidden_key, hidden_bias_key, output_key, output_bias_key = jax.random.split(key, 4)
    hidden_bound = 1.0 / math.sqrt(code_size)
    hidden_kernels = math.sqrt(2.0 / code_size) * jax.random.normal(
        hidden_key, (heads, code_size, hidden), jnp.float32
    )
    hidden_biases = jax.random.uniform(
        hidden_bias_key, (heads, hidden), jnp.float32, -hidden_bound, hidden_bound
    )
    splits = list(itertools.accumulate(numels))[:-1]
    output_kernels = jnp.split(
        last_layer_scale * math.sqrt(2.0 / hidden)
        * jax.random.normal(output_key, (hidden, sum(numels)), jnp.float32),
        splits, axis=1,
    )
    output_biases = jnp.split(
        jax.random.uniform(output_bias_key, (sum(numels),), jnp.float32, -1.0, 1.0), splits
    )
    made = [
        {"hidden": {"kernel": hidden_kernels[i], "bias": hidden_biases[i]},
         "output": {"kernel": output_kernels[i], "bias": bounds[i] * output_biases[i]}}
        for i in range(heads)
    ]
    return [{"kernel": made[2 * depth], "bias": made[2 * depth + 1]} for depth in range(len(pairs))]


def generate(hyper: list[dict], code: jax.Array) -> list[dict]:
    """The main net's layers from a hyper-network and its input code (code_size,).

    Returns ``[{'kernel': (fan_in, fan_out), 'bias': (fan_out,)}, ...]`` for ``layers.relu_mlp``.
    """
    generated = []
    for layer in hyper:
        fan_out = layer["bias"]["output"]["bias"].shape[0]
        fan_in = layer["kernel"]["output"]["bias"].shape[0] // fan_out
        tensors = {}
        for name, head in layer.items():
            hidden = jax.nn.relu(layers.dense(head["hidden"], code))
            tensors[name] = layers.dense(head["output"], hidden)
        tensors["kernel"] = tensors["kernel"].reshape(fan_in, fan_out)
        generated.append(tensors)
    return generated


@functools.partial(jax.jit, static_argnums=1)
def _force_init(key: jax.Array, widths: layers.ForceEncoderWidths) -> dict:
    """The force encoder's parameters (``layers.force_encoder_init``), jitted, widths static."""
    return layers.force_encoder_init(jax.random.split(key, 5), widths)


def init(key: jax.Array, config: VirdoConfig, num_objects: int) -> Params:
    """A fresh parameter pytree (the module docstring's) for ``num_objects`` object codes.

    Each part is drawn by a jitted initialiser compiled once per process for
    its sizes: on a 2-core CPU the paper's ~52M numbers take ~1.5 s to draw
    once compiled, and the first call of a process compiles for ~10 s.
    """
    pretrain, main = config.pretrain, config.main
    codes_key, object_key, deform_key, force_key = jax.random.split(key, 4)
    return {
        "object_codes": pretrain.object_code_init_std * jax.random.normal(
            codes_key, (num_objects, pretrain.object_code_size), jnp.float32
        ),
        "object_net": hyper_init(object_key, pretrain.object_code_size, pretrain.sdf_widths,
                                 pretrain.hyper_hidden, pretrain.last_layer_scale),
        "deform_net": hyper_init(deform_key, main.force_code_size + pretrain.object_code_size,
                                 main.deform_widths, main.hyper_hidden, main.last_layer_scale),
        "force_net": _force_init(force_key, main.force_widths),
    }


def fresh_params(config: VirdoConfig, num_objects: int) -> Params:
    """``init`` from ``config.seed``; refuses ``num_objects < 1``."""
    if num_objects < 1:
        raise ValueError(f"num_objects must be >= 1, got {num_objects}")
    return init(jax.random.PRNGKey(config.seed), config, num_objects)


def layout(config: VirdoConfig, num_objects: int) -> Params:
    """The parameter pytree as ShapeDtypeStructs (traced only: nothing is drawn or allocated)."""
    return jax.eval_shape(lambda key: init(key, config, num_objects), jax.random.PRNGKey(0))


def parameter_counts(config: VirdoConfig, num_objects: int) -> dict[str, int]:
    """Parameters per part (``PARTS``) and ``total``, counted from shapes (nothing allocated)."""
    shapes = layout(config, num_objects)
    counts = {part: layers.count(shapes[part]) for part in PARTS}
    counts["total"] = sum(counts.values())
    return counts


def object_weights(params: Params, object_code: jax.Array) -> list[dict]:
    """Object code (object_code_size,) -> the object SDF main net's layers."""
    return generate(params["object_net"], object_code)


def deform_weights(params: Params, force_code: jax.Array, object_code: jax.Array) -> list[dict]:
    """Force code (force_code_size,), object code (object_code_size,) -> deformation net layers."""
    return generate(params["deform_net"], jnp.concatenate([force_code, object_code]))


def force_code(params: Params, contact: jax.Array, contact_mask: jax.Array,
               force: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(C, 3) contact points, (C,) bool mask (at least one True), (3,) force
    -> (force code (force_code_size,), contact code (contact_code_size,))."""
    return layers.force_encoder(params["force_net"], contact, contact_mask, force)


def sdf(weights: list[dict], points: jax.Array) -> jax.Array:
    """Nominal SDF on generated object-net layers: (N, 3) -> (N,)."""
    return layers.relu_mlp(weights, points)[..., 0]


def displacement(weights: list[dict], points: jax.Array) -> jax.Array:
    """Displacement d(x) on generated deformation-net layers: (N, 3) -> (N, 3)."""
    return layers.relu_mlp(weights, points)


def deformed_sdf(object_layers: list[dict], deform_layers: list[dict],
                 points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """f_obj(x + d(x)): (N, 3) -> (sdf (N,), displacement d (N, 3))."""
    d = displacement(deform_layers, points)
    return sdf(object_layers, points + d), d
