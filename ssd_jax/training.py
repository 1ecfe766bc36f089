"""Method-agnostic training machinery shared by SSD and VIRDO: state, step, loop, checkpoints.

API (stable; every method builds on it):

    state = create_state(params, optimizer, seed)
        TrainState(params, opt_state, step, rng): the whole trainable state as
        one pytree. ``rng`` is a raw uint32 (2,) key, split once per step.

    step_fn = make_train_step(loss_fn, optimizer)
        ``loss_fn(params, batch, rng) -> (loss, stats)`` with ``loss`` a scalar
        and ``stats`` a flat dict of scalars (e.g. ``{"loss/vec": ...}``).
        Returns ``step_fn(state, batch) -> (state, stats)``, jitted once, with
        the state donated; ``stats`` gains ``"loss"`` and ``"grad_norm"``.
        Keep every array of ``batch`` the same shape and dtype from step to
        step (pass the dataset's device arrays inside ``batch`` rather than
        closing over them) and it never recompiles.

    result = run_training(state, step_fn, batches_fn, num_steps, run_dir, config)
        Runs ``step_fn(state, batches_fn(step))`` for step = state.step ..
        num_steps - 1. ``batches_fn`` must be a pure function of the step
        number so that a resumed run sees the same batches. With
        ``resume=True`` (the default) a checkpoint in ``run_dir`` is restored
        first and training continues from its step (a finished run is
        returned as it is, nothing recompiled); ``resume=False`` deletes the
        run's checkpoints and log first. Writes into ``run_dir``:
          config.json       the resolved config (``config``: a dataclass or a
                            JSON-able dict); resuming with a different one
                            raises ``RunMismatchError``
          checkpoints/      orbax ``CheckpointManager``: the whole TrainState
                            plus ``{"train_seconds": ...}`` every
                            ``checkpoint_every`` steps and at the end
          log.jsonl         one line per ``log_every`` steps: step, epoch,
                            train_seconds and the mean of every stat
        A non-finite loss (or non-finite parameters at a checkpoint) raises
        ``NonFiniteLossError`` naming the step; the last good checkpoint stays
        on disk. Wall time (``train_seconds``) is summed over resumed
        sessions; the time of steps lost to a kill after the last checkpoint
        is not counted. Returns ``TrainingResult(state, train_seconds,
        steps, epochs)``.

    restore_latest(run_dir, state_template) -> (TrainState, train_seconds) | None
    load_saved_config(run_dir) -> dict
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from pathlib import Path
from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from tqdm.auto import tqdm

CONFIG_FILE = "config.json"
LOG_FILE = "log.jsonl"
CHECKPOINT_DIR = "checkpoints"
CHECKPOINTS_KEPT = 2


class NonFiniteLossError(FloatingPointError):
    """Training produced a NaN/inf loss or parameters; the message names the step and checkpoint."""


class RunMismatchError(ValueError):
    """A run directory holds a run with another config than the one asked for."""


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
) -> Callable[[TrainState, Any], tuple[TrainState, dict]]:
    """One jitted optimiser step ``(state, batch) -> (state, stats)`` with the state donated."""

    def step(state: TrainState, batch: Any) -> tuple[TrainState, dict]:
        rng, step_rng = jax.random.split(state.rng)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, stats), grads = grad_fn(state.params, batch, step_rng)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        stats = dict(stats, loss=loss, grad_norm=optax.tree.norm(grads))
        new_state = TrainState(params=params, opt_state=opt_state, step=state.step + 1, rng=rng)
        return new_state, stats

    return jax.jit(step, donate_argnums=0)


def _config_json(config: Any) -> dict:
    """The config as a JSON-able dict (dataclasses are converted field by field)."""
    if dataclasses.is_dataclass(config):
        config = dataclasses.asdict(config)
    return json.loads(json.dumps(config))


def load_saved_config(run_dir: str | Path) -> dict:
    """The resolved config a run saved in ``run_dir/config.json``."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path}: no saved config (is {run_dir} a training run?)")
    return json.loads(path.read_text())


def _manager(run_dir: Path) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=CHECKPOINTS_KEPT, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager((run_dir / CHECKPOINT_DIR).absolute(), options=options)


def restore_latest(run_dir: str | Path, state_template: TrainState) -> tuple[TrainState, float] | None:
    """The latest checkpointed state of a run and its train seconds, or None when it has none.

    ``state_template`` gives the tree structure, shapes and dtypes (a freshly
    created state of the same config).
    """
    run_dir = Path(run_dir)
    if not (run_dir / CHECKPOINT_DIR).exists():
        return None
    with _manager(run_dir) as manager:
        latest = manager.latest_step()
        if latest is None:
            return None
        restored = manager.restore(
            latest,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(state_template), meta=ocp.args.JsonRestore()
            ),
        )
    return restored.state, float(restored.meta["train_seconds"])


def _save(manager: ocp.CheckpointManager, state: TrainState, train_seconds: float) -> None:
    step = int(state.step)
    if not all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree_util.tree_leaves(state.params)):
        raise NonFiniteLossError(
            f"non-finite parameters at step {step}; training stopped, last good checkpoint: "
            f"step {manager.latest_step()} in {manager.directory}"
        )
    manager.save(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            meta=ocp.args.JsonSave({"train_seconds": train_seconds}),
        ),
        force=True,
    )
    manager.wait_until_finished()


def _trim_log(log_path: Path, last_step: int) -> None:
    """Drops log lines past ``last_step`` (written by a session killed after its last checkpoint)."""
    if not log_path.exists():
        return
    kept = [
        line for line in log_path.read_text().splitlines()
        if line.strip() and json.loads(line)["step"] <= last_step
    ]
    log_path.write_text("".join(line + "\n" for line in kept))


def _prepare_run_dir(run_dir: Path, config_json: dict, resume: bool) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path = run_dir / CONFIG_FILE
    if not resume:
        shutil.rmtree(run_dir / CHECKPOINT_DIR, ignore_errors=True)
        (run_dir / LOG_FILE).unlink(missing_ok=True)
    elif config_path.exists() and (run_dir / CHECKPOINT_DIR).exists():
        saved = json.loads(config_path.read_text())
        if saved != config_json:
            changed = sorted(
                key for key in set(saved) | set(config_json) if saved.get(key) != config_json.get(key)
            )
            raise RunMismatchError(
                f"{run_dir} holds a run with another config (differs in: {', '.join(changed)}); "
                "train fresh or use another directory"
            )
    config_path.write_text(json.dumps(config_json, indent=2, sort_keys=True) + "\n")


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
    """Trains ``state`` to ``num_steps`` steps with checkpoints, log and progress bar; see the module docstring."""
    if num_steps < 0 or checkpoint_every < 1 or log_every < 1:
        raise ValueError(
            f"num_steps={num_steps}, checkpoint_every={checkpoint_every}, log_every={log_every}: "
            "need num_steps >= 0 and positive intervals"
        )
    run_dir = Path(run_dir)
    _prepare_run_dir(run_dir, _config_json(config), resume)
    log_path = run_dir / LOG_FILE
    train_seconds = 0.0
    if resume:
        restored = restore_latest(run_dir, state)
        if restored is not None:
            state, train_seconds = restored
            _trim_log(log_path, int(state.step))

    def epochs_of(step: int) -> float:
        return step / steps_per_epoch if steps_per_epoch else math.nan

    start_step = int(state.step)
    manager = _manager(run_dir)
    bar = tqdm(
        total=num_steps, initial=min(start_step, num_steps), desc=description,
        disable=not progress, dynamic_ncols=True,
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
                raise NonFiniteLossError(
                    f"loss is {stats['loss']} at step {s}; training stopped, last good "
                    f"checkpoint: step {manager.latest_step()} in {manager.directory}"
                )
        last_step = host[-1][0] + 1
        means = {k: float(np.mean([stats[k] for _, stats in host])) for k in host[0][1]}
        now = seconds_before + time.perf_counter() - session_start
        record = {"step": last_step, "epoch": epochs_of(last_step), "train_seconds": now, **means}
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
                    _save(manager, state, train_seconds)
    finally:
        bar.close()
    final_step = int(state.step)
    return TrainingResult(state, train_seconds, final_step, epochs_of(final_step))
