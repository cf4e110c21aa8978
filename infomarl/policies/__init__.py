"""Decision layers: information-driven motion heuristics, source-seeking heuristics
(infotaxis), the VM3-AC / MASAC learner and the hybrid decision layer."""

from infomarl.policies.heuristics import (
    Heuristic,
    Plan,
    cost_weight_motion,
    info_gain_motion,
    per_agent,
    planner,
    random_motion,
)
from infomarl.policies.seeking import (
    SeekingHeuristic,
    greedy,
    infotaxis,
    mean_distance,
    random_walk,
    space_aware_infotaxis,
)
from infomarl.policies.vm3ac import (
    VM3ACConfig,
    act,
    evaluate,
    make_train,
    make_trainer,
    masac_config,
    shared_latent,
)

__all__ = ["Heuristic", "Plan", "planner", "per_agent", "info_gain_motion", "cost_weight_motion",
           "random_motion",
           "VM3ACConfig", "masac_config", "make_train", "make_trainer", "act", "shared_latent",
           "evaluate", "SeekingHeuristic", "infotaxis", "space_aware_infotaxis", "greedy",
           "mean_distance", "random_walk"]


def __getattr__(name: str):
    if name in ("HybridPlumeSearch", "HybridRewardConfig"):
        import warnings

        from infomarl.policies import hybrid

        warnings.warn(f"infomarl.policies.{name} moved to infomarl.envs.{name} (the env); "
                      "the old name goes in the next release", DeprecationWarning, stacklevel=2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return getattr(hybrid, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
