"""MatrixGame: payoffs of the three games, the continuous bins, auto-reset, spaces, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import Box, Discrete, MatrixGame
from infomarl.envs.matrix_game import payoff_matrix

CLIMBING = np.array([[11, -30, 0], [-30, 7, 6], [0, 0, 5]], np.float32)


def _play(env, a0, a1):
    key = jax.random.key(0)
    _, state = env.reset(key)
    return env.step(key, state, {"agent_0": a0, "agent_1": a1})


@pytest.mark.parametrize("a0", range(3))
@pytest.mark.parametrize("a1", range(3))
def test_climbing_payoffs_are_claus_boutilier(a0, a1):
    _, _, rewards, dones, infos = _play(MatrixGame("climbing"), a0, a1)
    assert float(rewards["agent_0"]) == float(rewards["agent_1"]) == CLIMBING[a0, a1]
    assert bool(dones["__all__"]) and bool(dones["agent_0"]) and bool(dones["agent_1"])
    assert infos["option"].tolist() == [a0, a1]
    assert bool(infos["optimal"][0]) == (a0 == a1 == 0)


def test_penalty_and_same_games():
    pen = payoff_matrix("penalty", k=-25.0)
    np.testing.assert_array_equal(pen, [[10, 0, -25], [0, 2, 0], [-25, 0, 10]])
    np.testing.assert_array_equal(payoff_matrix("same", num_options=4), np.eye(4))
    env = MatrixGame("same", num_options=4)
    assert env.action_space("agent_1") == Discrete(4)
    assert float(_play(env, 3, 3)[2]["agent_0"]) == 1.0
    assert float(_play(env, 3, 2)[2]["agent_0"]) == 0.0
    assert MatrixGame("penalty").optimal_value == 10.0


def test_observation_is_constant_and_episode_resets():
    env = MatrixGame("climbing")
    obs, state = env.reset(jax.random.key(3))
    assert env.observation_space("agent_0") == Box(-np.inf, np.inf, (1,))
    np.testing.assert_array_equal(obs["agent_0"], [1.0])
    obs2, state2, *_ = env.step(jax.random.key(1), state, {"agent_0": 1, "agent_1": 2})
    np.testing.assert_array_equal(obs2["agent_1"], [1.0])
    assert int(state2) == 0  # auto-reset: the returned state is a fresh episode's


@pytest.mark.parametrize(("a", "option"), [(-1.0, 0), (-0.34, 0), (-0.33, 1), (0.0, 1),
                                           (0.34, 2), (1.0, 2)])
def test_continuous_actions_map_to_equal_bins(a, option):
    env = MatrixGame("climbing", action_mode="continuous")
    assert env.action_space("agent_0") == Box(-1.0, 1.0, (1,))
    opts = env.options(jnp.array([[a], [a]]))
    assert opts.tolist() == [option, option]


def test_jit_and_vmap_over_a_batch():
    env = MatrixGame("climbing")
    keys = jax.random.split(jax.random.key(0), 4)
    _, states = jax.vmap(env.reset)(keys)
    acts = {"agent_0": jnp.array([0, 1, 2, 0]), "agent_1": jnp.array([0, 1, 2, 1])}
    _, _, rewards, _, _ = jax.jit(jax.vmap(env.step))(keys, states, acts)
    assert rewards["agent_0"].tolist() == [11.0, 7.0, 5.0, -30.0]


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"game": "prisoners"}, "game"), ({"game": "penalty", "k": 5.0}, "k"),
    ({"game": "same", "num_options": 1}, "num_options"),
    ({"game": "climbing", "action_mode": "mixed"}, "action_mode")])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MatrixGame(**kwargs)


def test_unknown_agent_and_missing_action():
    env = MatrixGame()
    with pytest.raises(ValueError, match="agent"):
        env.action_space("agent_7")
    _, state = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match="missing"):
        env.step(jax.random.key(0), state, {"agent_0": 0})
