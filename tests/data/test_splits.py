"""Splits of a hand-built dataset (3 objects x 8 deformations): counts, partition, which forces."""

import numpy as np
import pytest

from ssd_jax.data import DataError, splits
from tests.helpers import make_dataset, make_sphere_scene

NUM_OBJECTS, NUM_DEFORMATIONS = 3, 8


@pytest.fixture(scope="module")
def dataset():
    return make_dataset(num_objects=NUM_OBJECTS, num_deformations=NUM_DEFORMATIONS)


OPTIONS = {"k_deformed": {"k": 3}}


def keys(dataset) -> set:
    return {scene.key for scene in dataset}


def deformation_ids(dataset, object_id) -> set:
    return {s.deform_id for s in dataset if s.object_id == object_id and s.deform_id is not None}


@pytest.mark.parametrize("name", splits.NAMES)
def test_nominal_always_in_train_and_order_kept(dataset, name):
    split = splits.make(name, dataset, **OPTIONS.get(name, {}))
    assert {(o, None) for o in range(NUM_OBJECTS)} <= keys(split.train)
    order = [s.key for s in dataset]
    for part in (split.train, split.test):
        positions = [order.index(s.key) for s in part]
        assert positions == sorted(positions)
        assert all(s is dataset.scene(*s.key) for s in part)


@pytest.mark.parametrize("name", [n for n in splits.NAMES if n != "known"])
def test_train_and_test_partition_the_dataset(dataset, name):
    split = splits.make(name, dataset, **OPTIONS.get(name, {}))
    assert not keys(split.train) & keys(split.test)
    assert keys(split.train) | keys(split.test) == keys(dataset)
    assert all(not s.is_nominal for s in split.test)


def test_known_trains_and_tests_on_everything(dataset):
    split = splits.make("known", dataset)
    assert keys(split.train) == keys(split.test) == keys(dataset)


def brute_force_ranked(dataset, object_id) -> list:
    """Deformation ids of an object sorted by force magnitude, smallest first."""
    deformed = [s for s in dataset if s.object_id == object_id and not s.is_nominal]
    magnitudes = [np.sqrt(np.sum(s.force.astype(np.float64) ** 2)) for s in deformed]
    return [deformed[i].deform_id for i in np.argsort(magnitudes, kind="stable")]


@pytest.mark.parametrize(
    ("name", "num_withheld"), [("lowest", 5), ("highest", 5), ("lowest", 2), ("highest", 8)]
)
def test_magnitude_splits_withhold_the_extreme_forces(dataset, name, num_withheld):
    split = splits.make(name, dataset, num_withheld=num_withheld)
    assert len(split.test) == NUM_OBJECTS * num_withheld
    assert len(split.train) == NUM_OBJECTS * (1 + NUM_DEFORMATIONS - num_withheld)
    for object_id in range(NUM_OBJECTS):
        ranked = brute_force_ranked(dataset, object_id)
        expected = (
            ranked[:num_withheld] if name == "lowest" else ranked[len(ranked) - num_withheld :]
        )
        assert deformation_ids(split.test, object_id) == set(expected)


def test_default_withholds_five_per_object(dataset):
    for name in ("random", "lowest", "highest"):
        split = splits.make(name, dataset)
        for object_id in range(NUM_OBJECTS):
            assert len(deformation_ids(split.test, object_id)) == 5
            assert len(deformation_ids(split.train, object_id)) == NUM_DEFORMATIONS - 5


def test_random_is_deterministic_per_seed_and_seeds_differ(dataset):
    same = [keys(splits.make("random", dataset, seed=3).test) for _ in range(2)]
    assert same[0] == same[1]
    by_seed = {frozenset(keys(splits.make("random", dataset, seed=seed).test)) for seed in range(5)}
    assert len(by_seed) > 1
    split = splits.make("random", dataset, num_withheld=3, seed=1)
    assert all(len(deformation_ids(split.test, o)) == 3 for o in range(NUM_OBJECTS))


def test_direction_splits_on_sign_of_u_y(dataset):
    along_plane = make_sphere_scene(0, 99, np.array([1.0, 0.0, 0.0]), np.random.default_rng(5))
    with_zero_y = dataset.with_scenes(dataset.scenes + (along_plane,))
    split = splits.make("direction", with_zero_y)
    expected_test = {s.key for s in with_zero_y if s.force[1] < 0}
    assert keys(split.test) == expected_test
    assert (0, 99) in keys(split.train)
    assert all(s.force[1] >= 0 for s in split.train)
    assert len(split.test) == NUM_OBJECTS * NUM_DEFORMATIONS // 2  # helpers alternate the sign


def test_no_deformed_tests_every_deformation_of_target(dataset):
    split = splits.make("no_deformed", dataset, target=1)
    assert keys(split.test) == {s.key for s in dataset.deformed(1)}
    assert (1, None) in keys(split.train)
    assert keys(splits.make("no_deformed", dataset).test) == {s.key for s in dataset.deformed(2)}


@pytest.mark.parametrize("k", (0, 1, 3, NUM_DEFORMATIONS - 1))
def test_k_deformed_keeps_k_deformations_of_target(dataset, k):
    split = splits.make("k_deformed", dataset, k=k, target=0, seed=2)
    assert len(deformation_ids(split.train, 0)) == k
    assert len(split.test) == NUM_DEFORMATIONS - k
    assert all(s.object_id == 0 for s in split.test)
    for other in (1, 2):
        assert deformation_ids(split.train, other) == deformation_ids(dataset, other)


def test_k_deformed_is_deterministic_per_seed_and_seeds_differ(dataset):
    def kept(seed):
        return frozenset(keys(splits.make("k_deformed", dataset, k=2, seed=seed).train))

    assert kept(4) == kept(4)
    assert len({kept(seed) for seed in range(6)}) > 1


def test_make_leaves_the_dataset_unchanged(dataset):
    scenes = dataset.scenes
    splits.make("random", dataset, seed=0)
    assert dataset.scenes is scenes and len(dataset) == NUM_OBJECTS * (NUM_DEFORMATIONS + 1)


@pytest.mark.parametrize(
    ("name", "options", "message"),
    [
        (
            "forces",
            {},
            r"unknown split 'forces'; valid splits: known, random, lowest, highest, direction",
        ),
        ("k_deformed", {"k": NUM_DEFORMATIONS}, r"k = 8 must be smaller than the 8 deformations"),
        ("k_deformed", {"k": -1}, r"option 'k' must be an int >= 0"),
        ("k_deformed", {}, r"needs option\(s\): k"),
        (
            "no_deformed",
            {"target": 7},
            r"unknown target object 7; the dataset has objects \[0, 1, 2\]",
        ),
        ("k_deformed", {"k": 1, "target": True}, r"option 'target' must be an object id"),
        (
            "lowest",
            {"num_withheld": 9},
            r"object 0 has 8 deformations, fewer than the 9 to withhold",
        ),
        ("random", {"num_withheld": 0}, r"option 'num_withheld' must be an int >= 1"),
        ("lowest", {"seed": 1}, r"unexpected option\(s\) \['seed'\]; it accepts: num_withheld"),
        ("direction", {"target": 1}, r"unexpected option\(s\) \['target'\]; it accepts: none"),
        ("random", {"seed": -2}, r"option 'seed' must be an int >= 0"),
    ],
)
def test_impossible_options_are_clear_errors(dataset, name, options, message):
    with pytest.raises(DataError, match=message):
        splits.make(name, dataset, **options)


def test_empty_test_set_is_an_error(dataset):
    upward = dataset.select(lambda s: s.force[1] >= 0)
    with pytest.raises(DataError, match=r"split 'direction' leaves the test set empty"):
        splits.make("direction", upward)


def test_validation_scenes_come_from_the_training_set_by_the_split_rule():
    dataset = make_dataset(num_objects=3, num_deformations=8)
    for name, options in [("highest", {"num_withheld": 2}), ("lowest", {"num_withheld": 2}),
                          ("random", {"num_withheld": 2, "seed": 0}), ("direction", {"num_withheld": 2}),
                          ("no_deformed", {"target": 1}), ("k_deformed", {"k": 2, "target": 1, "seed": 0})]:
        split = splits.make(name, dataset, **{k: v for k, v in options.items()
                                               if not (name == "direction" and k == "num_withheld")})
        carved = splits.validation(name, split.train, **options)
        test_keys = {s.key for s in split.test}
        validation_keys = {s.key for s in carved.test}
        assert validation_keys and not validation_keys & test_keys, name
        assert validation_keys | {s.key for s in carved.train} == {s.key for s in split.train}, name
        assert not validation_keys & {s.key for s in carved.train}, name
    # highest: each object's validation forces are the largest left in training, below every test force.
    split = splits.make("highest", dataset, num_withheld=2)
    carved = splits.validation("highest", split.train, num_withheld=2)
    for object_id in dataset.object_ids:
        norm = lambda scenes: [float(np.linalg.norm(s.force)) for s in scenes if s.object_id == object_id]  # noqa: E731
        assert max(norm(carved.train.deformed())) <= min(norm(carved.test)) <= max(norm(carved.test))
        assert max(norm(carved.test)) <= min(norm(split.test))
    # direction: the validation forces have the smallest u_y of the (u_y >= 0) training forces.
    split = splits.make("direction", dataset)
    carved = splits.validation("direction", split.train, num_withheld=2)
    for object_id in dataset.object_ids:
        held = [s.force[1] for s in carved.test if s.object_id == object_id]
        kept = [s.force[1] for s in carved.train.deformed() if s.object_id == object_id]
        assert max(held) <= min(kept) and min(held) >= 0
    # no_deformed: another object's deformations, the target's never.
    carved = splits.validation("no_deformed", splits.make("no_deformed", dataset, target=1).train, target=1)
    assert {s.object_id for s in carved.test} == {2}
