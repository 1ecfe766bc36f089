"""Configuration of the ``nearest`` baseline: what is kept of each training scene, and its lookup rule.

The baseline learns nothing, so its presets only name the budget the harness asks for; they are all
the same lookup. The rule's fields (``contact_weight``, ``standardised``, ``nominal_in_pool``) were
chosen on validation scenes carved from the training scenes of the four force-generalisation splits,
never on test scenes (``python -m experiments.tune --method nearest``: of 44 rules, the one of lowest
geometric mean over the splits of the validation Chamfer x 1e3). The chosen rule, the contact centroid
weighted 8 against the force in raw units and no nominal scene in the pool, scores 0.474 / 0.191 /
0.420 / 0.409 on the random / lowest / highest / direction validation scenes (geometric mean 0.353);
the raw-units lookup (weight 1, nominal scenes pooled) scores 0.692 / 0.585 / 0.725 / 0.527 (0.627).
"""

from __future__ import annotations

import dataclasses

from ssd_jax.retrieval import FIT_TOLERANCE, FeatureRule


@dataclasses.dataclass(frozen=True)
class NearestConfig:
    """Settings of the lookup; saved beside every run."""

    preset: str = "cpu"  # the harness's budget name (every preset is the same lookup)
    seed: int = 0  # seed of the draw of each training scene's kept surface points
    surface_points: int = 10_000  # surface points kept per training scene: the metric's count
    contact_weight: float = 8.0  # the contact centroid's distance against the force's (FeatureRule)
    standardised: bool = False  # each feature over its spread over the deformed training scenes
    nominal_in_pool: bool = False  # nominal training scenes answer deformed queries too
    fit_tolerance: float = FIT_TOLERANCE  # the estimate's near-ties of fit, which the force breaks

    def __post_init__(self):
        if not isinstance(self.surface_points, int) or self.surface_points < 1:
            raise ValueError(f"NearestConfig.surface_points must be a positive integer, got {self.surface_points!r}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise ValueError(f"NearestConfig.seed must be an integer in [0, 2^32), got {self.seed!r}")
        if not self.fit_tolerance >= 0:
            raise ValueError(f"NearestConfig.fit_tolerance must be >= 0, got {self.fit_tolerance!r}")
        self.rule  # builds the rule, so that a bad weight is refused here and not at a lookup

    @property
    def rule(self) -> FeatureRule:
        """The lookup's rule (``ssd_jax.retrieval.FeatureRule``)."""
        return FeatureRule(self.contact_weight, self.standardised, self.nominal_in_pool)


PRESETS = {"paper": {}, "cpu": {}, "smoke": {"surface_points": 500}}


def preset(name: str, **overrides) -> NearestConfig:
    """The named preset's config with optional field overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown nearest preset {name!r}; choose from {', '.join(PRESETS)}")
    return dataclasses.replace(NearestConfig(preset=name), **{**PRESETS[name], **overrides})
