"""Train/test splits of a dataset, named after the paper's experiments (DESIGN.md, "Splits").

``make(name, dataset, **options) -> Split(train, test)``; every split is a pure
function of the dataset and its options, deterministic for a seed:

    known        train = test = everything (Table I)
    random       test = ``num_withheld`` forces per object chosen by ``seed``
    lowest       test = the ``num_withheld`` smallest ||u|| per object
    highest      test = the ``num_withheld`` largest ||u|| per object
    direction    train = forces with u_y >= 0, test = forces with u_y < 0
    no_deformed  test = every deformation of object ``target``
    k_deformed   as no_deformed, but ``k`` deformations of ``target``
                 (chosen by ``seed``) stay in train

Nominal shapes are always in train (``known`` also tests them). Scenes keep
the dataset's order. One more split is no table of the paper and not in
``NAMES``: ``without_target`` (train = test = every scene of the objects
other than ``target``), the base run an adaptation to ``target`` starts from.

``validation(name, train, **options) -> Split(train, validation)`` carves
validation scenes out of a split's *training* set by the split's own rule, so
that settings are chosen without looking at test scenes: ``highest`` holds
out each object's next-highest forces, ``lowest`` the next-lowest, ``random``
another draw, ``direction`` the training forces with the smallest u_y,
``no_deformed``/``k_deformed`` the deformations of another target object, and
``known`` (whose test set is its training set) a random draw. Forces are ranked by magnitude in float64, ties broken
by deformation id; random choices draw from deformations sorted by id.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable

import numpy as np

from ssd_jax.data.scene import DataError, Dataset, Scene

DEFAULT_NUM_WITHHELD = 5
DEFAULT_TARGET = 2


@dataclasses.dataclass(frozen=True)
class Split:
    """A training set and the test set held out from it."""

    train: Dataset
    test: Dataset


def _by_keys(dataset: Dataset, test_keys: set) -> Split:
    """Split with the scenes whose key is in ``test_keys`` as test, the rest as train."""
    return Split(
        train=dataset.select(lambda s: s.key not in test_keys),
        test=dataset.select(lambda s: s.key in test_keys),
    )


def _check_count(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise DataError(f"split option '{name}' must be an int >= {minimum}, got {value!r}")
    return int(value)


def _deformed_by_id(dataset: Dataset, object_id: int) -> list[Scene]:
    return sorted(dataset.deformed(object_id), key=lambda s: s.deform_id)


def _withheld_per_object(
    dataset: Dataset, num_withheld: int, choose: Callable[[list[Scene]], list[Scene]]
) -> Split:
    """Test = ``choose(deformations of the object)`` for each object; errors if too few forces."""
    num_withheld = _check_count("num_withheld", num_withheld, 1)
    test_keys = set()
    for object_id in dataset.object_ids:
        deformed = _deformed_by_id(dataset, object_id)
        if len(deformed) < num_withheld:
            raise DataError(
                f"object {object_id} has {len(deformed)} deformations, fewer than the "
                f"{num_withheld} to withhold (option num_withheld)"
            )
        test_keys.update(s.key for s in choose(deformed))
    return _by_keys(dataset, test_keys)


def _force_magnitude(scene: Scene) -> float:
    return float(np.linalg.norm(scene.force.astype(np.float64)))


def known(dataset: Dataset) -> Split:
    """Train and test are both the whole dataset (Table I)."""
    return Split(train=dataset, test=dataset)


def random(dataset: Dataset, num_withheld: int = DEFAULT_NUM_WITHHELD, seed: int = 0) -> Split:
    """Withholds ``num_withheld`` forces per object, drawn without replacement by ``seed``."""
    rng = np.random.default_rng(_check_count("seed", seed, 0))

    def choose(deformed: list[Scene]) -> list[Scene]:
        picked = rng.choice(len(deformed), size=num_withheld, replace=False)
        return [deformed[i] for i in picked]

    return _withheld_per_object(dataset, num_withheld, choose)


def lowest(dataset: Dataset, num_withheld: int = DEFAULT_NUM_WITHHELD) -> Split:
    """Withholds the ``num_withheld`` smallest-magnitude forces of each object."""
    return _withheld_per_object(
        dataset, num_withheld, lambda d: sorted(d, key=_force_magnitude)[:num_withheld]
    )


def highest(dataset: Dataset, num_withheld: int = DEFAULT_NUM_WITHHELD) -> Split:
    """Withholds the ``num_withheld`` largest-magnitude forces of each object."""
    return _withheld_per_object(
        dataset, num_withheld, lambda d: sorted(d, key=_force_magnitude)[len(d) - num_withheld :]
    )


def direction(dataset: Dataset) -> Split:
    """Train: nominal shapes and forces with u_y >= 0; test: forces with u_y < 0."""
    return _by_keys(dataset, {s.key for s in dataset.deformed() if s.force[1] < 0})


def _target_deformations(dataset: Dataset, target) -> list[Scene]:
    if isinstance(target, bool) or not isinstance(target, (int, np.integer)):
        raise DataError(f"split option 'target' must be an object id (int), got {target!r}")
    if target not in dataset.object_ids:
        raise DataError(
            f"unknown target object {target}; the dataset has objects {list(dataset.object_ids)}"
        )
    deformed = _deformed_by_id(dataset, int(target))
    if not deformed:
        raise DataError(f"target object {target} has no deformations to test")
    return deformed


def no_deformed(dataset: Dataset, target: int = DEFAULT_TARGET) -> Split:
    """Test: every deformation of ``target``; train: the rest (its nominal shape included)."""
    return _by_keys(dataset, {s.key for s in _target_deformations(dataset, target)})


def k_deformed(dataset: Dataset, k: int, target: int = DEFAULT_TARGET, seed: int = 0) -> Split:
    """As ``no_deformed``, but ``k`` deformations of ``target`` (drawn by ``seed``) train."""
    deformed = _target_deformations(dataset, target)
    k = _check_count("k", k, 0)
    if k >= len(deformed):
        raise DataError(
            f"k = {k} must be smaller than the {len(deformed)} deformations of target object "
            f"{target}, so that some are left to test"
        )
    rng = np.random.default_rng(_check_count("seed", seed, 0))
    kept = set(rng.choice(len(deformed), size=k, replace=False).tolist())
    return _by_keys(dataset, {s.key for i, s in enumerate(deformed) if i not in kept})


def without_target(dataset: Dataset, target: int = DEFAULT_TARGET) -> Split:
    """Train = test = every scene of the objects other than ``target`` (an adaptation's base run)."""
    _target_deformations(dataset, target)
    others = Dataset(tuple(s for s in dataset if s.object_id != target))
    return Split(train=others, test=others)


_SPLITS: dict[str, Callable[..., Split]] = {
    "known": known,
    "random": random,
    "lowest": lowest,
    "highest": highest,
    "direction": direction,
    "no_deformed": no_deformed,
    "k_deformed": k_deformed,
}
NAMES = tuple(_SPLITS)
_SPLITS["without_target"] = without_target  # not a table of the paper: left out of NAMES


def _direction_validation(train: Dataset, num_withheld: int) -> Split:
    """Each object's ``num_withheld`` training forces with the smallest u_y."""
    return _withheld_per_object(
        train, num_withheld, lambda d: sorted(d, key=lambda s: (float(s.force[1]), s.deform_id))[:num_withheld])


def validation_target(train: Dataset, target: int) -> int:
    """The object whose deformations validate a no_deformed/k_deformed split: the next object id
    after ``target`` (cyclically) that has deformations in ``train``."""
    candidates = [o for o in train.object_ids if o != target and train.deformed(o)]
    if not candidates:
        raise DataError(f"no object besides target {target} has deformations to validate on")
    later = [o for o in candidates if o > target]
    return later[0] if later else candidates[0]


def validation(name: str, train: Dataset, **options) -> Split:
    """Validation scenes carved out of split ``name``'s training set ``train`` by the split's rule.

    ``options`` are the split's own (as given to ``make``); ``num_withheld``
    (default DEFAULT_NUM_WITHHELD) also sizes the ``direction`` and ``known``
    validation sets. Returns Split(train=what is left to train on,
    test=the validation scenes).
    """
    count = options.get("num_withheld", DEFAULT_NUM_WITHHELD)
    if name in ("random", "known"):
        split = random(train, count, options.get("seed", 0) + 1)
    elif name == "lowest":
        split = lowest(train, count)
    elif name == "highest":
        split = highest(train, count)
    elif name == "direction":
        split = _direction_validation(train, count)
    elif name in ("no_deformed", "k_deformed"):
        other = validation_target(train, options.get("target", DEFAULT_TARGET))
        split = (no_deformed(train, other) if name == "no_deformed"
                 else k_deformed(train, options["k"], other, options.get("seed", 0)))
    else:
        raise DataError(f"unknown split {name!r}; valid splits: {', '.join(NAMES)}")
    if not split.test.scenes:
        raise DataError(f"split {name!r}: the validation set is empty for this training set")
    return split


def make(name: str, dataset: Dataset, **options) -> Split:
    """The split ``name`` of ``dataset``; DataError for unknown names, options or impossible ones.

    Options per split: random (num_withheld, seed), lowest/highest
    (num_withheld), no_deformed (target), k_deformed (k, target, seed).
    """
    if name not in _SPLITS:
        raise DataError(f"unknown split {name!r}; valid splits: {', '.join(_SPLITS)}")
    split_fn = _SPLITS[name]
    parameters = list(inspect.signature(split_fn).parameters.values())[1:]
    accepted = [p.name for p in parameters]
    unexpected = sorted(set(options) - set(accepted))
    if unexpected:
        allowed = ", ".join(accepted) if accepted else "none"
        raise DataError(f"split {name!r}: unexpected option(s) {unexpected}; it accepts: {allowed}")
    missing = [p.name for p in parameters if p.default is p.empty and p.name not in options]
    if missing:
        raise DataError(f"split {name!r} needs option(s): {', '.join(missing)}")
    split = split_fn(dataset, **options)
    if not split.test.scenes:
        raise DataError(f"split {name!r} leaves the test set empty for this dataset")
    return split
