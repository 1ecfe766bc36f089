"""VIRDO's configuration: one dataclass per training stage and one for rendering, and presets.

    VirdoConfig(preset, seed,
                pretrain: PretrainConfig,   stage 1, the object SDFs (the "shape" stage)
                main: MainConfig,           stage 2, the force encoder and deformation net
                render: RenderConfig)       marching cubes of a learned SDF

The defaults are the facts of VIRDO's public code (``config/virdo.yaml`` and
the modules it builds; DESIGN.md, "The VIRDO baseline"). Field names are
SSD's (``ssd_jax.ssd.config``) where they mean the same thing. The loss
weights of the SDF terms and regularisers live in ``PretrainConfig`` and are
read by the main stage too (it fits the same SDF terms to the deformed
shapes), so a change to any of them makes both stages new runs.

Presets (``preset(name, **overrides)``), overriding a few fields of the defaults:

    paper  the published schedule: 10,000 pretraining epochs, 4,000 main
           epochs, every query point of a scene in every step, rendering at
           256^3 on the dense grid, pretraining stopped early as VIRDO's code
           does. On a 2-core CPU this takes weeks.
    cpu    the default on a 2-core CPU, about a quarter of an hour: the same
           networks, learning rates and one-scene-per-step schedule, 600 + 10
           epochs, 2,048 random query points per step, no early stop, 128^3
           rendering evaluated exactly only in a narrow band around the
           surface, and one loss weight changed: the on-surface term k_sdf =
           3e3 instead of 6e6, without which this budget gives no surface at
           all. Measurements and reasons: docs/virdo_cpu_preset.md.
    smoke  seconds: narrow main and hyper-networks (the force encoder keeps
           VIRDO's widths), a few steps on 256 points, a 24^3 grid. For tests
           and the harness's end-to-end checks only; its meshes mean nothing.

Overrides. A top-level field by name (``preset("cpu", seed=1)``); fields of a
stage or of rendering as a dict under the sub-config's name, applied with
``dataclasses.replace`` to the preset's sub-config
(``preset("cpu", pretrain={"epochs": 50}, render={"resolution": 64})``), or
a whole sub-config instance under that name (``main=MainConfig(...)``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ssd_jax.layers import ForceEncoderWidths

_VIRDO_FORCE = ForceEncoderWidths()  # VIRDO's force encoder widths


def _check_positive_ints(owner: str, values: dict[str, Any]) -> None:
    for name, value in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{owner}.{name} must be a positive integer, got {value!r}")


def _check_positive(owner: str, values: dict[str, Any]) -> None:
    for name, value in values.items():
        if not isinstance(value, (int, float)) or not value > 0:
            raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")


def _check_non_negative(owner: str, values: dict[str, Any]) -> None:
    for name, value in values.items():
        if not isinstance(value, (int, float)) or not value >= 0:
            raise ValueError(f"{owner}.{name} must be >= 0, got {value!r}")


def _check_optional_positive_int(owner: str, name: str, value: Any) -> None:
    if value is not None:
        _check_positive_ints(owner, {name: value})


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Stage 1: object codes and the object SDF hyper-network on the nominal scenes.

    The loss weights (k_sdf ... k_emb) are also read by the main stage.
    """

    # --- networks (VIRDO: virdo.py, meta_modules.py) ---
    object_code_size: int = 6  # object code per object
    object_code_init_std: float = 0.1  # object codes start N(0, std^2)
    sdf_hidden: int = 256  # width of the object SDF main net 3 -> 256 -> 256 -> 256 -> 1
    sdf_hidden_layers: int = 2  # hidden 256 -> 256 layers of that net (VIRDO hl=2)
    hyper_hidden: int = 256  # hidden width of its heads Linear(code -> 256) -> (256 -> numel)
    last_layer_scale: float = 1e-2  # heads' last layer: Kaiming normal times this (VIRDO: /100)

    # --- losses, both stages (VIRDO: loss_functions.hyper_loss; config/virdo.yaml) ---
    k_sdf: float = 6e6  # on-surface |sdf|
    k_inter: float = 3e4  # off-surface |clip(gt, +-c) - clip(sdf, +-c)|
    sdf_clip: float = 0.3  # the clip c of that term
    k_normal: float = 50.0  # 1 - cos(grad sdf, gt normal) on on-surface points
    k_hypo: float = 1e2  # mean square of every generated (hypo-network) weight
    k_emb: float = 1e2  # mean square of the codes (object; force, contact in the main stage)

    # --- optimisation (Adam, one nominal scene per step, as VIRDO) ---
    epochs: int = 10_000  # epochs over the nominal scenes
    lr: float = 1e-4  # Adam learning rate of the object codes and the object SDF hyper-network
    points_per_step: int | None = None  # query points drawn per step; None = all (VIRDO)
    # early stop (VIRDO: every 500 epochs, marching cubes at 300^3, stop once the mean Chamfer
    # of the nominal shapes, pytorch3d convention, is below 1e-3); None = off
    stop_chamfer: float | None = 1e-3
    validate_every: int = 500  # epochs between those validations
    validate_resolution: int = 300  # grid resolution of those validations (dense grid)

    # --- bookkeeping ---
    checkpoint_every: int = 1000  # optimiser steps between checkpoints (and at the stage's end)
    log_every: int = 1  # epochs between JSONL log lines

    def __post_init__(self):
        owner = "PretrainConfig"
        _check_positive_ints(owner, {
            "object_code_size": self.object_code_size, "sdf_hidden": self.sdf_hidden,
            "hyper_hidden": self.hyper_hidden, "validate_every": self.validate_every,
            "checkpoint_every": self.checkpoint_every, "log_every": self.log_every,
        })
        _check_positive(owner, {
            "object_code_init_std": self.object_code_init_std,
            "last_layer_scale": self.last_layer_scale, "sdf_clip": self.sdf_clip, "lr": self.lr,
        })
        _check_non_negative(owner, {
            "sdf_hidden_layers": self.sdf_hidden_layers, "epochs": self.epochs,
            "k_sdf": self.k_sdf, "k_inter": self.k_inter, "k_normal": self.k_normal,
            "k_hypo": self.k_hypo, "k_emb": self.k_emb,
        })
        if not isinstance(self.sdf_hidden_layers, int) or not isinstance(self.epochs, int):
            raise ValueError(f"{owner}: sdf_hidden_layers and epochs must be integers")
        _check_optional_positive_int(owner, "points_per_step", self.points_per_step)
        if self.stop_chamfer is not None:
            _check_positive(owner, {"stop_chamfer": self.stop_chamfer})
        if not isinstance(self.validate_resolution, int) or self.validate_resolution < 2:
            raise ValueError(
                f"{owner}.validate_resolution must be an integer >= 2, got "
                f"{self.validate_resolution!r}"
            )

    @property
    def sdf_widths(self) -> tuple[int, ...]:
        """Layer widths of the object SDF main net, input 3 to output 1."""
        return (3,) + (self.sdf_hidden,) * (self.sdf_hidden_layers + 1) + (1,)


@dataclasses.dataclass(frozen=True)
class MainConfig:
    """Stage 2: force encoder and deformation hyper-network on the deformed scenes.

    The object codes and SDF network of stage 1 are frozen; the SDF terms and
    regularisers use ``PretrainConfig``'s weights.
    """

    # --- force encoder (VIRDO's PointNet; ssd_jax.layers.force_encoder) ---
    contact_code_size: int = _VIRDO_FORCE.contact_code  # contact code (ReLU output of 64 -> 4)
    force_code_size: int = _VIRDO_FORCE.force_code  # Linear([contact code, force] 7 -> 12)
    stn_point_widths: tuple[int, ...] = _VIRDO_FORCE.stn_points  # STN3d per-point layers (max pool)
    stn_head_widths: tuple[int, ...] = _VIRDO_FORCE.stn_head  # STN3d pooled feature -> 3x3
    pointnet_widths: tuple[int, ...] = _VIRDO_FORCE.pointnet  # per-point layers (mean pool)

    # --- deformation network (VIRDO: virdo.py) ---
    deform_hidden: int = 256  # width of the deformation main net 3 -> 256 -> 256 -> 3
    deform_hidden_layers: int = 1  # hidden 256 -> 256 layers of that net (VIRDO hl=1)
    hyper_hidden: int = 256  # hidden width of each of its heads ([force code, object code] -> 256)
    last_layer_scale: float = 1e-2  # heads' last layer: Kaiming normal times this (VIRDO: /100)

    # --- loss ---
    k_cd: float = 5e4  # Chamfer (pytorch3d convention: sum of both one-way means) of warped
    # deformed on-surface points to the nominal ones; the plain norm ||d|| is added unweighted

    # --- optimisation (Adam, one deformed scene per step, as VIRDO) ---
    epochs: int = 4_000  # epochs over the deformed scenes
    lr: float = 5e-5  # Adam learning rate of the force encoder and deformation hyper-network
    points_per_step: int | None = None  # query points drawn per step; None = all (VIRDO)

    # --- bookkeeping ---
    checkpoint_every: int = 1000  # optimiser steps between checkpoints (and at the stage's end)
    log_every: int = 1  # epochs between JSONL log lines

    def __post_init__(self):
        owner = "MainConfig"
        _check_positive_ints(owner, {
            "contact_code_size": self.contact_code_size, "force_code_size": self.force_code_size,
            "deform_hidden": self.deform_hidden, "hyper_hidden": self.hyper_hidden,
            "checkpoint_every": self.checkpoint_every, "log_every": self.log_every,
        })
        widths = {"stn_point_widths": self.stn_point_widths,
                  "stn_head_widths": self.stn_head_widths, "pointnet_widths": self.pointnet_widths}
        for name, value in widths.items():
            if not isinstance(value, tuple) or len(value) == 0:
                raise ValueError(f"{owner}.{name} must be a non-empty tuple, got {value!r}")
            _check_positive_ints(owner, {f"{name}[{i}]": w for i, w in enumerate(value)})
        _check_positive(owner, {"last_layer_scale": self.last_layer_scale, "lr": self.lr})
        _check_non_negative(owner, {"deform_hidden_layers": self.deform_hidden_layers,
                                    "epochs": self.epochs, "k_cd": self.k_cd})
        if not isinstance(self.deform_hidden_layers, int) or not isinstance(self.epochs, int):
            raise ValueError(f"{owner}: deform_hidden_layers and epochs must be integers")
        _check_optional_positive_int(owner, "points_per_step", self.points_per_step)

    @property
    def deform_widths(self) -> tuple[int, ...]:
        """Layer widths of the deformation main net, input 3 to output 3 (a displacement)."""
        return (3,) + (self.deform_hidden,) * (self.deform_hidden_layers + 1) + (3,)

    @property
    def force_widths(self) -> ForceEncoderWidths:
        """The force encoder's widths (``ssd_jax.layers``)."""
        return ForceEncoderWidths(self.stn_point_widths, self.stn_head_widths, self.pointnet_widths,
                                  self.contact_code_size, self.force_code_size)


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Marching cubes of a learned SDF over [-1, 1]^3 (VIRDO: sdf_meshing.create_mesh)."""

    resolution: int = 256  # grid points per axis
    chunk: int = 65_536  # grid points evaluated per jitted call (speed and memory only)
    keep_largest_component: bool = False  # keep only the largest piece (VIRDO keeps every piece)
    narrow_band: bool = False  # evaluate the SDF exactly only near its zero level set (see
    # reconstruct.evaluate_narrow_band); False = the dense grid VIRDO evaluates

    def __post_init__(self):
        if not isinstance(self.resolution, int) or self.resolution < 2:
            raise ValueError(
                f"RenderConfig.resolution must be an integer >= 2, got {self.resolution!r}"
            )
        _check_positive_ints("RenderConfig", {"chunk": self.chunk})
        for name in ("keep_largest_component", "narrow_band"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"RenderConfig.{name} must be a bool, got {getattr(self, name)!r}")


SUB_CONFIGS = {"pretrain": PretrainConfig, "main": MainConfig, "render": RenderConfig}


@dataclasses.dataclass(frozen=True)
class VirdoConfig:
    """Every choice of a VIRDO run; saved with the run (``virdo_run.json``)."""

    preset: str = "paper"  # name of the preset this config came from
    seed: int = 0  # parameters, point draws (stage 1: seed, stage 2: seed + 1), validation draws
    pretrain: PretrainConfig = dataclasses.field(default_factory=PretrainConfig)
    main: MainConfig = dataclasses.field(default_factory=MainConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)

    def __post_init__(self):
        if not isinstance(self.preset, str):
            raise ValueError(f"VirdoConfig.preset must be a string, got {self.preset!r}")
        seed = self.seed
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**32:
            raise ValueError(f"VirdoConfig.seed must be an integer in [0, 2^32), got {self.seed!r}")
        for name, kind in SUB_CONFIGS.items():
            if not isinstance(getattr(self, name), kind):
                raise ValueError(
                    f"VirdoConfig.{name} must be a {kind.__name__}, got {type(getattr(self, name))}"
                )

    @property
    def epochs(self) -> int:
        """Epochs in all, pretraining + main (what the tables report)."""
        return self.pretrain.epochs + self.main.epochs


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    "cpu": {  # the measurements behind these values: docs/virdo_cpu_preset.md
        "pretrain": {"k_sdf": 3e3, "epochs": 600, "points_per_step": 2048, "stop_chamfer": None,
                     "checkpoint_every": 600},
        "main": {"epochs": 10, "points_per_step": 2048, "checkpoint_every": 600},
        "render": {"resolution": 128, "narrow_band": True},
    },
    "smoke": {
        "pretrain": {"sdf_hidden": 32, "hyper_hidden": 16, "epochs": 2, "points_per_step": 256,
                     "stop_chamfer": None, "checkpoint_every": 10},
        "main": {"deform_hidden": 32, "hyper_hidden": 16, "epochs": 1, "points_per_step": 256,
                 "checkpoint_every": 10},
        "render": {"resolution": 24},
    },
}


def _apply(config: VirdoConfig, overrides: dict[str, Any]) -> VirdoConfig:
    """``config`` with top-level fields replaced and sub-configs replaced or updated by dicts."""
    known = {f.name for f in dataclasses.fields(VirdoConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"VirdoConfig has no field {', '.join(unknown)}; fields: {sorted(known)}")
    changes = {}
    for name, value in overrides.items():
        if name in SUB_CONFIGS and isinstance(value, dict):
            value = dataclasses.replace(getattr(config, name), **value)
        changes[name] = value
    return dataclasses.replace(config, **changes)


def preset(name: str, **overrides) -> VirdoConfig:
    """The named preset's config with ``overrides`` (see the module docstring)."""
    if name not in PRESETS:
        raise ValueError(f"unknown VIRDO preset {name!r}; choose one of {', '.join(PRESETS)}")
    return _apply(_apply(VirdoConfig(preset=name), PRESETS[name]), overrides)


def to_dict(config: VirdoConfig) -> dict:
    """The config as nested JSON-able dicts."""
    return dataclasses.asdict(config)


def from_dict(fields: dict) -> VirdoConfig:
    """A config from ``to_dict``'s form (lists back to tuples); unknown fields are refused."""
    top = {f.name for f in dataclasses.fields(VirdoConfig)}
    unknown = sorted(set(fields) - top)
    if unknown:
        raise ValueError(f"saved VIRDO config has unknown fields: {', '.join(unknown)}")
    values = {k: v for k, v in fields.items() if k not in SUB_CONFIGS}
    for name, kind in SUB_CONFIGS.items():
        if name not in fields:
            continue
        known = {f.name for f in dataclasses.fields(kind)}
        extra = sorted(set(fields[name]) - known)
        if extra:
            raise ValueError(f"saved VIRDO config: {name} has unknown fields: {', '.join(extra)}")
        values[name] = kind(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in fields[name].items()})
    return VirdoConfig(**values)
