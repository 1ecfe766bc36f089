"""VIRDO's two training stages on the shared loop (``ssd_jax.training``), and the run on disk.

Stage 1, ``pretrain``: Adam (``config.pretrain.lr``, VIRDO 1e-4) on the object
codes and the object SDF hyper-network, one nominal scene per step,
``config.pretrain.epochs`` epochs over the nominal scenes. As VIRDO's code
does, the stage is validated every ``validate_every`` epochs by marching
cubes and stops once the mean Chamfer of the nominal shapes falls below
``stop_chamfer`` (when that is set).

Stage 2, ``main``: the object codes and the object SDF network are frozen
(passed to the step as data, no gradient, no optimiser state); Adam
(``config.main.lr``, VIRDO 5e-5) on the force encoder and the deformation
hyper-network, one deformed scene per step, ``config.main.epochs`` epochs
over the deformed scenes.

Each stage is a run of ``ssd_jax.training.run_training`` in its own directory
(``out_dir/pretrain``, ``out_dir/main``): config, orbax checkpoints, resume,
JSONL log, progress bar, NaN stop and wall time come from there. A stage's
``config.json`` is its identity record: its own config's fields, the seed,
the object count and a fingerprint of the scenes it trains on, and
``identity``, a hash of those; the main stage's record holds the pretraining
identity too. So a pretraining run is resumed or reused whenever only
main-stage or rendering settings change (copy ``pretrain/`` into another run
folder and it is reused there), and any change to what stage 1 reads makes
both stages new runs. ``out_dir/virdo_run.json``, written when both stages
are done, holds the whole config, the trained object ids and the run's facts,
so that ``load(out_dir)`` reads the run back without its dataset.

Data parallelism (``fit(..., devices=N)``, ``ssd_jax.training``'s mesh).
VIRDO's step is one scene, as its code's, so what is split among the devices
is the step's query points (``points_per_step``, or every point of the scene
with ``points_per_step=None``): each device evaluates the networks on its
share, and jit gathers what the whole-scene terms need (the correspondence
Chamfer) and sums the gradients. The batches, and so the run, are the same
for every device count (to float rounding); on one device nothing changes.
A ``points_per_step`` that does not divide among the devices is refused
(``DeviceCountError``) before anything is built; with every point, the
scenes' padded rows are padded further to a multiple of the device count
(masked rows, which no term counts). Every device, and every process of a multi-process job, holds all
of the stage's scenes (they are few: one object's nominal and deformed
shapes). With several processes, the first writes the files besides the
checkpoints (``validation.jsonl``, ``early_stop.json``, ``virdo_run.json``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ssd_jax import training
from ssd_jax.chamfer import one_way
from ssd_jax.data import DataError, Dataset, Scene
from ssd_jax.data.fingerprint import data_fingerprint
from ssd_jax.methods import ReconstructionFailure, TrainedModel
from ssd_jax.virdo import model
from ssd_jax.virdo.config import RenderConfig, VirdoConfig, from_dict, to_dict
from ssd_jax.virdo.data import PackedScenes, SceneBatch, pack, scene_batch, surface_first
from ssd_jax.virdo.loss import main_loss, pretrain_loss
from ssd_jax.virdo.reconstruct import render_nominal
from ssd_jax.io import read_json, write_json

PRETRAIN_PARTS = ("object_codes", "object_net")
MAIN_PARTS = ("force_net", "deform_net")
PRETRAIN_DIR = "pretrain"
MAIN_DIR = "main"
RUN_FILE = "virdo_run.json"
EARLY_STOP_FILE = "early_stop.json"
SUMMARY_FIELDS = ("config", "num_objects", "object_ids", "params", "pretrain_identity", "main_identity",
                  "pretrain_epochs", "main_epochs", "pretrain_seconds", "main_seconds")  # RUN_FILE's
VALIDATION_POINTS = 5600  # VIRDO's validation_3d compares 5,600 mesh vertices with 5,600 GT points


def check_training_set(train: Dataset) -> None:
    """Refuses a training set VIRDO cannot learn from: no scenes, or an object without its nominal
    scene (stage 2 warps each deformed shape onto its object's nominal one)."""
    if len(train) == 0:
        raise DataError("VIRDO: the training set has no scenes")
    for object_id in train.object_ids:
        if not any(s.object_id == object_id and s.is_nominal for s in train.scenes):
            raise DataError(
                f"VIRDO needs the nominal shape of every object it trains on: object {object_id} "
                "has deformed scenes in the training set but no nominal scene"
            )


def _with_identity(record: dict) -> dict:
    """``record`` plus ``identity``: a hash of its JSON form."""
    text = json.dumps(record, sort_keys=True)
    return {**record, "identity": hashlib.sha256(text.encode()).hexdigest()[:16]}


def pretrain_record(config: VirdoConfig, scenes: str, num_objects: int) -> dict:
    """Stage 1's identity record: its config's fields, the seed, the object count and the
    ``data_fingerprint`` of the nominal scenes."""
    return _with_identity({
        **dataclasses.asdict(config.pretrain), "stage": PRETRAIN_DIR, "seed": config.seed,
        "num_objects": num_objects, "scenes": scenes,
    })


def main_record(config: VirdoConfig, pretrain_identity: str, scenes: str) -> dict:
    """Stage 2's identity record: its config's fields, the pretraining identity, the seed and
    the ``data_fingerprint`` of the deformed scenes (the nominal ones are in the pretraining
    identity)."""
    return _with_identity({
        **dataclasses.asdict(config.main), "stage": MAIN_DIR,
        "seed": config.seed, "pretrain_identity": pretrain_identity, "scenes": scenes,
    })


def validation_chamfer(params: model.Params, config: VirdoConfig,
                       nominal_scenes: Sequence[Scene]) -> list[float]:
    """VIRDO's pretraining check per nominal scene: pytorch3d-convention Chamfer (sum of both
    one-way means) between 5,600 random mesh vertices and 5,600 random GT on-surface points,
    on the dense ``validate_resolution`` grid; inf where marching cubes finds no surface."""
    rng = np.random.default_rng(config.seed)
    grid = RenderConfig(resolution=config.pretrain.validate_resolution, chunk=config.render.chunk)
    values = []
    for scene in nominal_scenes:
        mesh = render_nominal(params, scene.object_id, grid)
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


def split_points(scene: SceneBatch, mesh: jax.sharding.Mesh | None) -> SceneBatch:
    """The step's query points (points, sdf, normals, mask: (N, ...)) split among the devices of
    ``mesh``, N / devices each; ``scene`` itself without a mesh."""
    if mesh is None:
        return scene
    split = lambda array: jax.lax.with_sharding_constraint(array, training.split_rows(mesh))  # noqa: E731
    return scene.replace(points=split(scene.points), sdf=split(scene.sdf), normals=split(scene.normals),
                         mask=split(scene.mask))


def check_point_split(config: VirdoConfig, mesh: jax.sharding.Mesh | None) -> None:
    """Refuses (``DeviceCountError``, naming the config field) a stage whose ``points_per_step``
    does not divide among the devices of ``mesh``."""
    for name, stage in (("pretrain", config.pretrain), ("main", config.main)):
        if stage.points_per_step is not None:
            training.check_divides(stage.points_per_step, mesh,
                                   f"VIRDO's {name}.points_per_step {stage.points_per_step}")


def step_rows(packed: PackedScenes, mesh: jax.sharding.Mesh | None, points_per_step: int | None) -> PackedScenes:
    """``packed`` ready for a step on ``mesh``: where the step takes every row (``points_per_step``
    None or at least the rows), its rows surface-first (``ssd_jax.virdo.data.surface_first``), the
    surface rows and all rows padded with masked rows to a multiple of the devices
    (``check_point_split`` makes a smaller ``points_per_step`` divide among them)."""
    if points_per_step is not None and points_per_step < packed.points.shape[1]:
        return packed
    return surface_first(packed, training.devices_of(mesh))


def scene_index(step: int, per_epoch: int, mesh: jax.sharding.Mesh | None) -> jax.Array:
    """The int32 scene row of a step: scenes in order, one per step (replicated on a mesh)."""
    if mesh is None:
        return jnp.int32(step % per_epoch)
    return training.put_replicated(np.int32(step % per_epoch), mesh)


@functools.lru_cache(maxsize=4)
def pretrain_step(config: VirdoConfig, mesh: jax.sharding.Mesh | None = None):
    """(jitted step, optimiser) of stage 1 on ``mesh`` (None: one device); the step's batch is
    {"data": pack(nominal scenes), "index": int32 scene row} and its trainable pytree the
    PRETRAIN_PARTS."""
    optimizer = optax.adam(config.pretrain.lr)

    def loss_fn(trainable, batch, rng):
        scene = scene_batch(batch["data"], None, batch["index"], rng,
                            config.pretrain.points_per_step)
        return pretrain_loss(trainable, {}, split_points(scene, mesh), config)

    return training.make_train_step(loss_fn, optimizer, mesh), optimizer


@functools.lru_cache(maxsize=4)
def main_step(config: VirdoConfig, mesh: jax.sharding.Mesh | None = None):
    """(jitted step, optimiser) of stage 2 on ``mesh`` (None: one device); the step's batch is
    {"data": pack(deformed scenes, nominal rows), "nominal": pack(nominal scenes), "frozen": the
    trained PRETRAIN_PARTS, "index": int32 scene row} and its trainable pytree the MAIN_PARTS."""
    optimizer = optax.adam(config.main.lr)

    def loss_fn(trainable, batch, rng):
        scene = scene_batch(batch["data"], batch["nominal"], batch["index"], rng,
                            config.main.points_per_step)
        return main_loss(trainable, batch["frozen"], split_points(scene, mesh), config)

    return training.make_train_step(loss_fn, optimizer, mesh), optimizer


def _pretrain(config: VirdoConfig, params, nominal_scenes, num_objects: int, run_dir: Path,
              fresh: bool, progress: bool, mesh: jax.sharding.Mesh | None):
    """Stage 1; returns (trained {'object_codes', 'object_net'}, record, train seconds, epochs)."""
    stage = config.pretrain
    packed = step_rows(pack(nominal_scenes), mesh, stage.points_per_step)
    per_epoch = packed.num_scenes
    packed = training.put_replicated(packed, mesh)
    step_fn, optimizer = pretrain_step(config, mesh)
    state = training.create_state({k: params[k] for k in PRETRAIN_PARTS}, optimizer, config.seed)
    state = training.put_replicated(state, mesh)
    record = pretrain_record(config, data_fingerprint(nominal_scenes), num_objects)
    stop_path = run_dir / EARLY_STOP_FILE
    if fresh and training.is_primary_process():
        stop_path.unlink(missing_ok=True)
    total_epochs = stage.epochs
    if stop_path.exists():  # a run that stopped early stays stopped
        total_epochs = read_json(stop_path)["epochs"]
    check_every = stage.validate_every if stage.stop_chamfer is not None else None
    epochs_done = 0
    while True:
        target = total_epochs
        if check_every is not None:
            target = min(total_epochs, epochs_done + check_every)
        result = training.run_training(
            state, step_fn, lambda step: {"data": packed, "index": scene_index(step, per_epoch, mesh)},
            target * per_epoch, run_dir, record, steps_per_epoch=per_epoch,
            checkpoint_every=stage.checkpoint_every, log_every=stage.log_every * per_epoch,
            resume=not (fresh and epochs_done == 0), progress=progress,
            description="virdo pretrain",
        )
        state = result.state
        epochs_done = result.steps // per_epoch
        if epochs_done >= total_epochs or check_every is None:
            break
        cds = validation_chamfer({**params, **training.to_local(state.params)}, config, nominal_scenes)
        if training.is_primary_process():
            with (run_dir / "validation.jsonl").open("a") as log:
                log.write(json.dumps({"epoch": epochs_done, "chamfer_sum": cds}) + "\n")
        if float(np.mean(cds)) < stage.stop_chamfer:
            if training.is_primary_process():
                stop_path.write_text(json.dumps({"epochs": epochs_done, "chamfer_sum": cds}) + "\n")
            break
    return training.to_local(state.params), record, result.train_seconds, epochs_done


def _main_train(config: VirdoConfig, params, pretrain_identity: str, nominal_scenes,
                deformed_scenes, run_dir: Path, fresh: bool, progress: bool, mesh: jax.sharding.Mesh | None):
    """Stage 2; returns (trained {'force_net', 'deform_net'}, record, train seconds, epochs)."""
    stage = config.main
    row_of_object = {s.object_id: i for i, s in enumerate(nominal_scenes)}
    nominal = training.put_replicated(step_rows(pack(nominal_scenes), None, stage.points_per_step), mesh)
    packed = step_rows(pack(deformed_scenes, [row_of_object[s.object_id] for s in deformed_scenes]), mesh,
                       stage.points_per_step)
    per_epoch = packed.num_scenes
    packed = training.put_replicated(packed, mesh)
    frozen = training.put_replicated({k: params[k] for k in PRETRAIN_PARTS}, mesh)
    step_fn, optimizer = main_step(config, mesh)
    state = training.create_state({k: params[k] for k in MAIN_PARTS}, optimizer, config.seed + 1)
    state = training.put_replicated(state, mesh)
    record = main_record(config, pretrain_identity, data_fingerprint(deformed_scenes))
    result = training.run_training(
        state, step_fn,
        lambda step: {"data": packed, "nominal": nominal, "frozen": frozen,
                      "index": scene_index(step, per_epoch, mesh)},
        stage.epochs * per_epoch, run_dir, record, steps_per_epoch=per_epoch,
        checkpoint_every=stage.checkpoint_every, log_every=stage.log_every * per_epoch,
        resume=not fresh, progress=progress, description="virdo main",
    )
    return training.to_local(result.state.params), record, result.train_seconds, result.steps // per_epoch


def fit(train: Dataset, out_dir: str | Path, config: VirdoConfig, fresh: bool = False,
        progress: bool = True, devices: int | None = None) -> TrainedModel:
    """Both stages on ``train``; resumes (or reuses) the runs in ``out_dir`` unless ``fresh``.

    With no deformed scene, or ``config.main.epochs == 0``, stage 2 is skipped
    and the force and deformation networks keep their initial values.
    ``out_dir`` is locked while it trains (``ssd_jax.training.run_dir_lock``).
    ``devices``: local devices each step's query points are split among (None:
    all; the module docstring, "Data parallelism").
    """
    check_training_set(train)
    mesh = training.data_parallel_mesh(devices)
    check_point_split(config, mesh)
    out_dir = Path(out_dir)
    with training.run_dir_lock(out_dir):
        return _fit_locked(train, out_dir, config, fresh, progress, mesh)


def _fit_locked(train: Dataset, out_dir: Path, config: VirdoConfig, fresh: bool,
                progress: bool, mesh: jax.sharding.Mesh | None) -> TrainedModel:
    """``fit``'s body, run while the directory's lock is held."""
    num_objects = train.num_objects
    counts = model.parameter_counts(config, num_objects)
    if progress and training.is_primary_process():
        print(
            "VIRDO parameters: "
            + ", ".join(f"{part} {count:,}" for part, count in counts.items() if part != "total")
            + f"; total {counts['total']:,} ({counts['total'] / 1e6:.2f}M)", flush=True,
        )
    params = model.fresh_params(config, num_objects)
    nominal_scenes = [s for s in train.scenes if s.is_nominal]
    deformed_scenes = [s for s in train.scenes if not s.is_nominal]
    shape_params, pretrain, pretrain_seconds, pretrain_epochs = _pretrain(
        config, params, nominal_scenes, num_objects, out_dir / PRETRAIN_DIR, fresh, progress, mesh
    )
    params = {**params, **shape_params}
    main_identity, main_seconds, main_epochs = None, 0.0, 0
    if deformed_scenes and config.main.epochs > 0:
        main_params, main, main_seconds, main_epochs = _main_train(
            config, params, pretrain["identity"], nominal_scenes, deformed_scenes,
            out_dir / MAIN_DIR, fresh, progress, mesh,
        )
        params = {**params, **main_params}
        main_identity = main["identity"]
    summary = {
        "config": to_dict(config),
        "num_objects": num_objects,
        "object_ids": list(train.object_ids),
        "params": counts,
        "pretrain_identity": pretrain["identity"],
        "main_identity": main_identity,
        "pretrain_epochs": pretrain_epochs,
        "main_epochs": main_epochs,
        "pretrain_seconds": pretrain_seconds,
        "main_seconds": main_seconds,
    }
    if training.is_primary_process():
        write_json(summary, out_dir / RUN_FILE)
    return trained_model(params, config, summary, out_dir)


def _check_stage_record(run_dir: Path, identity: str, expected: Callable[[str], dict]) -> None:
    """Refuses a stage's run unless its record has ``identity`` (the one RUN_FILE names) and is
    ``expected(its scenes fingerprint)``, the record that RUN_FILE's config gives, so that an
    edited RUN_FILE is refused naming the fields."""
    record = training.load_saved_config(run_dir)
    summary_path = run_dir.parent / RUN_FILE
    if record.get("identity") != identity:
        raise training.RunMismatchError(
            f"{run_dir}: holds stage run {record.get('identity')}, not the {identity} that "
            f"{summary_path} names (was it retrained with other settings?)"
        )
    without_identity = lambda fields: {k: v for k, v in fields.items() if k != "identity"}  # noqa: E731
    differences = training.config_differences(without_identity(record),
                                              without_identity(expected(record.get("scenes", ""))))
    if differences:
        raise training.RunMismatchError(
            f"{summary_path}: its config is not the one {run_dir} was trained with (stage record -> "
            f"{RUN_FILE}: {'; '.join(differences[:4])}); restore the file or train again"
        )


def _restore_stage(run_dir: Path, params, optimizer, seed: int) -> dict:
    """The final parameters of a stage's run (``params``: the template of its trained parts)."""
    template = training.create_state(params, optimizer, seed)
    restored = training.restore_latest(run_dir, template)
    if restored is None:
        raise FileNotFoundError(f"{run_dir}: no checkpoint")
    return restored[0].params


def load(run_dir: str | Path) -> TrainedModel:
    """A finished VIRDO run read back from ``run_dir`` (no dataset needed)."""
    run_dir = Path(run_dir)
    summary, config = _read_summary(run_dir)
    num_objects = int(summary["num_objects"])
    _check_stage_record(run_dir / PRETRAIN_DIR, summary["pretrain_identity"],
                        lambda scenes: pretrain_record(config, scenes, num_objects))
    if summary["main_identity"] is not None:
        _check_stage_record(run_dir / MAIN_DIR, summary["main_identity"],
                            lambda scenes: main_record(config, summary["pretrain_identity"], scenes))
    params = model.fresh_params(config, num_objects)
    params.update(_restore_stage(run_dir / PRETRAIN_DIR, {k: params[k] for k in PRETRAIN_PARTS},
                                 pretrain_step(config)[1], config.seed))
    if summary["main_identity"] is not None:
        params.update(_restore_stage(run_dir / MAIN_DIR, {k: params[k] for k in MAIN_PARTS},
                                     main_step(config)[1], config.seed + 1))
    return trained_model(params, config, summary, run_dir)


def _read_summary(run_dir: Path) -> tuple[dict, VirdoConfig]:
    """RUN_FILE's document and its config; an error naming the file where it is not one."""
    path = run_dir / RUN_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing (not a finished VIRDO run)")
    try:
        summary = read_json(path)
    except ValueError as error:
        raise training.RunDirectoryError(str(error)) from None
    missing = [key for key in SUMMARY_FIELDS if not isinstance(summary, dict) or key not in summary]
    if missing:
        raise training.RunDirectoryError(f"{path}: missing field(s) {', '.join(missing)}")
    try:
        return summary, from_dict(summary["config"])
    except (TypeError, ValueError, AttributeError) as error:
        raise training.RunDirectoryError(f"{path}: field 'config': {error}") from None


def trained_model(params: model.Params, config: VirdoConfig, summary: dict,
                  out_dir: Path) -> TrainedModel:
    """The method contract's view of a run (``summary``: the ``RUN_FILE`` document)."""
    return TrainedModel(
        method="virdo",
        params=params,
        config=config,
        num_params=int(summary["params"]["total"]),
        train_seconds=float(summary["pretrain_seconds"] + summary["main_seconds"]),
        epochs=int(summary["pretrain_epochs"] + summary["main_epochs"]),
        out_dir=str(out_dir),
        extras={"trained_objects": frozenset(summary["object_ids"])},
    )
