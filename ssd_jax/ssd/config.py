"""SSD configuration: one flat dataclass with the paper's values as defaults, and presets.

Presets (``preset(name, **overrides)``):
  paper  the published recipe: 500 epochs, the paper's loss weights and constant
         learning rates (1e-4 codes, 5e-5 networks); each step draws a fixed
         number of query, template and surface points per scene (the paper does
         not say how many it uses)
  cpu    the default: the same model and 500 epochs, with the settings chosen on
         validation scenes (docs/results/ablation.md, docs/ssd_surface.md): peak
         learning rates 3e-3 (codes) and 1e-3 (networks) with a 5 % linear
         warm-up and a cosine decay to 0, each nominal scene visited 4 times an
         epoch, 512 template and 512 surface points in L_CD, per-object envelope
         templates at 0.1 from each nominal surface, and L_tv at weight 1
  smoke  a tiny model for tests: seconds on tiny data
"""

from __future__ import annotations

import dataclasses

from ssd_jax.layers import ForceEncoderWidths

TEMPLATE_KINDS = ("cylinder", "envelope")


@dataclasses.dataclass(frozen=True)
class SSDConfig:
    """Model, loss and training settings of SSD; saved as JSON beside every run."""

    # --- model (the paper, Sec. IV-B; force encoder as VIRDO) ---
    object_code_size: int = 6  # l: size of each object code alpha
    object_code_init_std: float = 0.1  # alpha ~ N(0, std^2) at init
    force_code_size: int = 12  # d: size of the force code z
    contact_code_size: int = 4  # PointNet contact code, joined with the 3-d force
    stn_point_widths: tuple[int, ...] = (64, 128, 1024)  # STN3d per-point layers (max-pooled)
    stn_head_widths: tuple[int, ...] = (512, 256)  # STN3d layers from the pooled feature to 3x3
    pointnet_widths: tuple[int, ...] = (64, 128, 64)  # PointNet per-point layers (mean-pooled)
    hyper_widths: tuple[int, ...] = (128, 128)  # hidden layers of the hyper-network Psi
    od_width: int = 128  # hidden width of the main network OD
    od_depth: int = 3  # hidden layers of OD, each modulated (FiLM) by theta = Psi(alpha, z)
    od_frequency_bands: int = 0  # OD's input: x, then sin/cos(2^k pi x) for k < bands (0: x alone)
    od_output_init_scale: float = 1e-3  # OD's last layer starts this small: displacement ~ 0
    film_init_scale: float = 0.1  # Psi's last layer starts this small: FiLM ~ identity
    max_contact_points: int = 128  # contact sets larger than this are subsampled (fixed rule)
    # --- loss (the paper, Sec. III-E and IV-B) ---
    lambda_shape: float = 5e6  # weight of L_vec + L_CD
    lambda_reg: float = 1e2  # weight of L_alpha + L_w
    template_vec_weight: float = 0.0  # weight of L_tv (template vertices to their closest GT points) in the shape term
    # --- template (the paper, Sec. III-D; ``ssd_jax.ssd.template``) ---
    template: str = "cylinder"  # "cylinder" (the paper's, shared) or "envelope" (per object, of its nominal surface)
    template_vertices: int = 10_000  # approximate vertex count of each template
    template_radius: float = 0.5  # cylinder radius, in the data's normalised frame
    template_height: float = 2.0  # cylinder length along z (the data's long axis)
    template_offset: float = 0.1  # envelope: its distance from the nominal surface, normalised units
    # --- training (the paper, Sec. IV-B) ---
    epochs: int = 500  # passes over the training scenes
    batch_size: int = 16  # scenes per optimiser step (vmapped)
    lr_object_codes: float = 1e-4  # Adam (peak) learning rate of alpha
    lr_networks: float = 5e-5  # Adam (peak) learning rate of F, Psi and OD
    lr_schedule: str = "constant"  # "constant" (the paper) or "cosine": linear warm-up, half-cosine decay
    warmup_fraction: float = 0.0  # cosine: share of the steps warming up linearly from 0
    final_lr_fraction: float = 0.0  # cosine: the last step's rate as a share of the peak
    nominal_repeats: int = 1  # visits of each nominal scene per epoch (deformed scenes: 1)
    query_points: int = 512  # query points (on- and off-surface) drawn per scene per step
    template_points: int = 256  # template vertices drawn per scene per step for L_CD
    surface_points: int = 256  # GT surface points drawn per scene per step for L_CD
    trivial_contact_points: int = 0  # size of a nominal scene's random patch; 0 = median contact size
    checkpoint_every: int = 500  # optimiser steps between checkpoints
    log_every: int = 25  # optimiser steps between JSONL log lines
    seed: int = 0  # parameters, batches, point draws and nominal contact patches

    def __post_init__(self):
        sizes = {
            "object_code_size": self.object_code_size, "force_code_size": self.force_code_size,
            "contact_code_size": self.contact_code_size, "od_width": self.od_width,
            "od_depth": self.od_depth, "max_contact_points": self.max_contact_points,
            "template_vertices": self.template_vertices, "batch_size": self.batch_size,
            "query_points": self.query_points, "template_points": self.template_points,
            "surface_points": self.surface_points, "checkpoint_every": self.checkpoint_every,
            "log_every": self.log_every,
        }
        for name, value in sizes.items():
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"SSDConfig.{name} must be a positive integer, got {value!r}")
        widths = {"stn_point_widths": self.stn_point_widths, "stn_head_widths": self.stn_head_widths,
                  "pointnet_widths": self.pointnet_widths, "hyper_widths": self.hyper_widths}
        for name, value in widths.items():
            if len(value) == 0 or any(not isinstance(w, int) or w < 1 for w in value):
                raise ValueError(f"SSDConfig.{name} must be positive integers, got {value!r}")
        if self.template not in TEMPLATE_KINDS:
            raise ValueError(f"SSDConfig.template must be one of {', '.join(TEMPLATE_KINDS)}, got {self.template!r}")
        positive = {"template_radius": self.template_radius, "template_height": self.template_height,
                    "template_offset": self.template_offset,
                    "lr_object_codes": self.lr_object_codes, "lr_networks": self.lr_networks,
                    "object_code_init_std": self.object_code_init_std}
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"SSDConfig.{name} must be > 0, got {value!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"SSDConfig.lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if not (0 <= self.warmup_fraction < 1 and 0 <= self.final_lr_fraction <= 1):
            raise ValueError("SSDConfig: warmup_fraction must be in [0, 1) and final_lr_fraction in [0, 1]")
        if not isinstance(self.nominal_repeats, int) or self.nominal_repeats < 1:
            raise ValueError(f"SSDConfig.nominal_repeats must be a positive integer, got {self.nominal_repeats!r}")
        if self.epochs < 0 or self.trivial_contact_points < 0 or self.template_vec_weight < 0:
            raise ValueError("SSDConfig: epochs, trivial_contact_points and template_vec_weight must be >= 0")
        if not isinstance(self.od_frequency_bands, int) or self.od_frequency_bands < 0:
            raise ValueError(f"SSDConfig.od_frequency_bands must be an integer >= 0, got {self.od_frequency_bands!r}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise ValueError(f"SSDConfig.seed must be an integer in [0, 2^32), got {self.seed!r}")

    @property
    def force_widths(self) -> ForceEncoderWidths:
        """The force encoder's widths (``ssd_jax.layers``)."""
        return ForceEncoderWidths(self.stn_point_widths, self.stn_head_widths, self.pointnet_widths,
                                  self.contact_code_size, self.force_code_size)


PRESETS = {
    "paper": {},
    "cpu": {
        "lr_object_codes": 3e-3,
        "lr_networks": 1e-3,
        "lr_schedule": "cosine",
        "warmup_fraction": 0.05,
        "nominal_repeats": 4,
        "template_points": 512,
        "surface_points": 512,
        "template_radius": 0.25,  # a cylinder's, where ``template="cylinder"`` is set
        "template": "envelope",
        "template_offset": 0.1,
        "template_vec_weight": 1.0,
    },
    "smoke": {
        "stn_point_widths": (8, 16, 32),
        "stn_head_widths": (16, 8),
        "pointnet_widths": (8, 16, 8),
        "hyper_widths": (16,),
        "od_width": 16,
        "od_depth": 2,
        "template_vertices": 600,
        "epochs": 4,
        "batch_size": 4,
        "query_points": 64,
        "template_points": 64,
        "surface_points": 64,
        "checkpoint_every": 4,
        "log_every": 2,
    },
}


def preset(name: str, **overrides) -> SSDConfig:
    """The named preset's config with optional field overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown SSD preset {name!r}; choose from {', '.join(PRESETS)}")
    return dataclasses.replace(SSDConfig(), **{**PRESETS[name], **overrides})


def from_dict(fields: dict) -> SSDConfig:
    """A config from its saved JSON form (lists back to tuples)."""
    known = {f.name for f in dataclasses.fields(SSDConfig)}
    unknown = set(fields) - known
    if unknown:
        raise ValueError(f"saved SSD config has unknown fields: {', '.join(sorted(unknown))}")
    return SSDConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
