"""Training SSD on a dataset: input checks, padded device arrays, optimiser, and the run on disk.

A run directory holds (besides ``ssd_jax.training``'s ``config.json``,
``checkpoints/`` and ``log.jsonl``) ``trivial_contacts.npz``: the contact patch
of each object's nominal scene (the trivial deformation, zero force at a random
contact location: the paper, Sec. V-B), needed again to render nominal shapes;
and the training scenes' records (``ssd_jax.retrieval``: kept surfaces, with the
contact sets the force encoder saw and the forces), which the anchored state
estimate starts from.

    run = train_ssd(dataset, run_dir, config)           # resumes a run found there
    run = train_ssd(dataset, run_dir, config, devices=4)  # data-parallel on 4 local devices
    run = load_run(run_dir)                             # params + config + patches + records

Data parallelism (``ssd_jax.training``'s mesh). On one device nothing
changes. On several, each step's ``batch_size`` scenes are split among the
devices (each computes the loss of its share; jit sums the gradients), every
device holds the scene arrays of its process, and the parameters and
optimiser state are replicated. The batches are the same for every device
count of one process, so 1, 2 or 4 devices train the same run (to float
rounding) and a checkpoint of one device count resumes on another. A batch
that does not divide among the devices is refused (``DeviceCountError``),
not padded: a padded scene would change the batch mean.

Several processes (``ssd_jax.distributed``): the scenes are split into one
contiguous range per process (``process_scene_ranges``, balanced by the
epoch's entries), and each process builds and holds the arrays of its range
only. Each step's batch is the processes' shares side by side: process p
draws ``batch_size / processes`` scenes from its own range
(``slice_batches``: per epoch a permutation of each range's entries, all
drawn from one generator seeded by (seed, epoch), so with one process it is
exactly the one-device sampler). The run's ``config.json`` then records
``processes``: the batches depend on it, so such a run resumes only with as
many processes, while its checkpoints load anywhere.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import math
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
import trimesh
from scipy.spatial import cKDTree

from ssd_jax import retrieval, training
from ssd_jax.data import DataError, Dataset, Scene
from ssd_jax.data.fingerprint import data_fingerprint
from ssd_jax.data.checked_npz import OBJECT_ID_NAME, REAL, ArraySpec, read_arrays
from ssd_jax.data.packing import pad_contacts, pad_rows
from ssd_jax.io import write_atomically
from ssd_jax.methods import TrainedModel
from ssd_jax.retrieval import SceneRecords
from ssd_jax.scoring import EVAL_SURFACE_POINTS
from ssd_jax.ssd import loss as ssd_loss
from ssd_jax.ssd import model
from ssd_jax.ssd.config import SSDConfig, from_dict
from ssd_jax.ssd.reconstruct import contact_points
from ssd_jax.ssd.template import (TEMPLATES_FILE, cylinder_template, load_templates, object_templates,
                                  pad_vertices, save_templates, stacked_rows)

TRIVIAL_CONTACTS_FILE = "trivial_contacts.npz"
DEFAULT_TRIVIAL_PATCH = 16  # nominal patch size when the training set has no deformed scene


@dataclasses.dataclass(frozen=True)
class Run:
    """A trained (or partly trained) SSD run read back from its directory."""

    params: dict
    config: SSDConfig
    num_objects: int
    object_ids: tuple[int, ...]  # objects of the training set: the codes that were trained
    trivial_contacts: dict[int, np.ndarray]  # object id -> (K, 3) nominal contact patch
    templates: dict[int, trimesh.Trimesh]  # object id -> its template (``ssd_jax.ssd.template``)
    scene_memory: SceneRecords | None  # the training scenes (None: a run written before them)
    train_seconds: float
    steps: int
    epochs: float
    run_dir: Path


def check_training_set(dataset: Dataset) -> None:
    """Refuses a training set SSD cannot learn from, naming the scene and problem.

    ``Scene`` already refuses NaN/inf fields, empty surfaces, scenes without
    on-surface points and deformed scenes without contact points; this adds
    the checks of the set as a whole.
    """
    if not isinstance(dataset, Dataset):
        raise DataError(f"training set must be a Dataset, got {type(dataset).__name__}")
    if len(dataset) == 0:
        raise DataError("training set has no scenes")
    for scene in dataset:
        if not scene.is_nominal and not np.any(scene.force != 0.0):
            raise DataError(f"{scene.label}: deformed scene with zero force")
        if scene.is_nominal and scene.contact.shape[0] != 0:
            raise DataError(f"{scene.label}: a nominal scene must have no contact points")


def trivial_contacts(dataset: Dataset, config: SSDConfig) -> dict[int, np.ndarray]:
    """The nominal contact patch of every object: its ``k`` on-surface points nearest a random one.

    The centre is drawn from the object's nominal on-surface points (from its
    first scene if it has no nominal one) with a generator seeded by
    (config.seed, object id); ``k`` is ``config.trivial_contact_points`` or
    the median contact count of the deformed scenes.
    """
    counts = [s.contact.shape[0] for s in dataset.deformed()]
    size = config.trivial_contact_points or (int(np.median(counts)) if counts else DEFAULT_TRIVIAL_PATCH)
    patches = {}
    for object_id in dataset.object_ids:
        source = next((s for s in dataset if s.object_id == object_id and s.is_nominal), None)
        if source is None:
            source = next(s for s in dataset if s.object_id == object_id)
        surface_points = source.points[source.on_surface]
        rng = np.random.default_rng([config.seed, object_id])
        centre = surface_points[rng.integers(len(surface_points))]
        nearest = np.argsort(np.sum((surface_points - centre) ** 2, axis=1), kind="stable")
        patches[object_id] = surface_points[nearest[: min(size, len(surface_points))]]
    return patches


def template_closest(scene: Scene, template: trimesh.Trimesh, width: int) -> np.ndarray:
    """(width, 3) float32: the nearest of the scene's surface points to each vertex of its template,
    the rows past the template's vertices repeating the first (never drawn)."""
    _, nearest = cKDTree(scene.surface).query(np.asarray(template.vertices, np.float64))
    return pad_vertices(scene.surface[nearest].astype(np.float32), width)


def scene_rows(dataset: Dataset, patches: dict[int, np.ndarray], config: SSDConfig,
               rows: range | None = None, templates: dict[int, trimesh.Trimesh] | None = None) -> dict:
    """The training arrays of the scenes ``rows`` (None: all), numpy, with a leading scene axis,
    padded to the sizes of the whole dataset (so every process's rows have the same shapes).

    With ``config.template_vec_weight`` > 0 they also hold ``template_closest`` (S, V, 3), each
    scene's ``template_closest`` of its object's template (``templates``, required then)."""
    scenes = dataset.scenes
    chosen = scenes if rows is None else [scenes[k] for k in rows]
    contacts = [contact_points(s, patches, config.max_contact_points) for s in chosen]
    contact_size = max(len(contact_points(s, patches, config.max_contact_points)) for s in scenes)
    contact, contact_mask = pad_contacts(contacts, size=contact_size)
    closest_rows = {}
    if config.template_vec_weight > 0:
        if templates is None:
            raise ValueError("scene_rows: template_vec_weight > 0 needs the templates")
        width = max(len(templates[s.object_id].vertices) for s in scenes)
        closest_rows["template_closest"] = np.stack([template_closest(s, templates[s.object_id], width)
                                                     for s in chosen])
    return {**closest_rows,
        "object_id": np.array([s.object_id for s in chosen], np.int32),
        "points": pad_rows([s.points for s in chosen], max(len(s.points) for s in scenes)),
        "closest": pad_rows([s.closest for s in chosen], max(len(s.closest) for s in scenes)),
        "num_points": np.array([len(s.points) for s in chosen], np.int32),
        "surface": pad_rows([s.surface for s in chosen], max(len(s.surface) for s in scenes)),
        "num_surface": np.array([len(s.surface) for s in chosen], np.int32),
        "contact": contact,
        "contact_mask": contact_mask,
        "force": np.stack([s.force for s in chosen]).astype(np.float32),
    }


def scene_arrays(dataset: Dataset, patches: dict[int, np.ndarray], config: SSDConfig,
                 templates: dict[int, trimesh.Trimesh] | None = None) -> dict:
    """Every scene's training arrays (``scene_rows``), padded to common sizes, as device arrays with a
    leading scene axis."""
    return jax.device_put(scene_rows(dataset, patches, config, templates=templates))


def learning_rate(peak: float, config: SSDConfig, num_steps: int):
    """The learning rate at each optimiser step (an optax schedule) for a peak rate.

    ``constant``: the peak throughout (the paper). ``cosine``: a linear warm-up
    from 0 over the first ``warmup_fraction`` of the steps, then a half cosine
    from the peak down to ``final_lr_fraction`` of it at the last step.
    """
    if config.lr_schedule == "constant":
        return lambda count: jnp.asarray(peak, jnp.float32)
    warmup = max(1, round(config.warmup_fraction * num_steps)) if config.warmup_fraction > 0 else 0
    decay = max(1, num_steps - warmup)
    end = peak * config.final_lr_fraction

    def rate(count):
        count = jnp.asarray(count, jnp.float32)
        rising = peak * (count + 1) / max(warmup, 1)
        falling = end + (peak - end) * 0.5 * (1 + jnp.cos(jnp.pi * jnp.clip((count - warmup) / decay, 0, 1)))
        return jnp.where(count < warmup, rising, falling)

    return rate


def make_optimizer(config: SSDConfig, num_steps: int) -> optax.GradientTransformation:
    """Adam with two learning rates, object codes vs. F, Psi and OD, on the config's schedule."""
    labels = lambda params: {  # noqa: E731
        part: jax.tree_util.tree_map(lambda _: "codes" if part == "alpha" else "networks", value)
        for part, value in params.items()
    }
    return optax.multi_transform(
        {"codes": optax.adam(learning_rate(config.lr_object_codes, config, num_steps)),
         "networks": optax.adam(learning_rate(config.lr_networks, config, num_steps))},
        labels,
    )


def gather_scenes(scenes: dict, index: jax.Array) -> dict:
    """The batch's scenes, (batch_size, ...) per array. One device: ``scenes`` has a leading
    scene axis and ``index`` is (batch_size,). Data-parallel: ``scenes`` has a leading device
    axis before it (devices, S, ...), each device's own scene arrays, and ``index`` is (devices,
    batch_size / devices) rows of them; each device gathers its share from its own arrays, and the
    shares stay split over the devices, in order."""
    if index.ndim == 1:
        return jax.tree_util.tree_map(lambda a: a[index], scenes)
    shares = jax.vmap(lambda store, rows: jax.tree_util.tree_map(lambda a: a[rows], store))(scenes, index)
    return jax.tree_util.tree_map(lambda a: a.reshape((-1, *a.shape[2:])), shares)


def batch_loss(config: SSDConfig, params, batch: dict, key: jax.Array):
    """(loss, stats) of one step's batch: ``batch`` = {"scenes": scene_arrays(...),
    "template": the object codes' templates (``template.stacked_rows``), "index": (batch_size,) int32
    scene indices}, or their
    data-parallel forms (``gather_scenes``)."""
    scenes = gather_scenes(batch["scenes"], batch["index"])
    return ssd_loss.loss(params, config, scenes, batch["template"], key)


@functools.lru_cache(maxsize=4)
def train_step(config: SSDConfig, num_steps: int, mesh: jax.sharding.Mesh | None = None):
    """The jitted train step of a config, run length and device mesh (None: one device), built
    once per process so repeated runs reuse its compilation."""
    return training.make_train_step(functools.partial(batch_loss, config), make_optimizer(config, num_steps),
                                    mesh)


def epoch_pool(dataset: Dataset, config: SSDConfig) -> np.ndarray:
    """The scene indices one epoch visits: every deformed scene once, every nominal scene
    ``nominal_repeats`` times (6 nominal shapes among 150 scenes are otherwise rarely seen)."""
    return np.concatenate([[k] * (config.nominal_repeats if s.is_nominal else 1)
                           for k, s in enumerate(dataset)]).astype(np.int32)


def schedule(pool_size: int, config: SSDConfig) -> tuple[int, int]:
    """(steps per epoch, total steps): every epoch visits every entry of the pool at least once."""
    steps_per_epoch = max(1, math.ceil(pool_size / config.batch_size))
    return steps_per_epoch, config.epochs * steps_per_epoch


def batch_indices(step: int, pool: np.ndarray, config: SSDConfig) -> np.ndarray:
    """(batch_size,) int32 scene indices of a step: a fresh permutation of the epoch's pool per
    epoch, a pure function of the step."""
    return slice_batches(step, [pool], config)[0]


def slice_batches(step: int, pools: Sequence[np.ndarray], config: SSDConfig) -> list[np.ndarray]:
    """Each pool's (batch_size / len(pools),) int32 scene indices of a step, a pure function of the
    step: per epoch, a permutation of each pool (one generator seeded by (seed, epoch) draws them
    in turn), repeated or cut to the epoch's steps. One pool: ``batch_indices``."""
    steps_per_epoch, _ = schedule(sum(len(pool) for pool in pools), config)
    epoch, position = divmod(step, steps_per_epoch)
    share = config.batch_size // len(pools)
    rng = np.random.default_rng([config.seed, epoch])
    batches = []
    for pool in pools:
        order = np.resize(pool[rng.permutation(len(pool))], steps_per_epoch * share)
        batches.append(order[position * share : (position + 1) * share].astype(np.int32))
    return batches


def process_scene_ranges(pool: np.ndarray, num_scenes: int, processes: int) -> list[range]:
    """Each process's contiguous range of scene indices, cut where the pool's entries (``pool``:
    ``epoch_pool``) split most evenly; ``DeviceCountError`` when there are fewer scenes than
    processes."""
    if num_scenes < processes:
        raise training.DeviceCountError(
            f"{processes} processes need at least as many training scenes; the training set has {num_scenes}")
    entries = np.cumsum(np.bincount(pool, minlength=num_scenes))
    cuts = [0]
    for k in range(1, processes):
        cut = int(np.searchsorted(entries, entries[-1] * k / processes)) + 1
        cuts.append(min(max(cut, cuts[-1] + 1), num_scenes - (processes - k)))
    cuts.append(num_scenes)
    return [range(start, stop) for start, stop in zip(cuts[:-1], cuts[1:])]


def device_index_rows(shares: Sequence[np.ndarray], starts: Sequence[int], owners: Sequence[int]) -> np.ndarray:
    """(devices, per-device batch) int32 rows of the step's batch: ``shares[p]`` (process p's
    scene indices) cut into one row per device of p, in mesh order (``owners``: each device's
    process), as indices into p's own arrays (its range starts at ``starts[p]``)."""
    per_device = len(shares[0]) // owners.count(owners[0])
    rows = {p: iter((share - starts[p]).reshape(-1, per_device)) for p, share in enumerate(shares)}
    return np.stack([next(rows[owner]) for owner in owners]).astype(np.int32)


def run_record(config: SSDConfig, dataset: Dataset, processes: int = 1) -> dict:
    """What ``config.json`` holds: the SSD config and the facts of the training set it needs, and
    ``processes`` where several share the batches (one process: no such field)."""
    record = {
        "ssd": dataclasses.asdict(config),
        "num_objects": dataset.num_objects,
        "object_ids": list(dataset.object_ids),
        "num_scenes": len(dataset),
        "epoch_scenes": int(len(epoch_pool(dataset, config))),
        "data": data_fingerprint(dataset),
    }
    return record if processes == 1 else {**record, "processes": processes}


def fresh_state(config: SSDConfig, num_objects: int, num_steps: int) -> training.TrainState:
    """The train state at step 0: parameters from ``config.seed``, Adam initialised."""
    params = model.init(jax.random.PRNGKey(config.seed), config, num_objects)
    return training.create_state(params, make_optimizer(config, num_steps), config.seed + 1)


def train_ssd(
    dataset: Dataset,
    run_dir: str | Path,
    config: SSDConfig,
    fresh: bool = False,
    progress: bool = True,
    devices: int | None = None,
) -> Run:
    """Trains SSD on every scene of ``dataset`` into ``run_dir`` (resuming a run found there), on
    ``devices`` local devices of each process (None: all; the module docstring, "Data
    parallelism").

    The run directory is locked while it trains, and a run found there is
    resumed only with the same config and data (docs/training.md, "Run
    directories"); nothing is written into it before that is checked.
    """
    check_training_set(dataset)
    mesh = training.data_parallel_mesh(devices)
    training.check_divides(config.batch_size, mesh, f"SSD's batch_size {config.batch_size}")
    run_dir = Path(run_dir)
    with training.run_dir_lock(run_dir):
        return _train_locked(dataset, run_dir, config, fresh, progress, mesh)


def _train_locked(dataset: Dataset, run_dir: Path, config: SSDConfig, fresh: bool, progress: bool,
                  mesh: jax.sharding.Mesh | None) -> Run:
    """``train_ssd``'s body, run while the directory's lock is held."""
    record = run_record(config, dataset, jax.process_count())
    training.check_run_dir(run_dir, record, resume=not fresh)
    num_objects = dataset.num_objects
    patches = trivial_contacts(dataset, config)
    templates = object_templates(dataset, config)
    pool = epoch_pool(dataset, config)
    steps_per_epoch, num_steps = schedule(len(pool), config)
    state = fresh_state(config, num_objects, num_steps)
    counts = model.count_params(state.params)
    if progress and training.is_primary_process():
        print("SSD parameters: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()), flush=True)
    step_fn = train_step(config, num_steps, mesh)
    state = training.put_replicated(state, mesh)
    batches = step_batches(dataset, patches, templates, config, pool, mesh, progress)
    memory = scene_records(dataset, patches, config)
    if training.is_primary_process():
        save_trivial_contacts(patches, run_dir)
        if config.template != "cylinder":
            save_templates(templates, run_dir / TEMPLATES_FILE)
        retrieval.save_records(memory, run_dir / retrieval.RECORDS_FILE)
    result = training.run_training(
        state, step_fn, batches, num_steps, run_dir, record,
        steps_per_epoch=steps_per_epoch, checkpoint_every=config.checkpoint_every,
        log_every=config.log_every, resume=not fresh, progress=progress, description="SSD",
    )
    return Run(
        params=training.to_local(result.state.params), config=config, num_objects=num_objects,
        object_ids=dataset.object_ids, trivial_contacts=patches, templates=templates, scene_memory=memory,
        train_seconds=result.train_seconds, steps=result.steps,
        epochs=result.epochs, run_dir=run_dir,
    )


def step_batches(dataset: Dataset, patches: dict[int, np.ndarray], templates: dict[int, trimesh.Trimesh],
                 config: SSDConfig, pool: np.ndarray, mesh: jax.sharding.Mesh | None,
                 progress: bool = False) -> Callable[[int], dict]:
    """The step -> batch function training runs (``batch_loss``'s batch): one device holds every
    scene and each step's indices; on a mesh, each device holds its process's range of scenes, the
    template is replicated and each step's indices are split over the devices (``progress``: say
    which range a process holds, where there are several). ``templates``: each object's."""
    template_rows = stacked_rows(templates, dataset.num_objects)
    if mesh is None:
        data = scene_arrays(dataset, patches, config, templates)
        template = jax.device_put(template_rows)

        def batches(step: int) -> dict:
            index = batch_indices(step, pool, config)
            return {"scenes": data, "template": template, "index": index}

        return batches
    processes, me = jax.process_count(), jax.process_index()
    ranges = process_scene_ranges(pool, len(dataset), processes)
    pools = [pool[(pool >= r.start) & (pool < r.stop)] for r in ranges]
    longest = max(len(r) for r in ranges)
    mine = {name: np.concatenate([array, np.zeros((longest - len(array), *array.shape[1:]), array.dtype)])
            for name, array in scene_rows(dataset, patches, config, ranges[me], templates).items()}
    if progress and processes > 1:
        print(f"process {me} of {processes}: scenes {ranges[me].start} to {ranges[me].stop - 1} "
              f"({len(ranges[me])} of {len(dataset)}) on {len(jax.local_devices())} device(s)", flush=True)
    data = training.put_device_rows(lambda device: mine, mesh)
    template = training.put_replicated(template_rows, mesh)
    owners = [device.process_index for device in mesh.devices.flat]
    starts = [r.start for r in ranges]

    def batches(step: int) -> dict:
        rows = device_index_rows(slice_batches(step, pools, config), starts, owners)
        return {"scenes": data, "template": template, "index": training.put_device_rows(lambda j: rows[j], mesh)}

    return batches


def save_trivial_contacts(patches: dict[int, np.ndarray], run_dir: Path) -> None:
    """Writes the nominal contact patches (object id -> (K, 3)) into the run, atomically."""
    buffer = io.BytesIO()
    np.savez(buffer, **{str(k): v for k, v in patches.items()})
    write_atomically(run_dir / TRIVIAL_CONTACTS_FILE, lambda stream: stream.write(buffer.getvalue()))


def load_trivial_contacts(run_dir: str | Path) -> dict[int, np.ndarray]:
    """The run's nominal contact patch of every object: object id -> (K, 3); a DataError naming the file
    and entry where it is not such a file (``ssd_jax.data.checked_npz``)."""
    patches_path = Path(run_dir) / TRIVIAL_CONTACTS_FILE
    if not patches_path.exists():
        raise FileNotFoundError(f"{patches_path}: missing (the run's nominal contact patches)")
    stored = read_arrays(patches_path, {}, pattern=(OBJECT_ID_NAME, ArraySpec(REAL, (None, 3))),
                         kind="file of contact patches")
    return {int(k): v for k, v in stored.items()}


def load_run_templates(run_dir: Path, config: SSDConfig, object_ids: Sequence[int]) -> dict[int, trimesh.Trimesh]:
    """The run's template of every trained object: the config's cylinder, or the envelopes kept in
    ``TEMPLATES_FILE`` (an error naming the file where they are missing or do not cover every
    trained object)."""
    if config.template == "cylinder":
        shared = cylinder_template(config.template_vertices, config.template_radius, config.template_height)
        return {object_id: shared for object_id in object_ids}
    path = run_dir / TEMPLATES_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (the run's {config.template} templates)")
    templates = load_templates(path)
    missing = sorted(set(object_ids) - set(templates))
    if missing:
        raise DataError(f"{path}: no template for trained object(s) {', '.join(map(str, missing))}")
    return templates


def scene_records(dataset: Dataset, patches: dict[int, np.ndarray], config: SSDConfig) -> SceneRecords:
    """The records of every scene of ``dataset`` (``EVAL_SURFACE_POINTS`` kept, drawn with
    ``config.seed``), each with the contact set the force encoder sees (a nominal scene's: its
    object's patch of ``patches``)."""
    contacts = [contact_points(s, patches, config.max_contact_points) for s in dataset]
    return retrieval.build_records(dataset, EVAL_SURFACE_POINTS, config.seed, contacts)


def load_scene_records(run_dir: Path) -> SceneRecords | None:
    """The run's records; None for a run written without them."""
    path = run_dir / retrieval.RECORDS_FILE
    return retrieval.load_records(path) if path.is_file() else None


def _read_record(run_dir: Path) -> tuple[SSDConfig, int, tuple[int, ...], int]:
    """(config, object count, trained object ids, scenes per epoch) from the run's
    ``config.json``; an error naming the file and field where it is not an SSD run's record."""
    path = run_dir / training.CONFIG_FILE
    record = training.load_saved_config(run_dir)
    if not isinstance(record.get("ssd"), dict):
        raise training.RunDirectoryError(f"{path}: not an SSD run (no 'ssd' section)")
    try:
        config = from_dict(record["ssd"])
        num_objects = int(record["num_objects"])
        object_ids = tuple(int(i) for i in record.get("object_ids", range(num_objects)))
        epoch_scenes = int(record.get("epoch_scenes", record["num_scenes"]))
    except KeyError as missing:
        raise training.RunDirectoryError(f"{path}: field {missing} is missing") from None
    except (TypeError, ValueError) as error:
        raise training.RunDirectoryError(f"{path}: {error}") from None
    return config, num_objects, object_ids, epoch_scenes


def load_run(run_dir: str | Path) -> Run:
    """The newest readable checkpoint of an SSD run, with its config, nominal contact patches and
    scene records.

    The restore's template is abstract (shapes and dtypes from
    ``jax.eval_shape``): no parameters are initialised only to be replaced.
    """
    run_dir = Path(run_dir)
    config, num_objects, object_ids, epoch_scenes = _read_record(run_dir)
    steps_per_epoch, num_steps = schedule(epoch_scenes, config)
    template = jax.eval_shape(lambda: fresh_state(config, num_objects, num_steps))
    restored = training.restore_latest(run_dir, template)
    if restored is None:
        raise FileNotFoundError(f"{run_dir}: no checkpoint yet")
    state, train_seconds = restored
    patches = load_trivial_contacts(run_dir)
    epochs = int(state.step) / steps_per_epoch
    templates = load_run_templates(run_dir, config, object_ids)
    return Run(
        params=state.params, config=config, num_objects=num_objects,
        object_ids=object_ids, trivial_contacts=patches, templates=templates,
        scene_memory=load_scene_records(run_dir),
        train_seconds=train_seconds, steps=int(state.step), epochs=epochs, run_dir=run_dir,
    )


def trained_model(run: Run) -> TrainedModel:
    """The method contract's view of a run."""
    return TrainedModel(
        method="ssd",
        params=run.params,
        config=run.config,
        num_params=model.count_params(run.params)["total"],
        train_seconds=run.train_seconds,
        epochs=int(round(run.epochs)),
        out_dir=str(run.run_dir),
        extras={"trivial_contacts": run.trivial_contacts, "trained_objects": frozenset(run.object_ids),
                "templates": run.templates, "scene_memory": run.scene_memory},
    )
