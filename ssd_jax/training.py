"""The training machinery every method shares: state, step, loop, checkpoints, run folder, device mesh.

    state = create_state(params, optimizer, seed)             # TrainState(params, opt_state, step, rng)
    step_fn = make_train_step(loss_fn, optimizer, mesh=None)  # jitted (state, batch) -> (state, stats)
    result = run_training(state, step_fn, batches_fn, num_steps, run_dir, config)
    restore_latest(run_dir, state_template)                   # (TrainState, train_seconds) | None
    with run_dir_lock(run_dir): ...                           # the lock run_training holds (re-entrant)
    mesh = data_parallel_mesh(devices)                        # None for one device of one process

``loss_fn(params, batch, rng) -> (loss, stats)``; ``batches_fn`` is a pure
function of the step, so that a resumed run sees the same batches.
``run_training`` resumes from the newest readable checkpoint of ``run_dir``
(``resume=False``: starts over) and writes ``config.json`` (a resumed run
must ask for the same one), ``checkpoints/`` (orbax), ``log.jsonl`` and
``run.lock``. A non-finite loss raises ``NonFiniteLossError`` and a
checkpoint that cannot be written ``CheckpointWriteError``, each naming the
step and the last good checkpoint; every refusal of a run folder is a
``RunDirectoryError`` (a ``ValueError``) with a one-line message naming the
directory or file. The rules of run folders, checkpoints and several
processes: docs/training.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import fcntl
import json
import logging
import math
import os
import re
import shutil
import socket
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from ssd_jax.io import read_json, write_text

CONFIG_FILE = "config.json"
LOG_FILE = "log.jsonl"
CHECKPOINT_DIR = "checkpoints"
UNREADABLE_DIR = "unreadable_checkpoints"
LOCK_FILE = "run.lock"
CHECKPOINTS_KEPT = 2
DIFFERENCES_SHOWN = 4  # fields named in a mismatch message; the rest are counted
MESH_AXIS = "data"  # the data-parallel mesh's one axis: batches are split along it


class RunDirectoryError(ValueError):
    """A run directory that cannot be used as asked; the message names the directory or file."""


class RunMismatchError(RunDirectoryError):
    """A run directory holds a run with another config (or none recorded) than the one asked for."""


class RunLockedError(RunDirectoryError):
    """Another training holds the run directory's lock."""


class CheckpointError(RunDirectoryError):
    """No checkpoint of a run can be read."""


class CheckpointFallbackWarning(UserWarning):
    """The newest checkpoint was unreadable; an older one was restored (both are named)."""


class NonFiniteLossError(FloatingPointError):
    """Training produced a NaN/inf loss or parameters; the message names the step and checkpoint."""


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (a full disk, say); the message names the step, the reason and
    the last good checkpoint."""


class DeviceCountError(ValueError):
    """A device count training cannot use: more devices than a process has, or a batch that does
    not divide among them; the message names the option and the batch."""


@flax.struct.dataclass
class TrainState:
    """Everything training changes: parameters, optimiser state, step counter, random key."""

    params: Any
    opt_state: Any
    step: jax.Array  # int32 scalar: optimiser steps taken
    rng: jax.Array  # uint32 (2,): raw PRNG key, split once per step


@dataclasses.dataclass(frozen=True)
class TrainingResult:
    """What ``run_training`` returns."""

    state: TrainState
    train_seconds: float  # wall time of the kept steps, summed over sessions
    steps: int  # optimiser steps in the final state
    epochs: float  # steps / steps_per_epoch (NaN when steps_per_epoch is unknown)


def with_new_code_row(codes: jax.Array, object_id: int, trained_objects) -> jax.Array:
    """A code table (n, d) with a row for ``object_id`` (grown to ``object_id + 1`` rows if needed),
    set to the mean of the ``trained_objects``' rows: a new object's starting code when it is
    fitted with the networks frozen (rows of objects never trained keep their values and stay out)."""
    rows = max(codes.shape[0], object_id + 1)
    grown = jnp.zeros((rows, codes.shape[1]), codes.dtype).at[: codes.shape[0]].set(codes)
    start = jnp.mean(codes[jnp.asarray(sorted(trained_objects), jnp.int32)], axis=0)
    return grown.at[object_id].set(start)


def adam_scan(loss_fn: Callable[[Any, jax.Array], jax.Array], start: Any, key: jax.Array, steps: int,
              learning_rate: float | dict[str, float]) -> tuple[Any, jax.Array]:
    """(fitted pytree, (steps,) losses): ``steps`` Adam steps from ``start`` on the scalar
    ``loss_fn(params, step_key)``, step k with the k-th of ``split(key, steps)``, as one
    ``lax.scan``; traced inside the caller's jit. ``learning_rate`` is one rate, or (``start`` a
    dict) one rate per key of ``start``."""
    if isinstance(learning_rate, dict):
        if set(learning_rate) != set(start):
            raise ValueError(f"adam_scan: learning rates for {sorted(learning_rate)}, parameters "
                             f"{sorted(start)}")
        optimizer = optax.chain(optax.scale_by_adam(), optax.multi_transform(
            {name: optax.scale(-rate) for name, rate in learning_rate.items()}, {name: name for name in start}))
    else:
        optimizer = optax.adam(learning_rate)

    def step(carry, step_key):
        params, state = carry
        value, grads = jax.value_and_grad(loss_fn)(params, step_key)
        updates, state = optimizer.update(grads, state)
        return (optax.apply_updates(params, updates), state), value

    (fitted, _), losses = jax.lax.scan(step, (start, optimizer.init(start)), jax.random.split(key, steps))
    return fitted, losses


def create_state(params: Any, optimizer: optax.GradientTransformation, seed: int) -> TrainState:
    """A fresh state at step 0 with the optimiser initialised on ``params``."""
    return TrainState(
        params=params,
        opt_state=optimizer.init(params),
        step=jnp.zeros((), jnp.int32),
        rng=jax.random.PRNGKey(seed),
    )


def make_train_step(
    loss_fn: Callable[[Any, Any, jax.Array], tuple[jax.Array, dict]],
    optimizer: optax.GradientTransformation,
    mesh: Mesh | None = None,
) -> Callable[[TrainState, Any], tuple[TrainState, dict]]:
    """One jitted optimiser step ``(state, batch) -> (state, stats)`` with the state donated; with a
    ``mesh``, the new state and the stats come out replicated on it."""

    def step(state: TrainState, batch: Any) -> tuple[TrainState, dict]:
        rng, step_rng = jax.random.split(state.rng)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, stats), grads = grad_fn(state.params, batch, step_rng)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        stats = dict(stats, loss=loss, grad_norm=optax.tree.norm(grads))
        new_state = TrainState(params=params, opt_state=opt_state, step=state.step + 1, rng=rng)
        return new_state, stats

    if mesh is None:
        return jax.jit(step, donate_argnums=0)
    return jax.jit(step, donate_argnums=0, out_shardings=replicated(mesh))


# ---------------------------------------------------------------- data parallelism


def is_primary_process() -> bool:
    """Whether this is the first process of the job (the only one, without ``ssd_jax.distributed``)."""
    return jax.process_index() == 0


def sync_processes(name: str) -> None:
    """Waits until every process of the job reaches the point ``name``; nothing with one process."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def data_parallel_mesh(devices: int | None = None) -> Mesh | None:
    """The 1-d mesh (axis ``MESH_AXIS``) of the first ``devices`` local devices of every process,
    process by process; ``devices=None`` takes all local devices. None where that is one device
    of one process: training then runs exactly as it does without a mesh. Every process of a job
    must ask for the same count."""
    local = jax.local_devices()
    count = len(local) if devices is None else devices
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= len(local):
        raise DeviceCountError(
            f"--devices {devices}: this process has {len(local)} local {local[0].platform} device(s); "
            f"choose from 1 to {len(local)}"
        )
    if count == 1 and jax.process_count() == 1:
        return None
    chosen = [device for process in range(jax.process_count())
              for device in [d for d in jax.devices() if d.process_index == process][:count]]
    return jax.make_mesh((len(chosen),), (MESH_AXIS,), axis_types=(AxisType.Auto,), devices=chosen)


def devices_of(mesh: Mesh | None) -> int:
    """How many devices a step runs on: the mesh's size, 1 without a mesh."""
    return 1 if mesh is None else int(mesh.size)


def check_divides(count: int, mesh: Mesh | None, what: str) -> int:
    """``count / devices_of(mesh)``: the share of each device; ``DeviceCountError`` naming ``what``
    (e.g. ``"SSD's batch_size 6"``) where the count does not divide among the devices."""
    devices = devices_of(mesh)
    if count % devices:
        raise DeviceCountError(
            f"{what} does not divide among the {devices} devices training runs on "
            f"({jax.process_count()} process(es)); choose a multiple of {devices}, or a --devices "
            "count that divides it"
        )
    return count // devices


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device of ``mesh`` holds the whole array."""
    return NamedSharding(mesh, PartitionSpec())


def split_rows(mesh: Mesh) -> NamedSharding:
    """The leading axis split over ``mesh``'s devices, in mesh order."""
    return NamedSharding(mesh, PartitionSpec(MESH_AXIS))


def put_replicated(tree: Any, mesh: Mesh | None) -> Any:
    """Every leaf of ``tree`` (numpy or single-device arrays, the same in every process) on every
    device of ``mesh``; ``tree`` itself without a mesh."""
    if mesh is None:
        return tree
    sharding = replicated(mesh)

    def put(leaf):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(put, tree)


def put_device_rows(row_of_device: Callable[[int], Any], mesh: Mesh) -> Any:
    """A pytree whose leaves are (mesh.size, ...) arrays split over ``mesh``: row j, on the mesh's
    j-th device, is ``row_of_device(j)`` (a pytree of numpy arrays of the same shapes for every j).
    Only this process's rows are built, so a process holds nothing of another's data."""
    mine = {j: jax.tree_util.tree_flatten(row_of_device(j)) for j, device in enumerate(mesh.devices.flat)
            if device.process_index == jax.process_index()}
    example, treedef = next(iter(mine.values()))
    sharding = split_rows(mesh)

    def put(k: int, leaf):
        def row(index):
            return np.asarray(mine[index[0].start or 0][0][k])[None]

        return jax.make_array_from_callback((mesh.size, *np.shape(leaf)), sharding, row)

    return jax.tree_util.tree_unflatten(treedef, [put(k, leaf) for k, leaf in enumerate(example)])


def to_local(tree: Any) -> Any:
    """Mesh-replicated arrays copied onto this process's first device (what reconstruction and
    rendering use); single-device arrays are returned as they are."""
    device = jax.local_devices()[0]

    def local(leaf):
        if isinstance(leaf, jax.Array) and len(leaf.sharding.device_set) > 1:
            return jax.device_put(np.asarray(leaf), device)
        return leaf

    return jax.tree_util.tree_map(local, tree)


def _config_json(config: Any) -> dict:
    """The config as a JSON-able dict (dataclasses are converted field by field)."""
    if dataclasses.is_dataclass(config):
        config = dataclasses.asdict(config)
    return json.loads(json.dumps(config))


_ABSENT = object()  # a key one of two compared configs lacks


def config_differences(saved: Any, wanted: Any) -> list[str]:
    """Each field where two configs (dataclasses or JSON-able dicts, compared in their JSON form,
    so tuples equal lists) differ, as ``"ssd.od_width: 16 -> 32"``: nested keys dotted,
    ``(absent)`` for a key only one of them has."""
    return _json_differences(_config_json(saved), _config_json(wanted), "")


def _json_differences(saved: Any, wanted: Any, prefix: str) -> list[str]:
    """``config_differences`` of two JSON values, below the dotted key ``prefix``."""
    if isinstance(saved, dict) and isinstance(wanted, dict):
        return [
            difference
            for key in sorted(set(saved) | set(wanted), key=str)
            for difference in _json_differences(saved.get(key, _ABSENT), wanted.get(key, _ABSENT),
                                                f"{prefix}{key}.")
        ]
    if saved == wanted:
        return []
    shown = ["(absent)" if value is _ABSENT else json.dumps(value) for value in (saved, wanted)]
    return [f"{prefix.rstrip('.') or 'the config'}: {shown[0]} -> {shown[1]}"]


def _summarise(differences: list[str]) -> str:
    """The first few differences in one line, and how many more there are."""
    shown = "; ".join(differences[:DIFFERENCES_SHOWN])
    more = len(differences) - DIFFERENCES_SHOWN
    return shown + (f"; and {more} more" if more > 0 else "")


def load_saved_config(run_dir: str | Path) -> dict:
    """The resolved config a run saved in ``run_dir/config.json``."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path}: no saved config (is {run_dir} a training run?)")
    try:
        saved = read_json(path)
    except ValueError as error:
        raise RunDirectoryError(str(error)) from None
    if not isinstance(saved, dict):
        raise RunDirectoryError(f"{path}: expected a JSON object, got {type(saved).__name__}")
    return saved


# ---------------------------------------------------------------- the run directory's lock

_held_locks: dict[str, int] = {}  # resolved lock path -> id of the thread of this process holding it
_held_locks_guard = threading.Lock()


@contextlib.contextmanager
def run_dir_lock(run_dir: str | Path) -> Iterator[Path]:
    """Holds ``run_dir/run.lock`` exclusively while the block runs; yields the lock's path.

    Re-entrant within one thread (a method's ``fit`` and the loop it calls
    both take it); another thread or process gets ``RunLockedError`` at once.
    In a job of several processes only the first takes it.
    The lock is an ``flock`` on the file, so it ends with its process however
    that ends; the file stays (it holds the last holder's pid and host),
    except where the block raises: then a lock file the block created goes,
    and so do the folders it created, where nothing else was written in them.
    """
    run_dir = Path(run_dir)
    created = [folder for folder in (run_dir, *run_dir.parents) if not folder.exists()]
    run_dir.mkdir(parents=True, exist_ok=True)
    lock_path = run_dir / LOCK_FILE
    try:
        with _holding(run_dir, lock_path):
            yield lock_path
    except BaseException:
        for folder in created:  # innermost first; a folder holding anything else stays
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


@contextlib.contextmanager
def _holding(run_dir: Path, lock_path: Path) -> Iterator[None]:
    """``run_dir_lock``'s lock: taken by the job's first process, re-entrant within a thread; a lock
    file created here is removed again where the block raises."""
    if not is_primary_process():  # the job's first process holds the lock for all of its processes
        yield
        return
    key, thread = str(lock_path.resolve()), threading.get_ident()
    with _held_locks_guard:
        reentered = _held_locks.get(key) == thread
    if reentered:  # the outer block holds it and releases it
        yield
        return
    new_file = not lock_path.exists()
    stream = lock_path.open("a+")
    try:
        fcntl.flock(stream, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        stream.seek(0)
        holder = stream.read().strip() or "another process"
        stream.close()
        raise RunLockedError(
            f"{run_dir} is in use: another training holds its lock {lock_path} ({holder}); "
            "wait for it to finish or choose another output directory"
        ) from None
    try:
        stream.seek(0)
        stream.truncate()
        stream.write(f"pid {os.getpid()} on {socket.gethostname()}, since {_now()}\n")
        stream.flush()
        with _held_locks_guard:
            _held_locks[key] = thread
        yield
    except BaseException:
        if new_file:
            lock_path.unlink(missing_ok=True)  # still held: nobody else can have taken it meanwhile
        raise
    finally:
        with _held_locks_guard:
            _held_locks.pop(key, None)
        fcntl.flock(stream, fcntl.LOCK_UN)
        stream.close()


def _now() -> str:
    """The current UTC time, ISO 8601, to the second."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------- checkpoints


def _manager(run_dir: Path) -> ocp.CheckpointManager:
    """The run's orbax manager (synchronous saves), with orbax's abandoned reports dropped."""
    _drop_abandoned_orbax_reports()
    options = ocp.CheckpointManagerOptions(
        max_to_keep=CHECKPOINTS_KEPT, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(
        (run_dir / CHECKPOINT_DIR).absolute(), options=options,
        item_handlers={"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()},
    )


def checkpoint_steps(run_dir: str | Path) -> list[int]:
    """The steps of the checkpoints in ``run_dir/checkpoints``, newest first (none: ``[]``)."""
    directory = Path(run_dir) / CHECKPOINT_DIR
    if not directory.is_dir():
        return []
    return sorted((int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit()), reverse=True)


def _shape_mismatch(manager: ocp.CheckpointManager, step: int, state_template: TrainState) -> str | None:
    """The first parameter whose stored shape differs from the template's, or that only one of
    them has, as ``"params['od'][0]['w'] is (16, 16) in the checkpoint, (32, 16) from the
    config"``; None when they agree. Checked before restoring, whose own error on a shape
    mismatch is a long traceback; unreadable metadata raises (the checkpoint is unreadable)."""
    stored = manager.item_metadata(step)["state"].tree["params"]

    def shapes(tree) -> dict[str, tuple]:
        leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: hasattr(x, "shape"))[0]
        return {jax.tree_util.keystr(path): tuple(leaf.shape) for path, leaf in leaves}

    have, want = shapes(stored), shapes(state_template.params)
    for name in sorted(set(have) | set(want)):
        if have.get(name) != want.get(name):
            stored_text = have.get(name, "absent")
            wanted_text = want.get(name, "absent")
            return f"params{name} is {stored_text} in the checkpoint, {wanted_text} from the config"
    return None


@dataclasses.dataclass(frozen=True)
class Restored:
    """A restored checkpoint and the newer ones that could not be read."""

    state: TrainState
    train_seconds: float
    unreadable: tuple[int, ...]  # steps of newer checkpoints skipped as unreadable


def _restore_step(manager: ocp.CheckpointManager, step: int, run_dir: Path,
                  state_template: TrainState) -> tuple[TrainState, float]:
    """One checkpoint; raises RunMismatchError where it belongs to another config, and the
    reading error (any exception) where a file of it is unreadable."""
    meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
    recorded = meta.get("config")
    if recorded is not None and (run_dir / CONFIG_FILE).exists():
        differences = config_differences(recorded, load_saved_config(run_dir))
        if differences:
            raise RunMismatchError(
                f"{run_dir / CONFIG_FILE} is not the config checkpoint step {step} was trained with "
                f"(checkpoint -> file: {_summarise(differences)}); restore the file or train fresh"
            )
    mismatch = _shape_mismatch(manager, step, state_template)
    if mismatch is not None:
        raise RunMismatchError(
            f"{run_dir / CONFIG_FILE} does not match checkpoint step {step} in {manager.directory}: "
            f"{mismatch}; restore the config the run was trained with or train fresh"
        )
    target = ocp.args.StandardRestore(_restore_target(state_template))
    restored = manager.restore(step, args=ocp.args.Composite(state=target))
    return restored.state, float(meta["train_seconds"])


def _restore_target(state_template: TrainState) -> TrainState:
    """The template as abstract arrays that say where each leaf goes: the template leaf's own
    devices (a state replicated on a mesh, or one device), this process's first device for an
    abstract leaf without any; never the devices a checkpoint was saved from, which may not exist
    here (a checkpoint of 4 devices restores on 1)."""
    default = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def target(leaf):
        return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=getattr(leaf, "sharding", None) or default)

    return jax.tree_util.tree_map(target, state_template)


def _restore_newest_readable(run_dir: Path, state_template: TrainState) -> Restored | None:
    """The newest checkpoint that reads, with the steps of newer unreadable ones; None when the
    run has no checkpoint. A fallback warns with CheckpointFallbackWarning; CheckpointError when
    none reads."""
    steps = checkpoint_steps(run_dir)
    if not steps:
        return None
    reasons: list[str] = []
    with _manager(run_dir) as manager:
        for step in steps:
            try:
                state, train_seconds = _restore_step(manager, step, run_dir, state_template)
            except (RunMismatchError, MemoryError):  # a mismatch or a lack of memory is not a damaged file
                raise
            except Exception as error:  # any failure to read makes this checkpoint unusable
                cause = _root_cause(error)
                reasons.append(f"step {step}: {type(cause).__name__}: {_first_line(cause)}")
                continue
            if reasons:
                warnings.warn(
                    f"{run_dir / CHECKPOINT_DIR}: checkpoint {'; '.join(reasons)}; restored the newest "
                    f"intact checkpoint, step {step}", CheckpointFallbackWarning, stacklevel=3,
                )
            return Restored(state, train_seconds, tuple(steps[: len(reasons)]))
    raise CheckpointError(
        f"{run_dir / CHECKPOINT_DIR}: no checkpoint can be read ({'; '.join(reasons)}); "
        "train fresh to start over"
    )


def _abandoned_by_orbax(report) -> bool:
    """Whether an unraisable report is one of the reads or writes orbax abandons when one array of a
    checkpoint fails: a ``RuntimeError: Event loop is closed`` of one finishing later on orbax's
    closed event loop (object None), or one of its coroutines destroyed at exit."""
    closed_loop = (report.object is None and isinstance(report.exc_value, RuntimeError)
                   and str(report.exc_value) == "Event loop is closed")
    code = getattr(report.object, "cr_code", None)
    return closed_loop or (code is not None and f"{os.sep}orbax{os.sep}" in code.co_filename)


def _drop_abandoned_orbax_reports() -> None:
    """Stops the reads and writes orbax abandons from printing a traceback each (a failed checkpoint
    gives hundreds): installs, once, a ``sys.unraisablehook`` that drops exactly those and passes
    every other report on."""
    if getattr(sys.unraisablehook, "drops_abandoned_orbax_reports", False):
        return
    previous = sys.unraisablehook

    def hook(report) -> None:
        if not _abandoned_by_orbax(report):
            previous(report)

    hook.drops_abandoned_orbax_reports = True
    sys.unraisablehook = hook


def _root_cause(error: BaseException) -> BaseException:
    """The innermost exception of ``error``'s chain (``__cause__`` or ``__context__``, repeatedly):
    orbax wraps tensorstore's message, which names the file and the fault, in one that prints a
    bound method."""
    seen = {id(error)}
    while (inner := error.__cause__ or error.__context__) is not None and id(inner) not in seen:
        seen.add(id(inner))
        error = inner
    return error


def _first_line(error: BaseException, limit: int = 400) -> str:
    """The first line of an error's message, at most ``limit`` characters."""
    text = str(error).strip().splitlines()[0] if str(error).strip() else "no message"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def restore_latest(run_dir: str | Path, state_template: TrainState) -> tuple[TrainState, float] | None:
    """The newest readable checkpointed state of a run and its train seconds, or None when it has
    none (the rules of restoring: docs/training.md).

    ``state_template`` gives the tree structure, shapes and dtypes (a freshly
    created state of the same config).
    """
    restored = _restore_newest_readable(Path(run_dir), state_template)
    return None if restored is None else (restored.state, restored.train_seconds)


def _set_aside_unreadable(run_dir: Path, steps: tuple[int, ...]) -> None:
    """Moves unreadable checkpoints to ``run_dir/unreadable_checkpoints/<step>-<time>`` so that
    training can write those steps again."""
    for step in steps:
        target = run_dir / UNREADABLE_DIR / f"{step}-{_now().replace(':', '')}"
        target.parent.mkdir(exist_ok=True)
        shutil.move(str(run_dir / CHECKPOINT_DIR / str(step)), str(target))
        print(f"{run_dir}: unreadable checkpoint step {step} moved to {target}", flush=True)


@jax.jit
def _all_finite(tree: Any) -> jax.Array:
    """Whether every leaf of ``tree`` is finite: one compiled reduction per tree layout (not three
    small computations compiled per leaf)."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(tree)]))


def _last_good(manager: ocp.CheckpointManager) -> str:
    """Where training can resume from: ``"last good checkpoint: step N in DIR"``, or that there is none."""
    step = manager.latest_step()
    if step is None:
        return f"no checkpoint was written before it in {manager.directory}"
    return f"last good checkpoint: step {step} in {manager.directory}"


@contextlib.contextmanager
def _orbax_quiet() -> Iterator[None]:
    """Holds back orbax's error log (a traceback per failed array, through absl's logger) for the
    block: its failure reaches the caller as one exception."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _save(manager: ocp.CheckpointManager, state: TrainState, train_seconds: float, config_json: dict) -> None:
    """Checkpoints ``state``: ``NonFiniteLossError`` for non-finite parameters, ``CheckpointWriteError``
    (one line: the step, the reason, the last good checkpoint) where it cannot be written."""
    step = int(state.step)
    if not bool(_all_finite(state.params)):
        raise NonFiniteLossError(f"non-finite parameters at step {step}; training stopped, {_last_good(manager)}")
    try:
        with _orbax_quiet():
            manager.save(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardSave(state),
                    meta=ocp.args.JsonSave({"train_seconds": train_seconds, "config": config_json}),
                ),
                force=True,
            )
            manager.wait_until_finished()
    except MemoryError:
        raise
    except Exception as error:  # orbax and tensorstore raise many kinds for one failed write
        raise CheckpointWriteError(
            f"checkpoint step {step} could not be written to {manager.directory} ({_write_failure(error)}); "
            f"training stopped, {_last_good(manager)}"
        ) from error


def _write_failure(error: BaseException) -> str:
    """Why a checkpoint write failed, in words: the operating system's reason where tensorstore names
    its error code (``[os_error_code='28']``: "No space left on device"), else the error's first line."""
    cause = _root_cause(error)
    code = re.search(r"os_error_code='(\d+)'", str(cause))
    return f"{os.strerror(int(code.group(1)))}, errno {code.group(1)}" if code else _first_line(cause)


def _logged_step(line: str) -> int | None:
    """The step of one log line, or None for a line that is not a whole record (a torn last append)."""
    try:
        record = json.loads(line)
    except json.JSONDecodeError:
        return None
    step = record.get("step") if isinstance(record, dict) else None
    return step if isinstance(step, int) else None


def _trim_log(log_path: Path, last_step: int) -> None:
    """Drops log lines past ``last_step`` (written by a process killed after its last checkpoint,
    or before its first one), and a torn line such a kill leaves."""
    if not log_path.exists():
        return
    steps = [(line, _logged_step(line)) for line in log_path.read_text().splitlines()]
    kept = [line for line, step in steps if step is not None and step <= last_step]
    log_path.write_text("".join(line + "\n" for line in kept))


def check_run_dir(run_dir: str | Path, config: Any, resume: bool = True) -> None:
    """Refuses (``RunMismatchError``) to resume in ``run_dir`` a run whose checkpoints belong to
    another config, or to none recorded; writes nothing. A method that writes files of its own
    into the run directory before ``run_training`` calls this first (under ``run_dir_lock``)."""
    run_dir = Path(run_dir)
    if not resume or not checkpoint_steps(run_dir):
        return
    if not (run_dir / CONFIG_FILE).exists():
        raise RunMismatchError(
            f"{run_dir} has checkpoints but no {CONFIG_FILE}, so nothing says which config, data "
            "and split they were trained with; train fresh (--fresh) to discard them, or choose "
            "another directory"
        )
    differences = config_differences(load_saved_config(run_dir), _config_json(config))
    if differences:
        raise RunMismatchError(
            f"{run_dir} holds a run with another config (saved -> asked: {_summarise(differences)}); "
            "train fresh (--fresh) or choose another directory"
        )


def _prepare_run_dir(run_dir: Path, config_json: dict, resume: bool) -> None:
    """``check_run_dir``, then discards the checkpoints and log when not resuming and writes
    ``config.json`` (the first process, once every process has checked)."""
    check_run_dir(run_dir, config_json, resume)
    sync_processes(f"checked {run_dir}")
    if is_primary_process():
        if not resume:
            shutil.rmtree(run_dir / CHECKPOINT_DIR, ignore_errors=True)
            (run_dir / LOG_FILE).unlink(missing_ok=True)
        write_text(json.dumps(config_json, indent=2, sort_keys=True) + "\n", run_dir / CONFIG_FILE)
    sync_processes(f"prepared {run_dir}")


def run_training(
    state: TrainState,
    step_fn: Callable[[TrainState, Any], tuple[TrainState, dict]],
    batches_fn: Callable[[int], Any],
    num_steps: int,
    run_dir: str | Path,
    config: Any,
    *,
    steps_per_epoch: int | None = None,
    checkpoint_every: int = 500,
    log_every: int = 25,
    resume: bool = True,
    progress: bool = True,
    description: str = "train",
) -> TrainingResult:
    """Trains ``state`` to ``num_steps`` steps with checkpoints, log and progress bar (the module docstring;
    the rules: docs/training.md)."""
    if num_steps < 0 or checkpoint_every < 1 or log_every < 1:
        raise ValueError(
            f"num_steps={num_steps}, checkpoint_every={checkpoint_every}, log_every={log_every}: "
            "need num_steps >= 0 and positive intervals"
        )
    run_dir = Path(run_dir)
    with run_dir_lock(run_dir):
        return _train_locked(state, step_fn, batches_fn, num_steps, run_dir, _config_json(config),
                             steps_per_epoch, checkpoint_every, log_every, resume, progress, description)


def _train_locked(state, step_fn, batches_fn, num_steps: int, run_dir: Path, config_json: dict,
                  steps_per_epoch: int | None, checkpoint_every: int, log_every: int, resume: bool,
                  progress: bool, description: str) -> TrainingResult:
    """``run_training``'s body, run while the directory's lock is held."""
    _prepare_run_dir(run_dir, config_json, resume)
    log_path = run_dir / LOG_FILE
    train_seconds = 0.0
    if resume:
        restored = _restore_newest_readable(run_dir, state)
        sync_processes(f"restored {run_dir}")
        if restored is not None:
            state, train_seconds = restored.state, restored.train_seconds
        if is_primary_process():
            _set_aside_unreadable(run_dir, () if restored is None else restored.unreadable)
            _trim_log(log_path, int(state.step))
        sync_processes(f"resumed {run_dir}")

    def epochs_of(step: int) -> float:
        return step / steps_per_epoch if steps_per_epoch else math.nan

    start_step = int(state.step)
    manager = _manager(run_dir)
    bar = tqdm(
        total=num_steps, initial=min(start_step, num_steps), desc=description,
        disable=not (progress and is_primary_process()), dynamic_ncols=True,
    )
    pending: list[tuple[int, dict]] = []  # (step, device stats) since the last flush
    session_start = time.perf_counter()
    seconds_before = train_seconds

    def flush() -> None:
        """Checks the pending losses, logs their mean; raises on a non-finite loss."""
        if not pending:
            return
        host = [(s, {k: float(v) for k, v in jax.device_get(st).items()}) for s, st in pending]
        pending.clear()
        for s, stats in host:
            if not math.isfinite(stats["loss"]):
                raise NonFiniteLossError(f"loss is {stats['loss']} at step {s}; training stopped, "
                                         f"{_last_good(manager)}")
        last_step = host[-1][0] + 1
        means = {k: float(np.mean([stats[k] for _, stats in host])) for k in host[0][1]}
        now = seconds_before + time.perf_counter() - session_start
        record = {"step": last_step, "epoch": epochs_of(last_step), "train_seconds": now, **means}
        if is_primary_process():
            with log_path.open("a") as log:
                log.write(json.dumps(record) + "\n")
        bar.set_postfix(loss=f"{means['loss']:.4g}", refresh=False)

    try:
        with manager:
            for step in range(start_step, num_steps):
                state, stats = step_fn(state, batches_fn(step))
                pending.append((step, stats))
                done = step + 1
                bar.update(1)
                if done % log_every == 0 or done == num_steps or done % checkpoint_every == 0:
                    flush()
                if done % checkpoint_every == 0 or done == num_steps:
                    train_seconds = seconds_before + time.perf_counter() - session_start
                    _save(manager, state, train_seconds, config_json)
    finally:
        bar.close()
    final_step = int(state.step)
    return TrainingResult(state, train_seconds, final_step, epochs_of(final_step))
