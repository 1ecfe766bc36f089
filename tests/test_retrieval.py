"""The shared retrieval component against references written here: brute-force nearest neighbours and
feature distances, and planes whose fits are known.

* The records keep each scene's own points, ids, force and contacts (or the contact sets given).
* Their file round-trips; a damaged one is refused, naming the file and the problem.
* ``best_fit`` is the brute-force best one-way fit; the measured force breaks near-ties, and only those.
* ``nearest_by_features`` is the brute-force nearest (force, contact centroid) under each rule.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ssd_jax import retrieval
from ssd_jax.data import DataError
from ssd_jax.data.kept_surface import NOMINAL
from ssd_jax.retrieval import FeatureRule, SceneRecords
from tests.helpers import make_dataset


@pytest.fixture(scope="module")
def dataset_and_records():
    dataset = make_dataset(num_objects=2, num_deformations=3)
    return dataset, retrieval.build_records(dataset, 50, seed=0)


def test_records_keep_each_scenes_own_points_ids_force_and_contacts(dataset_and_records):
    dataset, records = dataset_and_records
    assert len(records) == len(dataset) and records.surface.shape == records.normals.shape == (len(dataset), 50, 3)
    for row, scene in enumerate(dataset):
        assert (records.object_id[row], records.deform_id[row]) == (
            scene.object_id, NOMINAL if scene.is_nominal else scene.deform_id)
        distances = np.min(np.linalg.norm(records.surface[row][:, None] - scene.surface[None], axis=-1), axis=1)
        assert np.all(distances == 0)  # every kept point is one of the scene's own
        np.testing.assert_array_equal(records.force[row], scene.force.astype(np.float32))
        kept = records.contact[row][records.contact_mask[row]]
        np.testing.assert_array_equal(kept, scene.contact.astype(np.float32))  # a nominal scene's: none
    centroids = retrieval.contact_centroids(records)
    for row, scene in enumerate(dataset):
        if scene.is_nominal:
            assert np.all(np.isnan(centroids[row]))
        else:
            np.testing.assert_allclose(centroids[row], scene.contact.mean(axis=0), rtol=1e-6)


def test_records_keep_the_contact_sets_they_are_given(dataset_and_records):
    dataset, _ = dataset_and_records
    sets = [np.full((k % 3 + 1, 3), k, np.float32) for k in range(len(dataset))]
    records = retrieval.build_records(dataset, 20, seed=0, contacts=sets)
    assert records.contact.shape == (len(dataset), 3, 3)
    for row, contact in enumerate(sets):
        np.testing.assert_array_equal(records.contact[row][records.contact_mask[row]], contact)
    with pytest.raises(ValueError, match="contact sets for"):
        retrieval.build_records(dataset, 20, seed=0, contacts=sets[:2])
    with pytest.raises(DataError, match="no scenes"):
        retrieval.build_records([], 20, seed=0)


def test_record_file_round_trips(dataset_and_records, tmp_path):
    _, records = dataset_and_records
    retrieval.save_records(records, tmp_path / retrieval.RECORDS_FILE)
    loaded = retrieval.load_records(tmp_path / retrieval.RECORDS_FILE)
    for name in retrieval.FIELDS:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(records, name))
    with pytest.raises(FileNotFoundError, match="missing"):
        retrieval.load_records(tmp_path / "elsewhere.npz")


def fields_of(records: SceneRecords) -> dict[str, np.ndarray]:
    return {name: getattr(records, name) for name in retrieval.FIELDS}


@pytest.mark.parametrize("damage, message", [
    (lambda fields: fields.pop("force"), "field.s. force missing"),
    (lambda fields: fields.update(force=fields["force"][:1]), "field 'force' has shape"),
    (lambda fields: fields.update(surface=fields["surface"][:, :0], normals=fields["normals"][:, :0]),
     "surface points"),
    (lambda fields: fields.update(contact_mask=np.zeros_like(fields["contact_mask"])), "deformed scene needs"),
])
def test_a_damaged_record_file_is_refused(dataset_and_records, tmp_path, damage, message):
    _, records = dataset_and_records
    fields = fields_of(records)
    damage(fields)
    np.savez(tmp_path / "records.npz", **fields)
    with pytest.raises(DataError, match=f"records.npz: .*{message}"):
        retrieval.load_records(tmp_path / "records.npz")


def test_a_record_file_that_is_not_an_npz_is_refused(tmp_path):
    (tmp_path / "records.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(DataError, match="not a readable scene record"):
        retrieval.load_records(tmp_path / "records.npz")


def planes(heights: list[float], forces: list[list[float]], object_id: int = 0, grid: int = 40) -> SceneRecords:
    """Deformed scenes of one object: the planes z = heights[i] (a grid x grid lattice of [-0.4, 0.4]^2)
    under forces[i], one contact point each."""
    lattice = np.stack(np.meshgrid(np.linspace(-0.4, 0.4, grid), np.linspace(-0.4, 0.4, grid)), -1).reshape(-1, 2)
    surface = np.stack([np.column_stack([lattice, np.full(len(lattice), h)]) for h in heights]).astype(np.float32)
    count = len(heights)
    return SceneRecords(np.full(count, object_id, np.int64), np.arange(count, dtype=np.int64), surface,
                        np.zeros_like(surface), np.float32(forces), np.zeros((count, 1, 3), np.float32),
                        np.ones((count, 1), bool))


def test_joined_records_pad_contacts_and_refuse_other_point_counts(dataset_and_records):
    _, records = dataset_and_records
    wide = dataclasses.replace(planes([0.0], [[1, 0, 0]], grid=1), surface=np.zeros((1, 50, 3), np.float32),
                               normals=np.zeros((1, 50, 3), np.float32),
                               contact=np.ones((1, 2 * records.contact.shape[1], 3), np.float32),
                               contact_mask=np.ones((1, 2 * records.contact.shape[1]), bool))
    both = retrieval.joined(records, wide)
    rows, width = len(records), records.contact.shape[1]
    assert both.contact.shape == (rows + 1, 2 * width, 3) and both.object_id.tolist()[-1] == 0
    np.testing.assert_array_equal(both.contact_mask[:rows, :width], records.contact_mask)
    assert not both.contact_mask[:rows, width:].any() and both.contact_mask[rows].all()
    with pytest.raises(DataError, match="cannot be joined"):
        retrieval.joined(records, planes([0.0], [[1, 0, 0]]))


def brute_force_fit(observed: np.ndarray, surface: np.ndarray) -> float:
    """Mean over observations of the squared distance to the nearest surface point, by brute force."""
    return float(np.mean(np.min(np.sum((observed[:, None] - surface[None].astype(np.float64)) ** 2, -1), 1)))


def test_best_fit_is_the_brute_force_best_one_way_fit(dataset_and_records):
    dataset, records = dataset_and_records
    rng = np.random.default_rng(3)
    for scene in dataset:
        observed = scene.surface[rng.choice(len(scene.surface), 30)] + rng.normal(0, 0.01, (30, 3))
        drawn = retrieval.observation_draw(observed, 64, seed=2)
        assert drawn.shape == (64, 3) and np.isin(drawn, observed).all()
        rows = np.flatnonzero(records.object_id == scene.object_id)
        brute = [brute_force_fit(drawn, records.surface[r]) for r in rows]
        np.testing.assert_allclose(retrieval.one_way_fits(records, rows, drawn), brute, rtol=1e-9)
        assert retrieval.best_fit(records, scene.object_id, observed, points=64, seed=2) == rows[np.argmin(brute)]
    assert retrieval.best_fit(records, 9, observed) is None


def test_best_fit_picks_the_plane_the_observations_lie_on():
    records = planes([-0.3, 0.0, 0.3], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    for row, height in enumerate([-0.3, 0.0, 0.3]):
        observed = np.column_stack([np.random.default_rng(row).uniform(-0.4, 0.4, (100, 2)), np.full(100, height)])
        assert retrieval.best_fit(records, 0, observed, np.array([0.0, 0.0, 1.0])) == row


def test_the_measured_force_breaks_a_near_tie_of_fits_and_only_that():
    # the planes z = 0 and z = 0.001 fit points of z = 0 within 2 % of each other (the lattice's own spacing
    # dominates both fits); the plane z = 0.3 fits far worse, though its force is the measured one
    records = planes([0.0, 0.001, 0.3], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    observed = np.column_stack([np.random.default_rng(0).uniform(-0.4, 0.4, (200, 2)), np.zeros(200)])
    fits = retrieval.one_way_fits(records, np.arange(3), retrieval.observation_draw(observed))
    assert fits[1] < 1.05 * fits[0] < fits[2]
    assert retrieval.best_fit(records, 0, observed, np.array([0.0, 1.0, 0.0]), tolerance=0.0) == 0
    assert retrieval.best_fit(records, 0, observed, None) == 0
    assert retrieval.best_fit(records, 0, observed, np.array([0.0, 1.0, 0.0])) == 1
    assert retrieval.best_fit(records, 0, observed, np.array([1.0, 0.0, 0.0])) == 0
    assert retrieval.best_fit(records, 0, observed, np.array([0.0, 0.0, 1.0])) in (0, 1)


def brute_force_row(dataset, scene, rule: FeatureRule) -> tuple[int, int | None]:
    """The (object, deform) key ``nearest_by_features`` must pick, from the scenes themselves: the
    nominal scene where pooled and nearer in force than every deformed one, else the deformed scene
    nearest by the rule's distance."""
    deformed = list(dataset.deformed())
    forces = np.array([s.force for s in deformed], np.float64)
    centroids = np.array([s.contact.mean(axis=0) for s in deformed])
    if rule.standardised:
        force_scale, contact_scale = forces.std(axis=0), centroids.std(axis=0)
    else:
        force_scale = contact_scale = np.ones(3)
    candidates = [s for s in deformed if s.object_id == scene.object_id]
    by_force = [np.linalg.norm((s.force - scene.force) / force_scale) for s in candidates]
    if rule.nominal_in_pool and np.linalg.norm(scene.force / force_scale) < min(by_force):
        return (scene.object_id, None)

    def distance(s) -> float:
        force_term = np.sum(((s.force - scene.force) / force_scale) ** 2)
        contact_term = np.sum(((s.contact.mean(axis=0) - scene.contact.mean(axis=0)) / contact_scale) ** 2)
        return float(np.sqrt(force_term + rule.contact_weight**2 * contact_term))

    return min(candidates, key=distance).key


@pytest.mark.parametrize("rule", [FeatureRule(), FeatureRule(0.0, True, False), FeatureRule(4.0, True, True),
                                  FeatureRule(30.0, False, False)], ids=str)
def test_nearest_by_features_is_the_brute_force_nearest_scene(rule):
    dataset = make_dataset(num_objects=2, num_deformations=6, seed=1)
    train = dataset.select(lambda s: s.deform_id is None or s.deform_id % 3 != 0)
    records = retrieval.build_records(train, 10, seed=0)
    rng = np.random.default_rng(0)
    queries = [s for s in dataset.deformed() if s.deform_id % 3 == 0]
    queries += [dataclasses.replace(s, force=0.05 * s.force) for s in queries]  # near zero: the nominal's turn
    picked_nominal = False
    for scene in queries:
        contact = scene.contact + rng.normal(0, 0.01, scene.contact.shape)
        scene = dataclasses.replace(scene, contact=contact)
        row = retrieval.nearest_by_features(records, scene.object_id, scene.force, scene.contact, rule)
        object_id, deform_id = brute_force_row(train, scene, rule)
        assert (records.object_id[row], records.deform_id[row]) == (object_id, NOMINAL if deform_id is None
                                                                    else deform_id)
        picked_nominal |= deform_id is None
    assert picked_nominal == rule.nominal_in_pool


def test_nominal_queries_and_objects_without_deformed_scenes_get_the_nominal_row(dataset_and_records):
    dataset, records = dataset_and_records
    nominal = {o: int(np.flatnonzero((records.object_id == o) & (records.deform_id == NOMINAL))[0]) for o in (0, 1)}
    assert retrieval.nearest_by_features(records, 1, None, None) == nominal[1]
    only_nominal = retrieval.build_records([dataset.nominal(0)], 10, seed=0)
    pooled = FeatureRule(1.0, True, True)
    assert retrieval.nearest_by_features(only_nominal, 0, np.ones(3), np.zeros((1, 3)), pooled) == 0
    assert "object 7 has no training scene" in retrieval.nearest_by_features(records, 7, np.ones(3), np.zeros((1, 3)))
    deformed_only = retrieval.build_records(list(dataset.deformed(0)), 10, seed=0)
    assert "no nominal training scene" in retrieval.nearest_by_features(deformed_only, 0, None, None)
    assert "not finite" in retrieval.nearest_by_features(records, 0, np.full(3, 1e200), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="non-empty"):
        retrieval.nearest_by_features(records, 0, np.ones(3), np.zeros((0, 3)))


@pytest.mark.parametrize("weight", [-1.0, np.inf, np.nan])
def test_a_rule_refuses_a_bad_contact_weight(weight):
    with pytest.raises(ValueError, match="contact_weight"):
        FeatureRule(contact_weight=weight)
