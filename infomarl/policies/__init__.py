"""Decision layers: information-driven motion heuristics (and, later, learners)."""

from infomarl.policies.heuristics import (
    Heuristic,
    cost_weight_motion,
    info_gain_motion,
    random_motion,
)

__all__ = ["Heuristic", "info_gain_motion", "cost_weight_motion", "random_motion"]
