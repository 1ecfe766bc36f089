"""Each object's transform to metres (``ssd_jax.data.transform``) and the offsets a dataset records: the
simulator's normalisation reproduced, files without offsets still read, offsets kept through the .npz and splits."""

import zipfile

import numpy as np
import pytest

from ssd_jax.data import DataError, Dataset, load, save, splits
from ssd_jax.data.transform import IDENTITY, ObjectTransform, normalising_transform, object_transform
from ssd_jax.sim import simulate
from tests.helpers import make_dataset


def test_the_normalisation_is_the_simulators():
    _, simulations = simulate("tiny", seed=0, progress=False)
    for simulation in simulations:
        metres = simulation.states * simulation.scale + simulation.centre
        transform = normalising_transform(metres.reshape(-1, 3))
        assert transform.scale == pytest.approx(simulation.scale, rel=1e-12)
        np.testing.assert_allclose(transform.offset, simulation.centre, rtol=0, atol=1e-12)


def test_a_transform_maps_to_metres_and_back():
    transform = ObjectTransform(0.125, (1.0, -2.0, 0.5))
    points = np.array([[0.0, 0.0, 0.0], [1.0, -1.0, 0.5]])
    np.testing.assert_array_equal(transform.to_metres(points), [[1.0, -2.0, 0.5], [1.125, -2.125, 0.5625]])
    np.testing.assert_array_equal(transform.to_normalised(transform.to_metres(points)), points)
    np.testing.assert_array_equal(IDENTITY.to_metres(points), points)


def test_a_box_normalises_its_largest_half_extent_to_nine_tenths_about_its_centre():
    corners = np.array([[1.0, 2.0, 3.0], [1.4, 2.1, 5.0]])
    transform = normalising_transform(corners)
    assert transform.scale == pytest.approx(1.0 / 0.9) and transform.offset == pytest.approx((1.2, 2.05, 4.0))
    np.testing.assert_allclose(np.abs(transform.to_normalised(corners))[:, 2], 0.9)


def test_one_point_has_no_extent_to_normalise():
    with pytest.raises(DataError, match="one point"):
        normalising_transform(np.ones((4, 3)))


def test_object_transform_reads_scale_and_offset_and_refuses_scales_that_disagree():
    dataset = make_dataset(num_objects=2, num_deformations=2)
    assert object_transform(dataset, 1) == ObjectTransform(0.1, (0.0, 0.0, 0.0))
    placed = Dataset(dataset.scenes, dataset.object_names, [[0, 0, 0], [0.5, 0.25, -1.0]])
    assert object_transform(placed, 1) == ObjectTransform(0.1, (0.5, 0.25, -1.0))
    mixed = placed.with_scenes([s.replace(scale=0.2) if s.deform_id == 2 else s for s in placed])
    with pytest.raises(DataError, match="object 1: its scenes have scales from 0.1 to 0.2"):
        object_transform(mixed, 1)
    with pytest.raises(DataError, match="object 7: no scene"):
        object_transform(placed, 7)


def test_offsets_must_be_finite_rows_of_three_for_every_object():
    dataset = make_dataset(num_objects=2, num_deformations=1)
    for offsets, message in (([[0, 0, 0]], "1 object offsets for object ids"), ([[0, 0], [0, 0]], "shape"),
                             ([[0, 0, np.nan], [0, 0, 0]], "NaN")):
        with pytest.raises(DataError, match=message):
            Dataset(dataset.scenes, dataset.object_names, offsets)


def test_offsets_survive_the_npz_and_splits_and_a_file_without_them_keeps_the_old_layout(tmp_path):
    dataset = make_dataset(num_objects=2, num_deformations=6)
    save(dataset, tmp_path / "old.npz")
    with zipfile.ZipFile(tmp_path / "old.npz") as archive:
        assert "object_offsets.npy" not in archive.namelist()
    assert load(tmp_path / "old.npz").object_offsets.shape == (0, 3)
    placed = Dataset(dataset.scenes, dataset.object_names, [[0.1, 0.2, 0.3], [-1.0, 0.0, 2.5]])
    save(placed, tmp_path / "placed.npz")
    loaded = load(tmp_path / "placed.npz")
    np.testing.assert_array_equal(loaded.object_offsets, placed.object_offsets)
    split = splits.make("highest", loaded, num_withheld=2)
    np.testing.assert_array_equal(split.train.object_offsets, placed.object_offsets)
    np.testing.assert_array_equal(split.test.object_offsets, placed.object_offsets)
