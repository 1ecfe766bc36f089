"""Configuration of the ``nearest`` baseline: what is kept of each training scene.

The baseline learns nothing, so its presets only name the budget the harness
asks for; they are all the same lookup.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class NearestConfig:
    """Settings of the lookup; saved beside every run."""

    preset: str = "cpu"  # the harness's budget name (every preset is the same lookup)
    seed: int = 0  # seed of the draw of each training scene's kept surface points
    surface_points: int = 10_000  # surface points kept per training scene: the metric's count

    def __post_init__(self):
        if not isinstance(self.surface_points, int) or self.surface_points < 1:
            raise ValueError(f"NearestConfig.surface_points must be a positive integer, got {self.surface_points!r}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise ValueError(f"NearestConfig.seed must be an integer in [0, 2^32), got {self.seed!r}")


PRESETS = {"paper": {}, "cpu": {}, "smoke": {"surface_points": 500}}


def preset(name: str, **overrides) -> NearestConfig:
    """The named preset's config with optional field overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown nearest preset {name!r}; choose from {', '.join(PRESETS)}")
    return dataclasses.replace(NearestConfig(preset=name), **{**PRESETS[name], **overrides})
