"""SSD's scene memory: what it keeps of each scene, its file, and the anchor it picks.

* Every kept point is one of its scene's surface points, and the draw is the ``nearest`` lookup's.
* The file round-trips; a damaged one is refused, naming the file and the problem.
* The anchor: the best one-way fit (checked by brute force), the measured force breaking near-ties.
* Joining memories (a new object's rows) pads the contact sets.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ssd_jax.data import DataError
from ssd_jax.data.kept_surface import NOMINAL
from ssd_jax.nearest.config import NearestConfig
from ssd_jax.nearest.train import build_library
from ssd_jax.ssd import config as ssd_configs
from ssd_jax.ssd.memory import MEMORY_FILE, SceneMemory, build_memory, joined, load_memory, save_memory
from ssd_jax.ssd.train import trivial_contacts
from tests.helpers import make_dataset

CONFIG = ssd_configs.preset("smoke")


@pytest.fixture(scope="module")
def dataset_and_memory():
    dataset = make_dataset(num_objects=2, num_deformations=3)
    return dataset, build_memory(dataset, trivial_contacts(dataset, CONFIG), CONFIG)


def test_memory_keeps_each_scene_as_the_lookup_keeps_it(dataset_and_memory):
    dataset, memory = dataset_and_memory
    library = build_library(dataset, NearestConfig(seed=CONFIG.seed))
    np.testing.assert_array_equal(memory.surface, library.surface)
    np.testing.assert_array_equal(memory.normals, library.normals)
    for row, scene in enumerate(dataset):
        deform_id = NOMINAL if scene.is_nominal else scene.deform_id
        assert (memory.object_id[row], memory.deform_id[row]) == (scene.object_id, deform_id)
        distances = np.min(np.linalg.norm(memory.surface[row][:, None] - scene.surface[None], axis=-1), axis=1)
        assert np.all(distances == 0)  # every kept point is one of the scene's own
        np.testing.assert_array_equal(memory.force[row], scene.force)
        assert memory.contact_mask[row].any()


def test_memory_file_round_trips(dataset_and_memory, tmp_path):
    _, memory = dataset_and_memory
    save_memory(memory, tmp_path)
    loaded = load_memory(tmp_path)
    for field in dataclasses.fields(SceneMemory):
        np.testing.assert_array_equal(getattr(loaded, field.name), getattr(memory, field.name))
    assert load_memory(tmp_path / "elsewhere") is None  # a run written without a memory


@pytest.mark.parametrize("damage, message", [
    (lambda fields: fields.pop("force"), "field.s. force missing"),
    (lambda fields: fields.update(force=fields["force"][:1]), "field 'force' has shape"),
    (lambda fields: fields.update(contact_mask=np.zeros_like(fields["contact_mask"])), "at least one contact"),
])
def test_a_damaged_memory_file_is_refused(dataset_and_memory, tmp_path, damage, message):
    _, memory = dataset_and_memory
    fields = {field.name: getattr(memory, field.name) for field in dataclasses.fields(SceneMemory)}
    damage(fields)
    np.savez(tmp_path / MEMORY_FILE, **fields)
    with pytest.raises(DataError, match=f"{MEMORY_FILE}: .*{message}"):
        load_memory(tmp_path)


def test_a_memory_file_that_is_not_an_npz_is_refused(tmp_path):
    (tmp_path / MEMORY_FILE).write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(DataError, match="not a readable scene memory"):
        load_memory(tmp_path)


def test_anchor_is_the_best_one_way_fit(dataset_and_memory):
    dataset, memory = dataset_and_memory
    rng = np.random.default_rng(3)
    for scene in dataset:
        observed = scene.surface[rng.choice(len(scene.surface), 30)] + rng.normal(0, 0.01, (30, 3))
        rows = np.flatnonzero(memory.object_id == scene.object_id)
        brute = [np.mean(np.min(np.sum((observed[:, None] - memory.surface[r][None]) ** 2, -1), 1)) for r in rows]
        assert memory.best_fitting_row(scene.object_id, observed) == rows[int(np.argmin(brute))]
    assert memory.best_fitting_row(9, observed) is None


def planes_memory(heights: list[float], forces: list[list[float]]) -> SceneMemory:
    """Object 0's planes z = heights[i] (a 40 x 40 grid of [-0.4, 0.4]^2) under forces[i]."""
    grid = np.stack(np.meshgrid(np.linspace(-0.4, 0.4, 40), np.linspace(-0.4, 0.4, 40)), -1).reshape(-1, 2)
    surface = np.stack([np.column_stack([grid, np.full(len(grid), h)]) for h in heights]).astype(np.float32)
    count = len(heights)
    return SceneMemory(np.zeros(count, np.int64), np.arange(count, dtype=np.int64), surface, np.zeros_like(surface),
                       np.zeros((count, 1, 3), np.float32), np.ones((count, 1), bool), np.float32(forces))


def test_the_measured_force_breaks_a_near_tie_of_fits_and_only_that():
    # the planes z = 0 and z = 0.001 fit points of z = 0 within 2 % of each other (the grid's own spacing
    # dominates both fits); the plane z = 0.3 fits far worse, though its force is the measured one
    memory = planes_memory([0.0, 0.001, 0.3], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    observed = np.column_stack([np.random.default_rng(0).uniform(-0.4, 0.4, (200, 2)), np.zeros(200)])
    assert memory.best_fitting_row(0, observed, np.array([0.0, 1.0, 0.0]), 0.0) == 0
    assert memory.best_fitting_row(0, observed, np.array([0.0, 1.0, 0.0]), 0.05) == 1
    assert memory.best_fitting_row(0, observed, np.array([1.0, 0.0, 0.0]), 0.05) == 0
    assert memory.best_fitting_row(0, observed, np.array([0.0, 0.0, 1.0]), 0.05) in (0, 1)


def test_joined_memories_pad_contacts_and_refuse_other_point_counts(dataset_and_memory):
    _, memory = dataset_and_memory
    wide = planes_memory([0.0], [[1, 0, 0]])
    wide = dataclasses.replace(wide, surface=np.zeros((1, memory.surface.shape[1], 3), np.float32),
                               normals=np.zeros((1, memory.surface.shape[1], 3), np.float32),
                               contact=np.ones((1, 2 * memory.contact.shape[1], 3), np.float32),
                               contact_mask=np.ones((1, 2 * memory.contact.shape[1]), bool))
    both = joined(memory, wide)
    rows, size = len(memory.object_id), memory.contact.shape[1]
    assert both.contact.shape == (rows + 1, 2 * size, 3)
    np.testing.assert_array_equal(both.contact_mask[:rows, :size], memory.contact_mask)
    assert not both.contact_mask[:rows, size:].any() and both.contact_mask[rows].all()
    with pytest.raises(DataError, match="cannot be joined"):
        joined(memory, planes_memory([0.0], [[1, 0, 0]]))
