"""One API-conformance test over every env the learners and planners run on.

Each env must speak the JAX functional multi-agent API (JaxMARL's): ``reset(key) -> (obs,
state)`` with one observation per agent inside its space, ``step(key, state, actions) ->
(obs, state, rewards, dones, infos)`` with rewards per agent, ``dones["__all__"]``, array
infos, automatic reset, and ``vmap`` over keys.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import MatrixGame, PlumeSearch, SourceSeeking
from infomarl.envs.hybrid import HybridPlumeSearch
from infomarl.plumes.otto import HitModel
from infomarl.plumes.scenarios import default_scenario
from infomarl.policies.heuristics import cost_weight_motion


def _jaxmarl_mpe():
    import jaxmarl

    return jaxmarl.make("MPE_simple_spread_v3", max_steps=3)


ENVS = {
    "plume_search": lambda: PlumeSearch(default_scenario(), 2, 3, num_particles=16,
                                        belief_updates=False),  # filters: tested elsewhere
    "matrix_game": lambda: MatrixGame("penalty"),
    "source_seeking": lambda: SourceSeeking(HitModel.otto(2, 1.0, 2.0), 2, max_steps=3),
    "hybrid": lambda: HybridPlumeSearch(
        PlumeSearch(default_scenario(), 2, 2, num_particles=16), cost_weight_motion(),
        macro_steps=1),
    "jaxmarl_mpe": _jaxmarl_mpe,
}


def _sample_actions(env, key):
    keys = jax.random.split(key, env.num_agents)
    return {a: env.action_space(a).sample(k) for a, k in zip(env.agents, keys, strict=True)}


# The matrix game keeps the conformance check in the quick set; the others compile a whole
# env step (filters, planners, MPE) and run with the slow set.
QUICK = ("matrix_game",)


@pytest.mark.parametrize("name", [n if n in QUICK else pytest.param(n, marks=pytest.mark.slow)
                                  for n in ENVS])
def test_functional_multi_agent_api(name):
    env = ENVS[name]()
    agents = tuple(env.agents)
    assert len(agents) == env.num_agents >= 1
    obs, state = env.reset(jax.random.key(0))
    for a in agents:
        space = env.observation_space(a)
        assert obs[a].shape == space.shape, (a, obs[a].shape, space.shape)
        assert bool(jnp.all(jnp.isfinite(obs[a])))
    step = jax.jit(lambda k, s, a: env.step(k, s, a))
    done_seen = False
    for t in range(4):  # past every env's episode length here: the reset path runs too
        obs, state, rewards, dones, infos = step(jax.random.key(t + 1), state,
                                                 _sample_actions(env, jax.random.key(t)))
        assert set(agents) <= set(rewards) and set(agents) <= set(dones)
        assert "__all__" in dones and jnp.shape(dones["__all__"]) == ()
        assert all(bool(jnp.isfinite(rewards[a])) for a in agents)
        for a in agents:
            assert obs[a].shape == env.observation_space(a).shape
        done_seen |= bool(dones["__all__"])
    assert done_seen
    # A batch of environments is one vmap.
    obs_b, _ = jax.vmap(env.reset)(jax.random.split(jax.random.key(9), 3))
    assert all(obs_b[a].shape == (3, *env.observation_space(a).shape) for a in agents)
    np.testing.assert_array_equal(np.isfinite(np.asarray(obs_b[agents[0]])), True)
