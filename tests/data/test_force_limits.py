"""A dataset force that is not finite or larger than 1e6 N is refused at load, in the native .npz and in a
VIRDO pickle, naming the file and the scene: it would otherwise pass and stop training with NaN.
"""

from __future__ import annotations

import math
import pickle
import re

import numpy as np
import pytest
import torch

from ssd_jax.data import DataError, load, save
from ssd_jax.data.scene import MAX_FORCE_NEWTONS
from tests.helpers import make_dataset


def rewrite_force(source, target, scene: int, force) -> object:
    """A copy of an .npz dataset with scene ``scene``'s force replaced."""
    with np.load(source) as archive:
        entries = {key: archive[key] for key in archive.files}
    entries[f"scene{scene}/force"] = np.asarray(force, np.float32)
    np.savez_compressed(target, **entries)
    return target


@pytest.fixture
def npz_file(tmp_path):
    """Scene 1 is object 0, deformation 0 (make_dataset orders nominal first)."""
    dataset = make_dataset(num_objects=1, num_deformations=2)
    assert dataset.scenes[1].key == (0, 0)
    return save(dataset, tmp_path / "valid.npz")


def assert_refused(path, message: str) -> None:
    before = path.read_bytes()
    with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: {message}"):
        load(path)
    assert path.read_bytes() == before


def test_npz_force_of_3e38_is_refused_naming_the_scene(npz_file, tmp_path):
    path = rewrite_force(npz_file, tmp_path / "huge.npz", 1, [3e38, 0, 0])
    assert_refused(path, re.escape("object 0, deformation 0: field 'force' is (3e+38, 0, 0), |force| 3e+38 N, "
                                   "more than 1e+06 N"))


def test_npz_nan_force_is_refused_naming_the_scene(npz_file, tmp_path):
    path = rewrite_force(npz_file, tmp_path / "nan.npz", 1, [np.nan, 1, 0])
    assert_refused(path, re.escape("object 0, deformation 0: field 'force' holds 1 NaN/inf value(s)"))


def test_npz_force_whose_components_are_each_below_1e6_but_whose_magnitude_is_above_is_refused(npz_file, tmp_path):
    path = rewrite_force(npz_file, tmp_path / "diagonal.npz", 2, [7e5, 7e5, 7e5])
    magnitude = math.sqrt(3) * 7e5
    assert magnitude > MAX_FORCE_NEWTONS
    assert_refused(path, re.escape(f"object 0, deformation 1: field 'force' is (7e+05, 7e+05, 7e+05), "
                                   f"|force| {magnitude:.4g} N"))


def test_npz_force_of_1e5_loads(npz_file, tmp_path):
    path = rewrite_force(npz_file, tmp_path / "large.npz", 1, [1e5, 0, 0])
    assert load(path).scene(0, 0).force.tolist() == [1e5, 0, 0]


def virdo_scene(rng, reaction=None) -> dict:
    gt = np.zeros((1, 20, 1))
    gt[0, 10:, 0] = 0.1
    scene = {"coords": torch.from_numpy(rng.uniform(-1, 1, (1, 20, 3))), "gt": torch.from_numpy(gt),
             "normals": torch.from_numpy(rng.normal(size=(1, 20, 3))), "scale": 0.25}
    if reaction is not None:
        scene["contact"] = torch.from_numpy(rng.uniform(-1, 1, (1, 4, 3)))
        scene["reaction"] = torch.tensor([reaction], dtype=torch.float64)
    return scene


def virdo_file(path, reaction):
    rng = np.random.default_rng(0)
    objects = {0: {"nominal": virdo_scene(rng), 7: virdo_scene(rng, reaction)}}
    with open(path, "wb") as stream:
        pickle.dump({"train": objects, "test": objects}, stream, protocol=4)
    return path


def test_pickle_reaction_of_3e38_is_refused_naming_the_scene(tmp_path):
    path = virdo_file(tmp_path / "huge.pickle", [3e38, 0.0, 0.0])
    assert_refused(path, re.escape("train, object 0, deformation 7: field 'force' is (3e+38, 0, 0), |force| 3e+38 N, "
                                   "more than 1e+06 N"))


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e39], ids=["nan", "inf", "beyond float32"])
def test_pickle_non_finite_reaction_is_refused_naming_the_scene(tmp_path, bad):
    path = virdo_file(tmp_path / "bad.pickle", [bad, 0.0, 0.0])
    assert_refused(path, re.escape("train, object 0, deformation 7: field 'force' holds 1 NaN/inf value(s)"))


def test_pickle_reaction_of_2_n_loads(tmp_path):
    dataset = load(virdo_file(tmp_path / "fine.pickle", [2.0, 0.0, -1.0]))
    assert dataset.scene(0, 7).force.tolist() == [2.0, 0.0, -1.0]
