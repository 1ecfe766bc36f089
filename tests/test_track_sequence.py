"""Tracking sequences from the simulator (``ssd_jax.sim.sequence``) and their file (``ssd_jax.data.sequence``).

* The ground truth of an intermediate frame is an independent finite-element solve at that load: a
  body assembled and factorised afresh, the traction at the frame's fraction of the force, normalised.
* The full-load frame is the dataset's scene; the ramp goes up and back to the unloaded shape.
* The frames are deterministic by seed, noise and outliers are what was asked, and the file reads back
  exactly; a damaged file is refused naming the field.
"""

from __future__ import annotations

import dataclasses
import io
import zipfile

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ssd_jax.data import DataError
from ssd_jax.data.sequence import read_sequence, write_sequence
from ssd_jax.sim import dataset as sim_dataset
from ssd_jax.sim.fem import ElasticBody
from ssd_jax.sim.geometry import utensil_mesh
from ssd_jax.sim.sequence import SequenceOptions, load_fractions, scene_sequence, simulate_sequences

PRESET = sim_dataset.get_preset("tiny")


@pytest.fixture(scope="module")
def simulation():
    return sim_dataset.simulate_object(0, PRESET, seed=0)


@pytest.fixture(scope="module")
def sequence(simulation):
    return scene_sequence(simulation, simulation.load_cases[1].deform_id, SequenceOptions(surface_points=1500))


def independent_frame(simulation, case_index: int, fraction: float) -> np.ndarray:
    """(V, 3) normalised surface vertices of a fresh solve of load case ``case_index`` at ``fraction`` of its force."""
    utensil = simulation.utensil
    body = ElasticBody(utensil_mesh(utensil, *PRESET.cells), simulation.youngs_modulus, utensil.poisson_ratio,
                       lambda x: x[2] < utensil.grip_length)
    case = simulation.load_cases[case_index]
    patch = sim_dataset.patch_facets(body, utensil, case, PRESET.patch_radius)
    displacement = body.solve(body.traction_load(patch, fraction * case.force))
    return (body.surface().deformed_vertices(displacement) - simulation.centre) / simulation.scale


def test_an_intermediate_frame_is_an_independent_solve_at_its_load(simulation, sequence):
    frame = 11
    assert sequence.fraction[frame] == pytest.approx(0.4)
    expected = independent_frame(simulation, 1, 0.4)
    moved = np.abs(expected - simulation.states[0]).max()
    assert moved > 1e-3  # the frame is visibly deformed
    np.testing.assert_allclose(sequence.vertices(frame), expected, atol=1e-5 * moved + 1e-6)
    np.testing.assert_allclose(sequence.force[frame], 0.4 * simulation.load_cases[1].force, rtol=1e-6)


def test_the_ramp_reaches_the_scene_and_returns_to_rest(simulation, sequence):
    np.testing.assert_allclose(load_fractions(30, 15)[[0, 29, 44]], [1 / 30, 1.0, 0.0])
    assert len(sequence) == 45
    np.testing.assert_allclose(sequence.vertices(29), simulation.states[2], atol=1e-6)
    np.testing.assert_allclose(sequence.vertices(44), simulation.states[0], atol=1e-6)
    np.testing.assert_array_equal(sequence.force[44], 0.0)
    assert sequence.mesh(10).is_watertight
    assert all(len(points) > 100 for points in sequence.observed)


def test_frames_are_deterministic_by_seed_and_noisy_as_asked(simulation):
    deform_id = simulation.load_cases[0].deform_id
    options = SequenceOptions(up=3, down=1, noise_std=0.01, outlier_fraction=0.2, surface_points=1500)
    first, again = (scene_sequence(simulation, deform_id, options) for _ in range(2))
    other = scene_sequence(simulation, deform_id, dataclasses.replace(options, seed=1))
    for a, b in zip(first.observed, again.observed):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first.observed[0][:50], other.observed[0][:50])
    clean = scene_sequence(simulation, deform_id, dataclasses.replace(options, noise_std=0.0, outlier_fraction=0.0))
    distance = cKDTree(first.surface(2)).query(first.observed[2])[0]
    near = distance[distance < 0.05]  # the noisy points; the strays lie farther on the whole
    assert 0.2 * len(clean.observed[2]) == pytest.approx(len(clean.observed[2]) - len(near), rel=0.3)
    assert np.sqrt(np.mean(near**2)) == pytest.approx(0.01 * np.sqrt(3), rel=0.3)
    assert len(first.observed[2]) == len(clean.observed[2])


def test_a_moving_camera_orbits_the_long_axis(simulation):
    options = SequenceOptions(up=4, down=0, orbit_degrees=2.0, surface_points=600)
    sequence = scene_sequence(simulation, simulation.load_cases[0].deform_id, options)
    angles = np.degrees(np.arctan2(sequence.camera[:, 1], sequence.camera[:, 0]))
    np.testing.assert_allclose(np.diff(np.unwrap(angles, period=360)), 2.0, atol=1e-3)
    np.testing.assert_allclose(sequence.camera[:, 2], sequence.camera[0, 2], atol=1e-5)


def test_the_file_reads_back_exactly(sequence, tmp_path):
    path = write_sequence(sequence, tmp_path / "sequence.npz")
    back = read_sequence(path)
    for field in dataclasses.fields(back):
        value, expected = getattr(back, field.name), getattr(sequence, field.name)
        if field.name == "observed":
            assert all(np.array_equal(a, b) for a, b in zip(value, expected)) and len(value) == len(expected)
        else:
            np.testing.assert_allclose(value, expected, rtol=1e-6)
    np.testing.assert_allclose(back.surface(7), sequence.surface(7), atol=1e-6)


def rewritten(path, tmp_path, **changes):
    """A copy of the sequence file at ``path`` with some arrays replaced."""
    with zipfile.ZipFile(path) as archive:
        arrays = {name[:-4]: np.load(io.BytesIO(archive.read(name))) for name in archive.namelist()}
    target = tmp_path / "changed.npz"
    np.savez(target, **{**arrays, **changes})
    return target


@pytest.mark.parametrize("changes, message", [
    ({"counts": np.array([1, 2])}, "field 'counts' has shape"),
    ({"points": np.zeros((3, 3), np.float32)}, "adds up to"),
    ({"faces": np.array([[0, 1, 10**6]])}, "field 'faces' holds 1000000"),
    ({"format_version": np.int64(9)}, "this reader reads 1"),
])
def test_a_damaged_file_is_refused_naming_the_field(sequence, tmp_path, changes, message):
    path = write_sequence(sequence, tmp_path / "sequence.npz")
    with pytest.raises(DataError, match=message):
        read_sequence(rewritten(path, tmp_path, **changes))


def test_simulate_sequences_solves_each_object_once_in_the_order_asked():
    options = SequenceOptions(up=2, down=1, surface_points=400)
    dataset, _ = sim_dataset.simulate("tiny", seed=0, progress=False)
    keys = [(1, dataset.scenes[-1].deform_id), (0, dataset.scenes[1].deform_id)]
    sequences = simulate_sequences("tiny", 0, keys, options, progress=False)
    assert [(s.object_id, s.deform_id) for s in sequences] == keys
    for sequence, key in zip(sequences, keys):
        scene = next(s for s in dataset if s.key == key)
        np.testing.assert_allclose(sequence.force[1], scene.force, rtol=1e-6)
        gap = cKDTree(sequence.surface(1)).query(scene.surface)[0]
        assert np.sqrt(np.mean(gap**2)) < 0.05  # the full-load frame is the scene's surface (sampled apart)
    with pytest.raises(ValueError, match="no deformation 999"):
        simulate_sequences("tiny", 0, [(0, 999)], options, progress=False)


def test_visibility_levels_see_all_then_less(simulation):
    counts = {}
    for level in ("full", "camera", "occluded"):
        options = SequenceOptions(up=1, down=0, visibility=level, surface_points=800)
        counts[level] = len(scene_sequence(simulation, simulation.load_cases[0].deform_id, options).observed[0])
    assert counts["full"] == 800 > counts["camera"] > counts["occluded"] >= counts["camera"] // 2 - 1
    with pytest.raises(ValueError, match="unknown visibility 'side'"):
        SequenceOptions(visibility="side")
