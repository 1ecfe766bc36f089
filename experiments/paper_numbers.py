"""The published numbers of the SSD paper (Section V), to print beside ours.

Chamfer distances are x 1e3 on normalised coordinates, mean and standard
deviation over the test scenes. Every number is kept as the paper prints it
(a string, so that "0.7640" keeps its last digit); ``value`` turns one into a
float. ``None`` marks a cell the paper leaves empty or reports as impossible
(VIRDO in *No deformed*: "unable to produce a watertight mesh for evaluation").
"""

from __future__ import annotations

METHOD_NAMES = {"nearest": "Nearest scene", "virdo": "VIRDO", "ssd": "SSD"}  # ours only: nearest

# Table I: shape reconstruction with known deformations (split `known`).
TABLE_I = {
    "virdo": {"nominal": ("0.7505", "0.5751"), "deformed": ("0.7640", "0.5890")},
    "ssd": {"nominal": ("0.2035", "0.05293"), "deformed": ("0.4940", "0.2868")},
}

# Table II: force generalisation, one column per split.
TABLE_II_SPLITS = ("random", "lowest", "highest", "direction")
TABLE_II = {
    "virdo": {
        "random": ("300.5", "111.80"),
        "lowest": ("0.972", "0.69"),
        "highest": ("375.8", "82.10"),
        "direction": ("362.1", "80.42"),
    },
    "ssd": {
        "random": ("0.872", "0.34"),
        "lowest": ("0.579", "0.40"),
        "highest": ("1.993", "1.21"),
        "direction": ("5.895", "3.00"),
    },
}

# Section V-D text: *No deformed* (k = 0) on target object 2, mean CD only.
NO_DEFORMED = {"virdo": None, "ssd": "5.883"}
NO_DEFORMED_VIRDO_NOTE = "no watertight mesh"

# Table III: k deformed samples of target object 2 in training, mean CD only.
TABLE_III_KS = (1, 2, 3, 4)
TABLE_III = {"ssd": {1: "4.75", 2: "0.521", 3: "0.429", 4: "0.383"}, "virdo": {}}
PAPER_TARGET_OBJECT = 2

# Table IV: model parameters, training time (hours), rendering time (seconds)
# per reconstruction (the paper: a laptop with an NVIDIA A2000 GPU).
TABLE_IV = {
    "virdo": {"params": "52.6M", "train_hours": "8.779", "render_seconds": "5.0"},
    "ssd": {"params": "1.0M", "train_hours": "0.450", "render_seconds": "0.2"},
}


def value(number: str) -> float:
    """A paper number as a float ('52.6M' → 52.6e6)."""
    return float(number[:-1]) * 1e6 if number.endswith("M") else float(number)


def table_i(method: str, group: str) -> tuple[str, str] | None:
    """The paper's (mean, std) for a Table I cell, None if absent."""
    return TABLE_I.get(method, {}).get(group)


def table_iv(method: str) -> dict:
    """The paper's Table IV row of a method ('—' cells for a method the paper does not have)."""
    return TABLE_IV.get(method, {"params": "—", "train_hours": "—", "render_seconds": "—"})


def table_ii(method: str, split: str) -> tuple[str, str] | None:
    """The paper's (mean, std) for a Table II cell, None if absent."""
    return TABLE_II.get(method, {}).get(split)


def object_gen(method: str, k: int) -> str | None:
    """The paper's mean CD for *No deformed* (k = 0) or *k deformed*, None if absent."""
    if k == 0:
        return NO_DEFORMED.get(method)
    return TABLE_III.get(method, {}).get(k)
