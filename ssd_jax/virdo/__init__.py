"""The VIRDO baseline (Wi et al. 2022) in JAX, trained and evaluated by the shared harness.

Exports the method contract of ``ssd_jax.methods``:

    fit(train, out_dir, preset="cpu", seed=0, fresh=False, progress=True) -> TrainedModel
    reconstruct(model, scenes) -> list[trimesh.Trimesh | ReconstructionFailure]

Modules: ``config`` (VirdoConfig and the presets paper / cpu / smoke),
``model`` (hyper-networks, force encoder, parameter counts), ``loss``
(VIRDO's loss terms), ``data`` (padded scenes, per-step batches), ``train``
(the two stages), ``marching`` (marching cubes over [-1, 1]^3), ``render``
(meshes of scenes).
"""

from __future__ import annotations

from pathlib import Path

from ssd_jax.data import Dataset
from ssd_jax.methods import TrainedModel
from ssd_jax.virdo import config as configs
from ssd_jax.virdo import train as _train
from ssd_jax.virdo.config import VirdoConfig
from ssd_jax.virdo.render import reconstruct

__all__ = ["fit", "reconstruct", "VirdoConfig", "configs"]


def fit(
    train: Dataset,
    out_dir: str | Path,
    preset: str | VirdoConfig = "cpu",
    seed: int = 0,
    fresh: bool = False,
    progress: bool = True,
) -> TrainedModel:
    """Trains VIRDO on ``train`` (pretraining, then the main stage) into ``out_dir``.

    ``preset`` names a preset of ``ssd_jax.virdo.config`` or is a VirdoConfig.
    A finished run in ``out_dir`` with the same config and scenes is reused, an
    unfinished one resumed, unless ``fresh``.
    """
    config = preset if isinstance(preset, VirdoConfig) else configs.get(preset)
    return _train.fit(train, out_dir, config, seed=seed, fresh=fresh, progress=progress)
