"""The lookup's criterion: which training scene is nearest.

    feature_distances(query (6,), candidates (n, 6)) -> (n,) Euclidean distances of
    standardised features (force and contact centroid, ``model``).
"""

from __future__ import annotations

import numpy as np


def feature_distances(query: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """(n,) Euclidean distances between one standardised feature row and n others."""
    return np.linalg.norm(np.asarray(candidates, np.float64) - np.asarray(query, np.float64), axis=1)
