"""The training scenes an SSD run keeps for its anchored estimate (``ssd_jax.retrieval``'s records).

* The kept points are the ``nearest`` lookup's for the same seed; the contact set of each scene is the one
  the force encoder sees (a nominal scene's: its object's patch; a large set: its fixed subsample).
* A run writes them when training starts and reads them back; a run without them has none.
"""

from __future__ import annotations

import numpy as np
import pytest

from ssd_jax import methods, retrieval
from ssd_jax.nearest.config import NearestConfig
from ssd_jax.ssd import config as ssd_configs
from ssd_jax.ssd.reconstruct import subsample_contact
from ssd_jax.ssd.train import load_scene_records, scene_records, trivial_contacts
from tests.helpers import make_dataset

CONFIG = ssd_configs.preset("smoke", max_contact_points=3)


@pytest.fixture(scope="module")
def dataset_and_records():
    dataset = make_dataset(num_objects=2, num_deformations=3)
    patches = trivial_contacts(dataset, CONFIG)
    return dataset, patches, scene_records(dataset, patches, CONFIG)


def test_records_keep_each_scene_as_the_lookup_keeps_it(dataset_and_records, tmp_path):
    dataset, _, records = dataset_and_records
    lookup = methods.get("nearest").fit(dataset, tmp_path, preset=NearestConfig(seed=CONFIG.seed)).extras
    for name in ("object_id", "deform_id", "surface", "normals", "force"):
        np.testing.assert_array_equal(getattr(records, name), getattr(lookup, name))


def test_each_scene_keeps_the_contact_set_the_force_encoder_sees(dataset_and_records):
    dataset, patches, records = dataset_and_records
    assert records.contact.shape[1] == 3
    for row, scene in enumerate(dataset):
        expected = patches[scene.object_id] if scene.is_nominal else scene.contact
        kept = records.contact[row][records.contact_mask[row]]
        np.testing.assert_array_equal(kept, subsample_contact(expected, 3).astype(np.float32))
        assert len(kept) == min(3, len(expected))


def test_a_run_reads_back_its_records_and_none_without_them(dataset_and_records, tmp_path):
    _, _, records = dataset_and_records
    assert load_scene_records(tmp_path) is None
    retrieval.save_records(records, tmp_path / retrieval.RECORDS_FILE)
    loaded = load_scene_records(tmp_path)
    for name in retrieval.FIELDS:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(records, name))
