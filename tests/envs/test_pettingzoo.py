"""PettingZoo adapters: from_pettingzoo on our own envs (round trip) and on mpe2, and the host
env behind the learners' batched interface (jitted, through a host callback)."""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import Box, Discrete, MatrixGame
from infomarl.envs.pettingzoo import PettingZooEnv, from_pettingzoo, to_pettingzoo


def test_round_trip_through_a_parallel_env():
    env = from_pettingzoo(to_pettingzoo(MatrixGame("climbing")))
    assert isinstance(env, PettingZooEnv)
    assert env.agents == ("agent_0", "agent_1") and env.num_agents == 2
    assert env.action_space("agent_0") == Discrete(3)
    assert env.observation_space("agent_1") == Box(-np.inf, np.inf, (1,))
    obs = env.reset(seed=0)
    assert obs["agent_0"].dtype == np.float32 and obs["agent_0"].tolist() == [1.0]
    obs, rewards, done, truncated = env.step({"agent_0": np.int64(0), "agent_1": 0})
    assert rewards == {"agent_0": 11.0, "agent_1": 11.0}
    assert done and truncated  # to_pettingzoo reports episode ends as truncations


def test_mpe2_spaces_and_steps():
    from mpe2 import simple_spread_v4 as ss  # a dev dependency: never skipped

    env = from_pettingzoo(ss.parallel_env(N=2, max_cycles=3, continuous_actions=True))
    assert env.action_space("agent_0") == Box(0.0, 1.0, (5,))
    obs = env.reset(seed=1)
    shape = env.observation_space("agent_0").shape
    assert obs["agent_0"].shape == shape
    dones = []
    for _ in range(3):  # actions outside the box are clipped, not rejected
        obs, rewards, done, truncated = env.step({a: np.full(5, 1.5) for a in env.agents})
        dones.append((done, truncated))
        assert all(np.isfinite(r) for r in rewards.values())
    assert dones == [(False, False), (False, False), (True, True)]


def test_host_env_steps_under_jit_like_a_vector_env():
    """vectorize(1) of a PettingZooEnv: reset and step run inside jit (one env); the step's
    true next observation, the reset after the episode's end, done and truncated come back."""
    from infomarl.envs.spec import vectorize

    env = from_pettingzoo(to_pettingzoo(MatrixGame("climbing")))
    vec = vectorize(env, 1)
    assert vec.host and vec.max_envs == 1
    with pytest.raises(ValueError, match="num_envs"):
        vectorize(env, 2)

    @jax.jit
    def two_steps(key):
        env_state, obs, state_vec, mask = vec.reset(key)
        first = vec.step(key, env_state, jnp.array([[0, 0]]))
        second = vec.step(key, first.env_state, jnp.array([[1, 2]]))
        return obs, first, second

    obs, first, second = two_steps(jax.random.key(0))
    assert obs.shape == (1, 2, 1) and obs.dtype == jnp.float32
    assert first.reward.tolist() == [11.0] and second.reward.tolist() == [6.0]
    assert first.done.tolist() == [True] and first.truncated.tolist() == [True]
    assert second.env_state.tolist() == [2]  # the host calls ran in order, once each


class _NotParallel:
    possible_agents = ["a"]


def test_bad_inputs():
    with pytest.raises(TypeError, match="ParallelEnv"):
        from_pettingzoo(_NotParallel())
    from pettingzoo import ParallelEnv

    class Weird(ParallelEnv):
        possible_agents = ["a"]

        def observation_space(self, agent):
            return gymnasium.spaces.Box(-1, 1, (2,))

        def action_space(self, agent):
            return gymnasium.spaces.MultiDiscrete([2, 3])

    with pytest.raises(TypeError, match="unsupported action space"):
        from_pettingzoo(Weird())
