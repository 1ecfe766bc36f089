"""VIRDO's configuration: one flat dataclass, every field commented, and its presets.

The defaults are the facts of VIRDO's public code (``config/virdo.yaml`` and
the modules it builds; DESIGN.md, "The VIRDO baseline"). Presets override a
few fields:

    paper  the published schedule: 10,000 pretraining epochs, 4,000 main
           epochs, every query point of a scene in every step, rendering at
           256^3, pretraining stopped early as VIRDO's code does.
    cpu    the default on a 2-core CPU. Same networks, losses, learning
           rates and one-scene-per-step schedule, but far fewer epochs, a
           random subset of each scene's query points per step, and a
           smaller on-surface weight, without which this budget gives no
           surface at all (see the preset's docstring for the budget and why).
    smoke  seconds: tiny widths, a handful of steps, coarse rendering; for
           tests and the harness's end-to-end checks only.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class VirdoConfig:
    """Every choice of a VIRDO run; saved beside the checkpoints as ``config.json``."""

    preset: str = "paper"  # name of the preset this config came from

    # --- networks (VIRDO: virdo.py, meta_modules.py, modules.py) ---
    object_code_size: int = 6  # object code per object, init N(0, 0.1^2)
    contact_code_size: int = 4  # PointNet contact code (ReLU output of 64 -> 4)
    force_code_size: int = 12  # force code = Linear([contact code, reaction force] 7 -> 12)
    sdf_hidden: int = 256  # width of the object SDF main net 3 -> 256 -> 256 -> 256 -> 1
    sdf_hidden_layers: int = 2  # hidden 256 -> 256 layers of that net (VIRDO hl=2)
    deform_hidden: int = 256  # width of the deformation main net 3 -> 256 -> 256 -> 3
    deform_hidden_layers: int = 1  # hidden layers of that net (VIRDO hl=1)
    hyper_hidden: int = 256  # hidden width of each hyper-network head Linear(in -> 256) -> Linear(256 -> numel)
    last_layer_scale: float = 1e-2  # hyper heads' last layer: Kaiming normal times this (VIRDO: /100)

    # --- losses (VIRDO: loss_functions.hyper_loss, virdo.py; config/virdo.yaml) ---
    k_sdf: float = 6e6  # on-surface |sdf|
    k_inter: float = 3e4  # off-surface |clip(gt, +-c) - clip(sdf, +-c)|
    sdf_clip: float = 0.3  # the clip c of that term
    k_normal: float = 50.0  # 1 - cos(grad sdf, gt normal) on on-surface points
    k_hypo: float = 1e2  # mean square of every generated (hypo-network) weight
    k_emb: float = 1e2  # mean square of the codes (object; force, contact in the main stage)
    k_cd: float = 5e4  # Chamfer (pytorch3d convention: sum of both one-way means) of warped
    # deformed on-surface points to the nominal ones; the plain norm ||d|| is added unweighted

    # --- optimisation (Adam, one scene per step, as VIRDO) ---
    pretrain_epochs: int = 10_000  # stage 1: epochs over the nominal scenes
    pretrain_lr: float = 1e-4  # stage 1: object codes and object SDF hyper-network
    main_epochs: int = 4_000  # stage 2: epochs over the deformed scenes
    main_lr: float = 5e-5  # stage 2: force encoder and deformation hyper-network
    points_per_step: int | None = None  # query points drawn per step per scene; None = all (VIRDO)
    # stage-1 early stop (VIRDO: every 500 epochs, marching cubes at 300^3, stop once the
    # mean Chamfer of the nominal shapes, pytorch3d convention, is below 1e-3); None = off
    pretrain_stop_chamfer: float | None = 1e-3
    pretrain_validate_every: int = 500  # epochs between those validations
    pretrain_validate_resolution: int = 300  # grid resolution of those validations

    # --- rendering (VIRDO: sdf_meshing.create_mesh) ---
    mesh_resolution: int = 256  # marching-cubes grid points per axis over [-1, 1]^3
    render_chunk: int = 65_536  # grid points evaluated per jitted call
    keep_largest_component: bool = False  # keep only the largest piece (VIRDO keeps every piece)
    narrow_band: bool = False  # evaluate the SDF exactly only near its zero level set (see
    # marching.evaluate_narrow_band); False = the dense grid VIRDO evaluates

    # --- bookkeeping ---
    checkpoint_every: int = 1000  # optimiser steps between checkpoints (and at each stage's end)
    log_every: int = 1  # epochs between JSONL log lines

    def __post_init__(self):
        positive = {
            "object_code_size": self.object_code_size,
            "contact_code_size": self.contact_code_size,
            "force_code_size": self.force_code_size,
            "sdf_hidden": self.sdf_hidden,
            "deform_hidden": self.deform_hidden,
            "hyper_hidden": self.hyper_hidden,
            "mesh_resolution": self.mesh_resolution,
            "render_chunk": self.render_chunk,
            "checkpoint_every": self.checkpoint_every,
            "log_every": self.log_every,
            "pretrain_validate_every": self.pretrain_validate_every,
        }
        for name, value in positive.items():
            if value <= 0:
                raise ValueError(f"VirdoConfig.{name} must be > 0, got {value}")
        if self.pretrain_epochs < 0 or self.main_epochs < 0:
            raise ValueError("VirdoConfig: epochs must be >= 0")
        if self.points_per_step is not None and self.points_per_step <= 0:
            raise ValueError(f"VirdoConfig.points_per_step must be > 0 or None, got {self.points_per_step}")
        if self.mesh_resolution < 2 or self.pretrain_validate_resolution < 2:
            raise ValueError("VirdoConfig: grid resolutions must be >= 2")

    @property
    def epochs(self) -> int:
        """Epochs in all, pretraining + main (what the tables report)."""
        return self.pretrain_epochs + self.main_epochs


def paper() -> VirdoConfig:
    """The published schedule, every field as VIRDO's public code sets it."""
    return VirdoConfig(preset="paper")


def cpu() -> VirdoConfig:
    """The 2-core CPU default: VIRDO's networks, losses and schedule shape on a far smaller budget.

    Cost. A step on all M ~ 21k query points of a scene takes ~0.4 s here (the
    normal loss needs the SDF's gradient and the gradient of that), so
    VIRDO's 10,000 x 6 pretraining steps and 4,000 x 144 main steps would take
    weeks. This preset keeps one scene per Adam step, VIRDO's learning rates
    and every loss, draws 2,048 query points per step (unbiased for every
    mean-over-points term; ~0.16 s a step of either stage) and trains 600
    pretraining and 10 main epochs, about a quarter of an hour in all.

    One weight differs: the on-surface term has k_sdf = 3e3 (the weight of
    that term in SIREN, the code VIRDO's losses come from) instead of VIRDO's
    6e6. At 6e6 that L1 term's weight is ~1e5 times the normal term's, so its
    gradient decides every Adam step; on the simulated utensils (blades
    0.04-0.06 thick in normalised units) the cheapest way to keep it small
    within a few thousand steps is a flat SDF near the object, zero gradient
    on the surface (normal term stuck at its maximum) and no sign change.
    Measured with 2,048 points per step: at 6e6, 300 pretraining epochs give
    no sign change on any object, 1,000 a sign change on three of the six and
    a normal term still at 16.7; a 3e3 -> 6e6 ramp builds the SDF's slope and
    flattens it again once the weight passes ~4e4; at 3e3 the normal term
    falls from 16.7 to 1.1 in 600 epochs and the nominal shapes mesh at
    Chamfer ~0.1 x 1e3. ``paper`` keeps 6e6.
    """
    return dataclasses.replace(
        paper(),
        preset="cpu",
        k_sdf=3e3,
        pretrain_epochs=600,
        main_epochs=10,
        points_per_step=2048,
        pretrain_stop_chamfer=None,
        mesh_resolution=128,
        narrow_band=True,
        checkpoint_every=600,
    )


def smoke() -> VirdoConfig:
    """Seconds: narrow networks, a few epochs, coarse grid. Tests and harness checks only."""
    return dataclasses.replace(
        paper(),
        preset="smoke",
        sdf_hidden=32,
        deform_hidden=32,
        hyper_hidden=16,
        pretrain_epochs=2,
        main_epochs=1,
        points_per_step=256,
        pretrain_stop_chamfer=None,
        mesh_resolution=24,
        checkpoint_every=10,
    )


PRESETS = {"paper": paper, "cpu": cpu, "smoke": smoke}


def get(preset: str) -> VirdoConfig:
    """The config of a named preset; a clear error for an unknown name."""
    try:
        return PRESETS[preset]()
    except KeyError:
        raise ValueError(f"unknown VIRDO preset {preset!r}; choose one of {sorted(PRESETS)}") from None
