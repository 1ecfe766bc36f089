"""Tests of the shared training loop on a least-squares problem with a known solution."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ssd_jax import training

TRUE_WEIGHTS = np.array([1.0, -2.0, 0.5, 3.0], np.float32)
INPUTS = np.random.default_rng(0).normal(size=(32, 4)).astype(np.float32)
TARGETS = INPUTS @ TRUE_WEIGHTS
BATCH = 8


def least_squares(params, batch, rng):
    """Mean squared residual of a linear model on the batch's rows, plus a noise-free rng use."""
    x = batch["inputs"][batch["index"]]
    y = batch["targets"][batch["index"]]
    residual = x @ params["w"] - y
    jitter = 0.0 * jax.random.normal(rng)  # the rng reaches the loss, changing nothing
    loss = jnp.mean(residual**2) * batch["scale"] + jitter
    return loss, {"loss/residual": jnp.mean(residual**2)}


def batches(step, poison_from=None):
    order = np.random.default_rng(step).permutation(len(INPUTS))[:BATCH]
    scale = np.float32(np.nan if poison_from is not None and step >= poison_from else 1.0)
    return {"inputs": INPUTS, "targets": TARGETS, "index": order.astype(np.int32), "scale": scale}


OPTIMIZER = optax.adam(0.05)
CONFIG = {"lr": 0.05, "batch": BATCH}


def fresh_state():
    return training.create_state({"w": jnp.zeros(4)}, OPTIMIZER, seed=3)


def test_training_lowers_loss_and_compiles_once(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    result = training.run_training(
        fresh_state(), step_fn, batches, 200, tmp_path, CONFIG, log_every=10, progress=False,
        steps_per_epoch=4,
    )
    assert result.steps == 200 and result.epochs == 50.0
    np.testing.assert_allclose(result.state.params["w"], TRUE_WEIGHTS, atol=0.05)
    assert step_fn._cache_size() == 1
    log = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(10, 201, 10))
    assert log[-1]["loss"] < 1e-2 * log[0]["loss"]
    assert json.loads((tmp_path / "config.json").read_text()) == CONFIG


def test_killed_and_resumed_run_matches_uninterrupted(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    whole = training.run_training(
        fresh_state(), step_fn, batches, 20, tmp_path / "whole", CONFIG,
        checkpoint_every=5, log_every=1, progress=False,
    )

    def killed_at_13(step):
        if step == 13:
            raise KeyboardInterrupt
        return batches(step)

    with pytest.raises(KeyboardInterrupt):
        training.run_training(
            fresh_state(), step_fn, killed_at_13, 20, tmp_path / "split", CONFIG,
            checkpoint_every=5, log_every=1, progress=False,
        )
    restored, _ = training.restore_latest(tmp_path / "split", fresh_state())
    assert int(restored.step) == 10
    resumed = training.run_training(
        fresh_state(), step_fn, batches, 20, tmp_path / "split", CONFIG,
        checkpoint_every=5, log_every=1, progress=False,
    )
    np.testing.assert_array_equal(resumed.state.params["w"], whole.state.params["w"])
    np.testing.assert_array_equal(resumed.state.rng, whole.state.rng)
    assert resumed.train_seconds > 0
    steps = [json.loads(line)["step"] for line in (tmp_path / "split/log.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 21))


def test_finished_run_is_reused_without_stepping(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    first = training.run_training(fresh_state(), step_fn, batches, 10, tmp_path, CONFIG, progress=False)

    def never(step):
        raise AssertionError(f"asked for batch {step} of a finished run")

    again = training.run_training(fresh_state(), step_fn, never, 10, tmp_path, CONFIG, progress=False)
    np.testing.assert_array_equal(again.state.params["w"], first.state.params["w"])
    assert again.train_seconds == pytest.approx(first.train_seconds)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    with pytest.raises(training.NonFiniteLossError, match="at step 7.*last good checkpoint: step 5"):
        training.run_training(
            fresh_state(), step_fn, lambda s: batches(s, poison_from=7), 20, tmp_path, CONFIG,
            checkpoint_every=5, log_every=100, progress=False,
        )
    restored, _ = training.restore_latest(tmp_path, fresh_state())
    assert int(restored.step) == 5
    assert np.all(np.isfinite(restored.params["w"]))


def test_resuming_with_another_config_is_refused(tmp_path):
    step_fn = training.make_train_step(least_squares, OPTIMIZER)
    training.run_training(fresh_state(), step_fn, batches, 5, tmp_path, CONFIG, progress=False)
    with pytest.raises(training.RunMismatchError, match="lr"):
        training.run_training(
            fresh_state(), step_fn, batches, 5, tmp_path, {**CONFIG, "lr": 1.0}, progress=False
        )
    fresh = training.run_training(
        fresh_state(), step_fn, batches, 5, tmp_path, {**CONFIG, "lr": 1.0}, resume=False,
        progress=False,
    )
    assert fresh.steps == 5


def numpy_adam(grad, start: np.ndarray, steps: int, rate: float, b1=0.9, b2=0.999, eps=1e-8) -> np.ndarray:
    """Adam written out (Kingma & Ba, Algorithm 1) on ``grad(x)``, in float64."""
    x, m, v = start.astype(np.float64), np.zeros_like(start, np.float64), np.zeros_like(start, np.float64)
    for t in range(1, steps + 1):
        g = grad(x)
        m, v = b1 * m + (1 - b1) * g, b2 * v + (1 - b2) * g * g
        x = x - rate * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps)
    return x


def test_adam_scan_gives_each_part_its_own_rate():
    targets = {"a": np.array([1.0, -2.0]), "b": np.array([3.0])}
    loss = lambda params, key: sum(jnp.sum((params[k] - targets[k]) ** 2) for k in params)  # noqa: E731
    start = {"a": jnp.zeros(2), "b": jnp.zeros(1)}
    rates = {"a": 1e-1, "b": 1e-3}
    fitted, losses = jax.jit(lambda s: training.adam_scan(loss, s, jax.random.PRNGKey(0), 30, rates))(start)
    for name in rates:
        expected = numpy_adam(lambda x, t=targets[name]: 2 * (x - t), np.zeros_like(targets[name]), 30, rates[name])
        np.testing.assert_allclose(np.asarray(fitted[name]), expected, rtol=1e-4, atol=1e-6)
    assert losses.shape == (30,) and float(losses[-1]) < float(losses[0])


def test_adam_scan_refuses_rates_that_do_not_match_the_parameters():
    with pytest.raises(ValueError, match="learning rates"):
        training.adam_scan(lambda p, k: jnp.sum(p["a"] ** 2), {"a": jnp.zeros(2)}, jax.random.PRNGKey(0), 3,
                           {"a": 1e-2, "b": 1e-2})
