"""The Shape-Space Deformer, as the method contract of ``ssd_jax.methods`` asks.

    model = fit(train, out_dir, preset="cpu", seed=0)     # resumes a run in out_dir
    model = fit(train, out_dir, devices=4)                # each batch split among 4 local devices
    model = load(out_dir)                                 # a trained run, without its data
    meshes = reconstruct(model, test.scenes)              # one watertight mesh per scene
    mesh = render(model, object_id, contact, force)
    answer = estimate(model, object_id, force, observed)  # contact unknown: from observed points
    answer = estimate(model, object_id, force, observed, strategy="template")  # ESTIMATE_STRATEGIES
    model = adapt(model, nominal_scene, deformed_scenes)  # a new object, the networks frozen

Modules: ``config`` (SSDConfig and presets), ``model`` (the networks),
``loss`` (the objective), ``train`` (the run on disk), ``reconstruct`` (the
template and its rendering), ``estimate`` (the shape from a partial point cloud, with or without
the training scenes the run keeps: ``ssd_jax.retrieval``), ``adapt`` (a new object's code fitted to
its scenes).
"""

from __future__ import annotations

from pathlib import Path

from ssd_jax.data import Dataset
from ssd_jax.methods import TrainedModel
from ssd_jax.ssd import config as configs
from ssd_jax.ssd.adapt import adapt
from ssd_jax.ssd.config import SSDConfig
from ssd_jax.ssd.estimate import STRATEGIES as ESTIMATE_STRATEGIES
from ssd_jax.ssd.estimate import estimate
from ssd_jax.ssd.reconstruct import reconstruct, render
from ssd_jax.ssd.train import load_run, train_ssd, trained_model

PRESETS = tuple(configs.PRESETS)


def fit(
    train: Dataset,
    out_dir: str | Path,
    preset: str | SSDConfig = "cpu",
    seed: int = 0,
    fresh: bool = False,
    progress: bool = True,
    devices: int | None = None,
) -> TrainedModel:
    """Trains SSD on ``train`` into ``out_dir``: a preset name (with ``seed``) or an SSDConfig.

    A finished run in ``out_dir`` with the same config and data is reused, an
    unfinished one resumed; ``fresh`` starts over. ``devices``: local devices
    each step's batch is split among (None: all; ``ssd_jax.ssd.train``, "Data
    parallelism").
    """
    config = preset if isinstance(preset, SSDConfig) else configs.preset(preset, seed=seed)
    return trained_model(train_ssd(train, out_dir, config, fresh=fresh, progress=progress, devices=devices))


def load(run_dir: str | Path) -> TrainedModel:
    """The latest checkpoint of the SSD run in ``run_dir``."""
    return trained_model(load_run(run_dir))


__all__ = ["ESTIMATE_STRATEGIES", "PRESETS", "SSDConfig", "adapt", "configs", "estimate", "fit", "load",
           "reconstruct", "render"]
