"""Decision layers: information-driven motion heuristics and the VM3-AC / MASAC learner."""

from infomarl.policies.heuristics import (
    Heuristic,
    cost_weight_motion,
    info_gain_motion,
    random_motion,
)
from infomarl.policies.infotaxis import (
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

__all__ = ["Heuristic", "info_gain_motion", "cost_weight_motion", "random_motion",
           "VM3ACConfig", "masac_config", "make_train", "make_trainer", "act", "shared_latent",
           "evaluate", "SeekingHeuristic", "infotaxis", "space_aware_infotaxis", "greedy",
           "mean_distance", "random_walk"]
