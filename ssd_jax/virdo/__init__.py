"""The VIRDO baseline (Wi et al. 2022) in JAX, as the method contract of ``ssd_jax.methods`` asks.

    model = fit(train, out_dir, preset="cpu", seed=0)     # resumes / reuses the runs in out_dir
    model = load(out_dir)                                 # a finished run, without its data
    meshes = reconstruct(model, test.scenes)              # marching cubes, one per scene
    mesh = render(model, object_id, contact, force)       # contact None: the nominal shape
    model = adapt(model, nominal_scene, deformed_scenes)  # a new object's code, every network frozen

Modules: ``config`` (VirdoConfig: a config per stage and for rendering, the
presets paper / cpu / smoke), ``model`` (hyper-networks, force encoder,
parameter counts), ``data`` (padded scenes, per-step batches), ``loss``
(VIRDO's loss terms), ``train`` (the two stages and the run on disk),
``reconstruct`` (marching cubes over [-1, 1]^3, meshes of scenes), ``estimate`` (VIRDO's inference:
the shape from a partial point cloud), ``adapt`` (a new object's code from its scenes).
"""

from __future__ import annotations

from pathlib import Path

from ssd_jax.data import Dataset
from ssd_jax.methods import TrainedModel
from ssd_jax.virdo import config as configs
from ssd_jax.virdo.adapt import adapt
from ssd_jax.virdo import train as _train
from ssd_jax.virdo.config import VirdoConfig
from ssd_jax.virdo.estimate import estimate
from ssd_jax.virdo.reconstruct import reconstruct, render

PRESETS = tuple(configs.PRESETS)


def fit(
    train: Dataset,
    out_dir: str | Path,
    preset: str | VirdoConfig = "cpu",
    seed: int = 0,
    fresh: bool = False,
    progress: bool = True,
    devices: int | None = None,
) -> TrainedModel:
    """Trains VIRDO on ``train`` (pretraining, then the main stage) into ``out_dir``.

    ``preset`` names a preset (``configs.preset(preset, seed=seed)``) or is a
    VirdoConfig, whose own seed is used (``seed`` is then not read). A
    finished run in ``out_dir`` with the same settings and scenes is reused,
    an unfinished one resumed; ``fresh`` starts over. ``devices``: local
    devices each step's query points are split among (None: all;
    ``ssd_jax.virdo.train``, "Data parallelism").
    """
    config = preset if isinstance(preset, VirdoConfig) else configs.preset(preset, seed=seed)
    return _train.fit(train, out_dir, config, fresh=fresh, progress=progress, devices=devices)


def load(run_dir: str | Path) -> TrainedModel:
    """The finished VIRDO run in ``run_dir`` (both stages' last checkpoints)."""
    return _train.load(run_dir)


__all__ = ["PRESETS", "VirdoConfig", "adapt", "configs", "estimate", "fit", "load", "reconstruct", "render"]
