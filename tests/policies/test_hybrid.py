"""policies.hybrid: the decision rules (thresholds, rates, constants, stacking) and their bad
input; the env they drive is tested in tests/envs/test_hybrid.py."""

import jax
import numpy as np
import pytest

from infomarl.envs.hybrid import OBS_SIZE
from infomarl.policies.hybrid import (
    COMMUNICATE,
    FOLLOW,
    HOLD,
    OBS_FEATURES,
    QUIET,
    ConstantRule,
    RandomRule,
    ThresholdRule,
    stack_rules,
)


def test_threshold_rules_pick_the_first_condition_that_holds():
    obs = np.zeros((4, OBS_SIZE), np.float32)
    sd, team = OBS_FEATURES.index("log_sd"), OBS_FEATURES.index("team_log_sd")
    alive = OBS_FEATURES.index("alive")
    obs[:, alive] = 1.0
    obs[:, sd] = [1.0, -0.3, -0.3, -1.5]   # 10 m, 0.5 m, 0.5 m, 0.03 m
    obs[:, team] = [1.4, 1.4, -1.0, 1.4]   # teammates lost, lost, fine, lost
    obs[3, alive] = 0.0                    # the last agent is down
    rule = ThresholdRule([([("log_sd", "<", 0.0), ("team_log_sd", ">", 1.0)], COMMUNICATE),
                          ("log_sd", "<", 0.0, HOLD)], default=FOLLOW)
    np.testing.assert_array_equal(rule(jax.random.key(0), obs),
                                  [FOLLOW, COMMUNICATE, HOLD, QUIET])
    # "random" is a fresh uniform draw: talking at rate 0.3 (binomial s.e. 0.007 over 4000).
    talk = ThresholdRule([("random", "<", 0.3, COMMUNICATE)])
    obs[3, alive] = 1.0
    draws = jax.vmap(lambda k: talk(k, obs))(jax.random.split(jax.random.key(1), 1000))
    assert abs(float(np.mean(np.asarray(draws) == COMMUNICATE)) - 0.3) < 0.03
    np.testing.assert_array_equal(ConstantRule(HOLD)(jax.random.key(0), obs), [HOLD] * 4)
    uniform = jax.vmap(lambda k: RandomRule()(k, obs))(jax.random.split(jax.random.key(2), 500))
    np.testing.assert_allclose(np.bincount(np.ravel(uniform), minlength=4) / uniform.size,
                               0.25, atol=0.03)  # s.e. 0.0097 over 2000 draws
    stacked = stack_rules([ThresholdRule([("log_sd", "<", t, HOLD)]) for t in (0.0, -1.0)])
    got = jax.vmap(lambda r: r(jax.random.key(0), obs))(stacked)
    np.testing.assert_array_equal(got, [[FOLLOW, HOLD, HOLD, HOLD],
                                        [FOLLOW, FOLLOW, FOLLOW, HOLD]])


def test_rule_bad_input():
    with pytest.raises(ValueError, match="unknown feature"):
        ThresholdRule([("wind", ">", 0.0, FOLLOW)])
    with pytest.raises(ValueError, match="comparison"):
        ThresholdRule([("log_sd", ">=", 0.0, FOLLOW)])
    with pytest.raises(ValueError, match="decision"):
        ThresholdRule([("log_sd", ">", 0.0, 7)])
    with pytest.raises(ValueError, match="finite"):
        ThresholdRule([("log_sd", ">", float("nan"), HOLD)])
    with pytest.raises(ValueError, match="condition"):
        ThresholdRule([("log_sd", ">")])
    with pytest.raises(ValueError, match="decision"):
        ConstantRule(4)
    with pytest.raises(ValueError, match="probs"):
        RandomRule((1.0, -1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="one kind"):
        stack_rules([ThresholdRule([]), ThresholdRule([("log_sd", "<", 0.0, HOLD)])])
    with pytest.raises(ValueError, match="empty"):
        stack_rules([])
