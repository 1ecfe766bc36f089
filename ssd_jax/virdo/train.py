"""VIRDO's two training stages on the shared training loop (``ssd_jax.training``).

Stage 1, ``pretrain``: Adam (lr 1e-4) on the object codes and the object SDF
hyper-network, one nominal scene per step, ``pretrain_epochs`` epochs over the
nominal scenes. As VIRDO's code does, the stage is validated every
``pretrain_validate_every`` epochs by marching cubes and stops once the mean
Chamfer of the nominal shapes falls below ``pretrain_stop_chamfer`` (when
that is set).

Stage 2, ``main``: the object codes and the object SDF network are frozen
(passed to the step as data, no gradient, no optimiser state); Adam (lr 5e-5)
on the force encoder and the deformation hyper-network, one deformed scene
per step, ``main_epochs`` epochs over the deformed scenes.

Each stage is a run of ``ssd_jax.training.run_training`` in its own directory
(``out_dir/pretrain``, ``out_dir/main``): config, orbax checkpoints, resume,
JSONL log, progress bar, NaN stop and wall time come from there.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ssd_jax import training
from ssd_jax.chamfer import one_way
from ssd_jax.data import Dataset
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from ssd_jax.virdo.config import VirdoConfig
from ssd_jax.virdo.data import pack, scene_batch
from ssd_jax.virdo.loss import main_loss, pretrain_loss
from ssd_jax.virdo.model import VirdoNetworks, parameter_counts
from ssd_jax.virdo.render import render_nominal

PRETRAIN_PARTS = ("object_codes", "object_net")
MAIN_PARTS = ("force_net", "deform_net")
EARLY_STOP_FILE = "early_stop.json"
VALIDATION_POINTS = 5600  # VIRDO's validation_3d compares 5,600 mesh vertices with 5,600 GT points


def _check_training_set(train: Dataset) -> None:
    for object_id in train.object_ids:
        if not any(s.object_id == object_id and s.is_nominal for s in train.scenes):
            raise ValueError(
                f"VIRDO needs the nominal shape of every object it trains on: object {object_id} "
                "has deformed scenes in the training set but no nominal scene"
            )


# Fields that stage 1 never reads: a pretraining run stays valid (and is resumed or reused)
# when only these change. The main-stage networks are drawn after the object networks, so
# their sizes do not change the object networks' initial values either.
MAIN_STAGE_FIELDS = (
    "contact_code_size", "force_code_size", "deform_hidden", "deform_hidden_layers", "k_cd",
    "main_epochs", "main_lr", "mesh_resolution", "render_chunk", "keep_largest_component",
    "narrow_band", "preset",
)


def _run_config(config: VirdoConfig, stage: str, seed: int, scenes) -> dict:
    """What makes a stage's run: the config (for stage 1, without MAIN_STAGE_FIELDS), the
    stage, the seed and the scenes trained on."""
    fields = dataclasses.asdict(config)
    if stage == "pretrain":
        fields = {k: v for k, v in fields.items() if k not in MAIN_STAGE_FIELDS}
    return {
        **fields,
        "stage": stage,
        "seed": seed,
        "scenes": [[s.object_id, s.deform_id] for s in scenes],
    }


def validation_chamfer(
    networks: VirdoNetworks, params, nominal_scenes, resolution: int, seed: int
) -> list[float]:
    """VIRDO's pretraining check per nominal scene: pytorch3d-convention Chamfer (sum of both
    one-way means) between 5,600 random mesh vertices and 5,600 random GT on-surface points;
    inf where marching cubes finds no surface."""
    rng = np.random.default_rng(seed)
    values = []
    for scene in nominal_scenes:
        mesh = render_nominal(networks, params, scene.object_id, resolution, networks.config.render_chunk)
        if isinstance(mesh, ReconstructionFailure):
            values.append(float("inf"))
            continue
        vertices = np.asarray(mesh.vertices, np.float32)
        target = scene.points[scene.on_surface]
        source = vertices[rng.permutation(len(vertices))[:VALIDATION_POINTS]]
        target = target[rng.permutation(len(target))[:VALIDATION_POINTS]]
        a, b = jnp.asarray(source), jnp.asarray(target)
        values.append(float(one_way(a, b) + one_way(b, a)))
    return values


def pretrain_step(networks: VirdoNetworks):
    """(jitted step, optimiser) of stage 1; the step's batch is {"data": pack(nominal
    scenes), "index": int32 scene row} and its trainable pytree the PRETRAIN_PARTS."""
    config = networks.config
    optimizer = optax.adam(config.pretrain_lr)

    def loss_fn(trainable, batch, rng):
        scene = scene_batch(batch["data"], None, batch["index"], rng, config.points_per_step)
        return pretrain_loss(trainable, {}, scene, networks)

    return training.make_train_step(loss_fn, optimizer), optimizer


def main_step(networks: VirdoNetworks):
    """(jitted step, optimiser) of stage 2; the step's batch is {"data": pack(deformed
    scenes, nominal rows), "nominal": pack(nominal scenes), "frozen": the trained
    PRETRAIN_PARTS, "index": int32 scene row} and its trainable pytree the MAIN_PARTS."""
    config = networks.config
    optimizer = optax.adam(config.main_lr)

    def loss_fn(trainable, batch, rng):
        scene = scene_batch(batch["data"], batch["nominal"], batch["index"], rng, config.points_per_step)
        return main_loss(trainable, batch["frozen"], scene, networks)

    return training.make_train_step(loss_fn, optimizer), optimizer


def _pretrain(networks, params, nominal_scenes, run_dir: Path, seed, fresh, progress):
    """Stage 1; returns (trained {'object_codes', 'object_net'}, train seconds, epochs done)."""
    config = networks.config
    packed = pack(nominal_scenes)
    per_epoch = packed.num_scenes
    step_fn, optimizer = pretrain_step(networks)
    state = training.create_state({k: params[k] for k in PRETRAIN_PARTS}, optimizer, seed)
    run_config = _run_config(config, "pretrain", seed, nominal_scenes)
    stop_path = run_dir / EARLY_STOP_FILE
    if fresh:
        stop_path.unlink(missing_ok=True)
    if stop_path.exists():
        total_epochs = json.loads(stop_path.read_text())["epochs"]
    else:
        total_epochs = config.pretrain_epochs
    check_every = config.pretrain_validate_every if config.pretrain_stop_chamfer is not None else None
    epochs_done = 0
    result = None
    while True:
        target = total_epochs if check_every is None else min(total_epochs, epochs_done + check_every)
        result = training.run_training(
            state, step_fn, lambda step: {"data": packed, "index": jnp.int32(step % per_epoch)},
            target * per_epoch, run_dir, run_config, steps_per_epoch=per_epoch,
            checkpoint_every=config.checkpoint_every, log_every=config.log_every * per_epoch,
            resume=not (fresh and epochs_done == 0), progress=progress, description="virdo pretrain",
        )
        state = result.state
        epochs_done = result.steps // per_epoch
        if epochs_done >= total_epochs or check_every is None:
            break
        cds = validation_chamfer(
            networks, {**params, **state.params}, nominal_scenes,
            config.pretrain_validate_resolution, seed,
        )
        with (run_dir / "validation.jsonl").open("a") as log:
            log.write(json.dumps({"epoch": epochs_done, "chamfer_sum": cds}) + "\n")
        if float(np.mean(cds)) < config.pretrain_stop_chamfer:
            stop_path.write_text(json.dumps({"epochs": epochs_done, "chamfer_sum": cds}) + "\n")
            break
    return state.params, result.train_seconds, epochs_done


def _main_train(networks, params, nominal_scenes, deformed_scenes, run_dir, seed, fresh, progress):
    """Stage 2; returns (trained {'force_net', 'deform_net'}, train seconds, epochs done)."""
    config = networks.config
    row_of_object = {s.object_id: i for i, s in enumerate(nominal_scenes)}
    nominal = pack(nominal_scenes)
    packed = pack(deformed_scenes, [row_of_object[s.object_id] for s in deformed_scenes])
    per_epoch = packed.num_scenes
    frozen = {k: params[k] for k in PRETRAIN_PARTS}
    step_fn, optimizer = main_step(networks)
    state = training.create_state({k: params[k] for k in MAIN_PARTS}, optimizer, seed + 1)
    result = training.run_training(
        state, step_fn,
        lambda step: {"data": packed, "nominal": nominal, "frozen": frozen,
                      "index": jnp.int32(step % per_epoch)},
        config.main_epochs * per_epoch, run_dir, _run_config(config, "main", seed, deformed_scenes),
        steps_per_epoch=per_epoch, checkpoint_every=config.checkpoint_every,
        log_every=config.log_every * per_epoch, resume=not fresh, progress=progress,
        description="virdo main",
    )
    return result.state.params, result.train_seconds, result.steps // per_epoch


def fit(
    train: Dataset,
    out_dir: str | Path,
    config: VirdoConfig,
    seed: int = 0,
    fresh: bool = False,
    progress: bool = True,
) -> TrainedModel:
    """Both stages on ``train``; resumes (or reuses) the runs in ``out_dir`` unless ``fresh``."""
    _check_training_set(train)
    out_dir = Path(out_dir)
    networks = VirdoNetworks(config)
    num_objects = max(train.object_ids) + 1
    counts = parameter_counts(config, num_objects)
    print(
        "VIRDO parameters: "
        + ", ".join(f"{part} {count:,}" for part, count in counts.items() if part != "total")
        + f"; total {counts['total']:,} ({counts['total'] / 1e6:.2f}M)"
    )
    params = networks.init(seed, num_objects)
    nominal_scenes = [s for s in train.scenes if s.is_nominal]
    deformed_scenes = [s for s in train.scenes if not s.is_nominal]
    shape_params, pretrain_seconds, pretrain_epochs = _pretrain(
        networks, params, nominal_scenes, out_dir / "pretrain", seed, fresh, progress
    )
    params = {**params, **shape_params}
    main_seconds, main_epochs = 0.0, 0
    if deformed_scenes and config.main_epochs > 0:
        main_params, main_seconds, main_epochs = _main_train(
            networks, params, nominal_scenes, deformed_scenes, out_dir / "main", seed, fresh, progress
        )
        params = {**params, **main_params}
    summary = {
        "params": counts,
        "pretrain_epochs": pretrain_epochs,
        "main_epochs": main_epochs,
        "pretrain_seconds": pretrain_seconds,
        "main_seconds": main_seconds,
        "points_per_step": config.points_per_step,
        "preset": config.preset,
    }
    (out_dir / "virdo_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return TrainedModel(
        method="virdo",
        params=params,
        config=config,
        num_params=counts["total"],
        train_seconds=pretrain_seconds + main_seconds,
        epochs=pretrain_epochs + main_epochs,
        out_dir=str(out_dir),
    )
