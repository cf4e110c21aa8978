"""Motion heuristics: valid, deterministic actions with the intended preferences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import MOVES, PlumeSearch
from infomarl.experiments.demo import default_scenario
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes import SourceParams
from infomarl.policies import cost_weight_motion, info_gain_motion, random_motion

SCENARIO = default_scenario()


def env_and_state(start, num_particles=256):
    env = PlumeSearch(SCENARIO, len(start), 10, num_particles=num_particles,
                      start=jnp.asarray(start, jnp.float32))
    _, state = env.reset(jax.random.key(0), SourceParams(30.0, 50.0, 0.5))
    return env, state


@pytest.mark.parametrize("policy", [info_gain_motion(), cost_weight_motion(), random_motion()],
                         ids=lambda p: p.name)
def test_actions_are_valid_and_deterministic(policy):
    env, state = env_and_state([[80.0, 50.0], [60.0, 20.0]])
    act = jax.jit(lambda k, s: policy.act(k, env, s))
    a = act(jax.random.key(1), state)
    assert a.shape == (2,) and a.dtype == jnp.int32
    assert bool(jnp.all((a >= 0) & (a < len(MOVES))))
    np.testing.assert_array_equal(a, act(jax.random.key(1), state))


def test_a_prohibitive_cost_keeps_the_info_agent_still():
    env, state = env_and_state([[80.0, 50.0]])
    a = info_gain_motion(cost_weight=1e6).act(jax.random.key(0), env, state)
    assert int(a[0]) == 0


def test_info_heuristic_heads_for_where_the_belief_says_the_plume_is():
    # The belief: a source certainly at (30, 50). An agent at (60, 60), downwind (wind +x)
    # and 10 m crosswind of the plume's axis, should move towards the axis (south), not away.
    env, state = env_and_state([[60.0, 60.0]])
    n = 256
    belief = ParticleBelief(SourceParams(jnp.full(n, 30.0), jnp.full(n, 50.0) +
                                         jax.random.normal(jax.random.key(3), (n,)) * 2.0,
                                         jnp.full(n, 0.5)), jnp.zeros(n))
    state = state._replace(filters=state.filters._replace(
        belief=jax.tree.map(lambda v: v[None], belief)))
    a = int(info_gain_motion(horizon=5.0).act(jax.random.key(0), env, state)[0])
    assert MOVES[a][1] < 0, f"moved {MOVES[a]}"


def test_cost_heuristic_heads_for_the_estimate():
    env, state = env_and_state([[90.0, 90.0]])
    belief = ParticleBelief(SourceParams(jnp.full(8, 10.0), jnp.full(8, 10.0), jnp.zeros(8)),
                            jnp.zeros(8))
    state = state._replace(filters=state.filters._replace(
        belief=jax.tree.map(lambda v: v[None], belief)))
    a = int(cost_weight_motion().act(jax.random.key(0), env, state)[0])
    np.testing.assert_allclose(MOVES[a], [-np.sqrt(0.5), -np.sqrt(0.5)], atol=1e-6)


def test_random_motion_is_roughly_uniform():
    env, state = env_and_state([[50.0, 50.0]])
    acts = jax.vmap(lambda k: random_motion().act(k, env, state)[0])(
        jax.random.split(jax.random.key(0), 9000))
    counts = np.bincount(np.asarray(acts), minlength=9)
    # Each count ~ Binomial(9000, 1/9): mean 1000, s.d. 31.4; 5 s.d. = 157.
    assert np.all(np.abs(counts - 1000) < 157)


def test_bad_heuristic_arguments():
    with pytest.raises(ValueError, match="cost_weight"):
        info_gain_motion(cost_weight=-1.0)
    with pytest.raises(ValueError, match="horizon"):
        info_gain_motion(horizon=0.0)
    with pytest.raises(ValueError, match="cost_weight"):
        cost_weight_motion(cost_weight=np.nan)
