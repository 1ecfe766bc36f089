"""The lookup's features: a scene is described by its reaction force and its contact centroid.

    features(force (3,), contact (C, 3)) -> (6,) [force, mean of the contact points]
    Standardisation: each of the six features minus its mean over the deformed
    training scenes, over its standard deviation there (1 where that is 0).
"""

from __future__ import annotations

import dataclasses

import numpy as np


def features(force: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """(6,) float64: the force (3,) and the centroid of the (C, 3) contact points (C >= 1)."""
    contact = np.asarray(contact, np.float64)
    if contact.ndim != 2 or contact.shape[1] != 3 or len(contact) == 0:
        raise ValueError(f"contact points must be a non-empty (C, 3) array, got {contact.shape}")
    return np.concatenate([np.asarray(force, np.float64).reshape(3), contact.mean(axis=0)])


@dataclasses.dataclass(frozen=True)
class Standardiser:
    """Per-feature mean and scale over the training scenes."""

    mean: np.ndarray  # (6,)
    scale: np.ndarray  # (6,), > 0

    @classmethod
    def fit(cls, rows: np.ndarray) -> "Standardiser":
        """From (n, 6) training features; a constant feature gets scale 1."""
        rows = np.asarray(rows, np.float64).reshape(-1, 6)
        if len(rows) == 0:
            return cls(np.zeros(6), np.ones(6))
        std = rows.std(axis=0)
        return cls(rows.mean(axis=0), np.where(std > 0, std, 1.0))

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        return (np.asarray(rows, np.float64) - self.mean) / self.scale
