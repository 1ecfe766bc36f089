"""Load cases of the paper preset, made without solving: ids, 12/12 split, magnitudes, centres."""

import numpy as np
import pytest

from ssd_jax.sim.dataset import PRESETS, object_load_cases
from ssd_jax.sim.geometry import utensils
from ssd_jax.sim.loads import MAX_TANGENTIAL_ANGLE, face_directions, make_load_cases


@pytest.fixture(scope="module")
def paper_cases():
    preset = PRESETS["paper"]
    return [object_load_cases(preset, i, seed=0) for i in range(len(preset.utensil_names))]


def test_paper_ids_are_virdo_numbered(paper_cases):
    assert len(paper_cases) == 6
    for object_id, cases in enumerate(paper_cases):
        assert [c.deform_id for c in cases] == list(range(24 * object_id, 24 * object_id + 24))


def test_paper_direction_split_is_twelve_and_twelve(paper_cases):
    for cases in paper_cases:
        up = sum(c.force[1] > 0 for c in cases)
        down = sum(c.force[1] < 0 for c in cases)
        assert (up, down) == (12, 12)


def test_paper_magnitudes_distinct_and_spread(paper_cases):
    low, high = PRESETS["paper"].force_range
    for cases in paper_cases:
        magnitudes = np.array([c.magnitude for c in cases])
        assert len(np.unique(np.round(magnitudes, 6))) == 24
        assert magnitudes.min() >= low and magnitudes.max() <= high
        assert magnitudes.max() / magnitudes.min() > 0.8 * high / low  # the range is used


def test_directions_press_a_face_with_tangential_parts():
    directions = face_directions(2000, np.random.default_rng(3))
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, rtol=1e-12)
    tilt = np.arccos(np.abs(directions[:, 1]))
    assert tilt.max() <= MAX_TANGENTIAL_ANGLE + 1e-12
    assert np.median(tilt) > np.deg2rad(10)  # tangential parts are not negligible
    assert np.sum(directions[:, 1] > 0) == 1000


def test_odd_count_is_refused():
    with pytest.raises(ValueError, match="even number"):
        face_directions(5, np.random.default_rng(0))


def test_contact_centres_cover_the_blade(paper_cases):
    by_name = {u.name: u for u in utensils()}
    for name, cases in zip(PRESETS["paper"].utensil_names, paper_cases):
        t_start, t_end = by_name[name].blade_t_range()
        centres = np.array([c.centre_st for c in cases])
        assert np.all((centres[:, 1] > t_start) & (centres[:, 1] < t_end))
        assert np.all(np.abs(centres[:, 0]) < 1)
        assert np.ptp(centres[:, 1]) > 0.4 * (t_end - t_start) and np.ptp(centres[:, 0]) > 0.4


def test_load_cases_are_deterministic_per_seed():
    first = object_load_cases(PRESETS["paper"], 2, seed=7)
    second = object_load_cases(PRESETS["paper"], 2, seed=7)
    other = object_load_cases(PRESETS["paper"], 2, seed=8)
    for a, b, c in zip(first, second, other):
        assert np.array_equal(a.force, b.force) and a.centre_st == b.centre_st
        assert not np.array_equal(a.force, c.force)


def test_make_load_cases_numbers_from_the_object():
    cases = make_load_cases(3, 6, (1.0, 2.0), (0.5, 1.0), np.random.default_rng(0))
    assert [c.deform_id for c in cases] == list(range(18, 24))
