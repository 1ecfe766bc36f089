"""``ssd_jax.track``: the tracker of every method, frame by frame, on fields whose answers are known.

* The robust losses against their definitions computed by hand, and retrieval under them.
* SSD on the analytic plane model (``plane_ssd``: OD is the closest-point map onto z = c_0): the tracker
  follows a moving plane with stray points about, exactly with the trimmed loss and off with the plain
  mean; it follows a jump; bad frames are refused by number and the track goes on; the anchor's
  correction keeps a watertight mesh on the observed plane.
* The lookup retrieves again every frame; VIRDO warm-starts its contact code with fewer steps.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from ssd_jax import methods, robust
from ssd_jax.data import Dataset
from ssd_jax.methods import ReconstructionFailure, SurfacePoints, TrainedModel
from ssd_jax.robust import RobustLoss
from ssd_jax.ssd import track as ssd_track
from ssd_jax.track import Tracker, frame_problem
from ssd_jax.virdo import track as virdo_track
from tests.helpers import make_forces, make_sphere_scene, plane_points
from tests.ssd.test_ssd_estimate import anchored_plane_case, plane_records, plane_ssd, with_records

FORCE = np.array([1.0, 0.0, 0.0], np.float32)
TRIMMED = RobustLoss("trimmed", trim=0.2)


def plane_frame(height: float, frame: int, strays: int = 30) -> np.ndarray:
    """(300 + strays, 3) points of the plane z = height, with ``strays`` stray points 0.3 above it."""
    stray = np.random.default_rng(frame).uniform(-0.4, 0.4, (strays, 3))
    stray[:, 2] = height + 0.3
    return np.concatenate([plane_points(height), stray]).astype(np.float32)


def plane_errors(tracker: Tracker, heights) -> list[float]:
    """The largest |z - h| of each frame's mesh over the frames of plane heights ``heights``."""
    errors = []
    for frame, height in enumerate(heights):
        mesh = tracker.update(plane_frame(height, frame), FORCE)
        assert isinstance(mesh, trimesh.Trimesh) and mesh.is_watertight
        errors.append(float(np.abs(mesh.vertices[:, 2] - height).max()))
    return errors


def test_the_robust_losses_are_their_definitions():
    costs = np.random.default_rng(0).exponential(0.001, (3, 40))
    costs[:, :4] = 1.0  # four stray points per row
    trimmed, huber = RobustLoss("trimmed", trim=0.1), RobustLoss("huber", delta=0.05)
    by_hand_trimmed = np.sort(costs, axis=1)[:, :36].mean(axis=1)
    distance = np.sqrt(costs)
    by_hand_huber = np.where(distance <= 0.05, costs, 2 * 0.05 * distance - 0.05**2).mean(axis=1)
    for loss, expected in ((trimmed, by_hand_trimmed), (huber, by_hand_huber), (RobustLoss(), costs.mean(axis=1))):
        np.testing.assert_allclose(robust.reduce_numpy(loss, costs), expected, rtol=1e-12)
        np.testing.assert_allclose(robust.reduce(loss, jnp.asarray(costs, jnp.float32)), expected, rtol=1e-5)
    np.testing.assert_array_equal(robust.weights(trimmed, jnp.asarray(costs))[:, :4], 0.0)
    assert float(robust.weights(trimmed, jnp.asarray(costs))[:, 4:].min()) == 1.0
    np.testing.assert_allclose(robust.weights(huber, jnp.asarray(costs))[:, :4], 0.05, rtol=1e-6)
    with pytest.raises(ValueError, match="unknown robust loss 'median'"):
        RobustLoss("median")


def test_robust_retrieval_is_not_led_by_stray_points():
    contacts = [np.zeros((4, 3), np.float32)] * 3
    records = plane_records(contacts, [-0.2, 0.0, 0.2])
    observed = np.concatenate([plane_points(0.0, 300), plane_points(0.2, 90) + np.float32([0, 0, 0.25])])
    assert robust.robust_best_fit(records, 0, observed, FORCE, RobustLoss()) == 2  # the strays pull the mean up
    assert robust.robust_best_fit(records, 0, observed, FORCE, TRIMMED) == 1
    assert robust.robust_best_fit(records, 1, observed, FORCE, TRIMMED) is None


def test_ssd_follows_a_moving_plane_exactly_with_the_trimmed_loss():
    heights = -0.2 + 0.01 * np.arange(30)
    errors = plane_errors(Tracker(plane_ssd(), 0, ssd_track.TrackConfig(loss=TRIMMED, candidates=16)), heights)
    assert max(errors) < 1e-3
    biased = plane_errors(Tracker(plane_ssd(), 0, ssd_track.TrackConfig(loss=RobustLoss(), candidates=16)), heights)
    assert min(biased[1:]) > 0.01  # the plain mean follows the strays (30 of 330 points, 0.3 away)


def test_ssd_warm_frames_take_the_configured_steps_and_follow_a_jump():
    tracker = Tracker(plane_ssd(), 0, ssd_track.TrackConfig(loss=TRIMMED, candidates=16, warm_iterations=1))
    errors = plane_errors(tracker, [0.1, 0.1, 0.12, -0.3, -0.3])
    assert max(errors) < 1e-3  # one step solves the plane's linear problem; the jump is re-searched
    assert tracker.state.frame == 5 and tracker.refused == []


def test_bad_frames_are_refused_by_number_and_the_track_goes_on():
    tracker = Tracker(plane_ssd(), 0, ssd_track.TrackConfig(loss=TRIMMED, candidates=16), force_limit=10.0)
    nan_frame = plane_frame(0.1, 2)
    nan_frame[5, 1] = np.nan
    frames = [(plane_frame(0.1, 0), FORCE), (np.zeros((0, 3)), FORCE), (nan_frame, FORCE),
              (plane_frame(0.1, 3), np.float32([0, 20, 0])), (plane_frame(0.1, 4), np.float32([np.inf, 0, 0])),
              (plane_frame(0.1, 5) * 10, FORCE), (plane_frame(0.15, 6), FORCE)]
    answers = [tracker.update(points, force) for points, force in frames]
    assert [frame for frame, _ in tracker.refused] == [1, 2, 3, 4, 5]
    for frame, words in zip(range(1, 6), ("no observed point", "1 of 330 observed points have a non-finite",
                                          "|force| = 20 N is outside the range [0, 10] N", "3 finite numbers",
                                          "past the frame")):
        assert isinstance(answers[frame], ReconstructionFailure)
        assert answers[frame].reason.startswith(f"frame {frame}: ") and words in answers[frame].reason
    assert tracker.state.frame == 2  # refused frames leave the state as it was
    np.testing.assert_allclose(answers[-1].vertices[:, 2], 0.15, atol=1e-3)


def test_frame_problem_is_none_for_a_good_frame():
    assert frame_problem(plane_points(0.0), FORCE, 10.0) is None
    assert "must be an (N, 3)" in frame_problem(np.zeros((4, 2)), FORCE, 10.0)


def test_the_anchor_correction_keeps_a_watertight_mesh_on_the_observed_plane():
    model, anchor_height, nominal_height = anchored_plane_case()
    config = ssd_track.TrackConfig(loss=TRIMMED, candidates=1, correction="anchor")
    tracker = Tracker(model, 0, config)
    for frame in range(3):
        mesh = tracker.update(plane_points(nominal_height), FORCE)
        assert isinstance(mesh, trimesh.Trimesh) and mesh.is_watertight
        # the anchor is the plane its own code renders, so its correction moves no vertex off the plane
        np.testing.assert_allclose(mesh.vertices[:, 2], nominal_height, atol=1e-3)
    assert list(tracker.state.context.offsets) == [0]  # computed at the start, for the one training scene
    without = Tracker(with_records(model, None), 0, config)
    assert without.state.context.records is None  # a run without records is tracked uncorrected


def test_an_untrained_object_or_method_without_tracker_is_refused():
    with pytest.raises(ValueError, match="object 3 has no trained code"):
        Tracker(plane_ssd(), 3)
    with pytest.raises(ValueError, match="no tracker for method 'other'"):
        Tracker(dataclasses.replace(plane_ssd(), method="other"), 0)
    with pytest.raises(ValueError, match="force_limit must be > 0"):
        Tracker(plane_ssd(), 0, force_limit=0.0)


def sphere_dataset() -> Dataset:
    rng = np.random.default_rng(0)
    scenes = [make_sphere_scene(0, None, np.zeros(3), rng, num_surface=800)]
    scenes += [make_sphere_scene(0, j, force, rng, num_surface=800) for j, force in enumerate(make_forces(5, rng))]
    return Dataset(tuple(scenes))


def test_the_lookup_retrieves_again_every_frame(tmp_path):
    nearest = methods.get("nearest")
    dataset = sphere_dataset()
    model = nearest.fit(dataset, tmp_path, preset="smoke")
    tracker = Tracker(model, 0)
    for scene in (*dataset.scenes[1:], dataset.scenes[2]):
        answer = tracker.update(scene.surface[scene.surface[:, 0] > 0], scene.force)
        assert isinstance(answer, SurfacePoints)
        np.testing.assert_allclose(np.linalg.norm(answer.points - 0.05 * scene.force, axis=1), 0.4, atol=1e-4)
    with pytest.raises(ValueError, match="object 4 has no training scene"):
        Tracker(model, 4)


def virdo_model() -> TrainedModel:
    from ssd_jax.virdo import config as virdo_configs
    from ssd_jax.virdo import model as virdo_model

    config = virdo_configs.preset("smoke")
    return TrainedModel("virdo", virdo_model.fresh_params(config, 1), config, 0, 0.0, 0, "",
                        extras={"trained_objects": frozenset({0})})


def test_virdo_runs_its_recipe_once_then_fewer_warm_steps_from_the_last_code():
    model = virdo_model()
    config = virdo_track.TrackConfig(cold_iterations=60, warm_iterations=10, observed_points=256)
    state = virdo_track.initial_state(model, 0, config)
    observed = plane_points(0.1, 256)
    loss = lambda code: float(virdo_track.robust_abs_sdf(model.params, jnp.int32(0), jnp.asarray(FORCE),  # noqa: E731
                                                         jnp.asarray(observed), code, config.loss))
    start = loss(state.code)
    answer, state = virdo_track.step(model, state, FORCE, observed)
    assert isinstance(answer, (trimesh.Trimesh, ReconstructionFailure))
    after_cold = loss(state.code)
    assert after_cold < start and int(state.optimizer_state[0].count) == 60
    _, state = virdo_track.step(model, state, FORCE, observed)
    assert int(state.optimizer_state[0].count) == 70  # the optimisation goes on: 10 more steps
    assert loss(state.code) <= after_cold
    with pytest.raises(ValueError, match="takes the losses mean, trimmed"):
        virdo_track.TrackConfig(loss=RobustLoss("huber"))
    assert set(virdo_track.tuning_grid()) == {"mean", "trimmed 0.1"}
