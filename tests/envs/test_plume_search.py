"""PlumeSearch: the functional API, communication modes, batching, PettingZoo, bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from infomarl.envs import MOVES, PlumeSearch
from infomarl.envs.pettingzoo import to_pettingzoo
from infomarl.experiments.demo import default_scenario

SCENARIO = default_scenario()


def small_env(**kwargs):
    args = {"num_agents": 3, "max_steps": 6, "num_particles": 64} | kwargs
    return PlumeSearch(SCENARIO, args.pop("num_agents"), args.pop("max_steps"), **args)


def west(env):
    return {a: jnp.int32(5) for a in env.agents}  # MOVES[5] = (-1, 0)


def test_reset_and_spaces():
    env = small_env()
    obs, state = env.reset(jax.random.key(0))
    assert env.agents == ("agent_0", "agent_1", "agent_2") and env.num_agents == 3
    for agent in env.agents:
        assert obs[agent].shape == (env.obs_size,) and obs[agent].dtype == jnp.float32
        assert env.observation_space(agent).contains(obs[agent])
    assert state.positions.shape == (3, 2)
    assert state.filters.belief.log_weights.shape == (3, 64)
    assert env.action_space("agent_0").n == len(MOVES) == 9
    with pytest.raises(ValueError, match="agent"):
        env.action_space("agent_9")


def test_step_moves_senses_and_updates_beliefs():
    env = small_env(max_steps=10)
    obs, state = env.reset(jax.random.key(0))
    step = jax.jit(lambda k, s, a: env.step(k, s, a))
    obs2, state2, rewards, dones, infos = step(jax.random.key(1), state, west(env))
    np.testing.assert_allclose(state2.positions[:, 0], state.positions[:, 0] - env.max_speed,
                               rtol=1e-6)
    np.testing.assert_allclose(infos["distance"], env.max_speed, rtol=1e-6)
    # Full communication: each agent assimilated all 3 measurements and forwarded 2.
    np.testing.assert_array_equal(state2.filters.log.count, [3, 3, 3])
    np.testing.assert_array_equal(infos["messages"], [2, 2, 2])
    assert set(rewards) == set(env.agents) and not bool(dones["__all__"])
    assert all(float(r) >= 0 for r in rewards.values())
    assert infos["estimate_error"].shape == (3,)


@pytest.mark.parametrize(("mode", "counts", "messages"),
                         [("none", [1, 1, 1], [0, 0, 0]), ("full", [3, 3, 3], [2, 2, 2])])
def test_communication_modes(mode, counts, messages):
    env = small_env(communication=mode)
    _, state = env.reset(jax.random.key(0))
    _, state, _, _, infos = env.step(jax.random.key(1), state, west(env))
    np.testing.assert_array_equal(state.filters.log.count, counts)
    np.testing.assert_array_equal(infos["messages"], messages)


def test_range_communication_follows_distance():
    start = jnp.array([[10.0, 10.0], [15.0, 10.0], [90.0, 90.0]])
    env = small_env(communication="range", comm_range=10.0, start=start)
    adj = env.adjacency(jax.random.key(0), start)
    np.testing.assert_array_equal(adj, [[1, 1, 0], [1, 1, 0], [0, 0, 1]])
    lossy = small_env(communication="full", message_loss=1.0)
    np.testing.assert_array_equal(lossy.adjacency(jax.random.key(0), start), np.eye(3))


def test_edges_clamp_positions():
    env = small_env(start=jnp.array([[0.5, 50.0], [50.0, 99.5], [50, 50]]))
    _, state = env.reset(jax.random.key(0))
    acts = {"agent_0": jnp.int32(5), "agent_1": jnp.int32(3), "agent_2": jnp.int32(0)}
    _, state, *_ = env.step(jax.random.key(1), state, acts)
    np.testing.assert_allclose(state.positions, [[0.0, 50.0], [50.0, 100.0], [50.0, 50.0]],
                               atol=1e-5)


def test_automatic_reset_at_max_steps():
    env = small_env(max_steps=2, belief_updates=False)
    _, state = env.reset(jax.random.key(0))
    _, state, _, dones, _ = env.step(jax.random.key(1), state, west(env))
    assert not bool(dones["__all__"]) and int(state.step) == 1
    _, state, _, dones, _ = env.step(jax.random.key(2), state, west(env))
    assert bool(dones["__all__"]) and int(state.step) == 0


def test_vmap_over_a_batch_of_envs_and_continuous_actions():
    env = small_env(action_mode="continuous", num_particles=32)
    keys = jax.random.split(jax.random.key(0), 4)
    obs, states = jax.vmap(env.reset)(keys)
    acts = {a: jnp.tile(jnp.array([0.5, -0.5]), (4, 1)) for a in env.agents}
    step = jax.jit(jax.vmap(lambda k, s, a: env.step(k, s, a)))
    obs, states2, rewards, dones, infos = step(keys, states, acts)
    assert states2.positions.shape == (4, 3, 2)
    np.testing.assert_allclose(states2.positions - states.positions,
                               np.broadcast_to([1.0, -1.0], (4, 3, 2)), atol=1e-5)
    # Each environment draws its own source.
    assert len(np.unique(np.asarray(states.source.x))) == 4


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="communication"):
        small_env(communication="radio")
    with pytest.raises(ValueError, match="num_agents"):
        small_env(num_agents=0)
    with pytest.raises(ValueError, match="max_steps"):
        small_env(max_steps=0)
    with pytest.raises(ValueError, match="action_mode"):
        small_env(action_mode="joystick")
    with pytest.raises(ValueError, match="start"):
        small_env(start=jnp.zeros((2, 2)))
    with pytest.raises(TypeError, match="scenario"):
        PlumeSearch("scenario", 2, 5)


def test_bad_actions_raise():
    env = small_env()
    _, state = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match="missing"):
        env.step(jax.random.key(1), state, {"agent_0": jnp.int32(0)})
    bad = west(env) | {"agent_1": jnp.int32(12)}
    with pytest.raises(ValueError, match="agent_1"):
        env.step(jax.random.key(1), state, bad)
    # Under jit the check runs inside the program (equinox.error_if).
    with pytest.raises(Exception, match="outside"):
        jax.block_until_ready(jax.jit(lambda s, a: env.step(jax.random.key(1), s, a))(state, bad))
    assert isinstance(eqx, object)


def test_pettingzoo_api_and_multi_step_determinism():
    env = small_env(max_steps=8)
    parallel_api_test(to_pettingzoo(env), num_cycles=20)

    def rollout(seed):
        pz = to_pettingzoo(env)
        obs, _ = pz.reset(seed=seed)
        trace = [np.concatenate([obs[a] for a in pz.agents])]
        rng = np.random.default_rng(0)
        while pz.agents:
            acts = {a: int(rng.integers(9)) for a in pz.agents}
            obs, rewards, terms, truncs, infos = pz.step(acts)
            trace.append(np.concatenate([obs[a] for a in obs]))
            trace.append(np.array([rewards[a] for a in rewards]))
        return trace

    a, b, c = rollout(3), rollout(3), rollout(4)
    assert len(a) == 1 + 2 * 8
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)
    assert not all(np.array_equal(u, v) for u, v in zip(a, c, strict=True))
    pz = to_pettingzoo(env)
    pz.reset(seed=0)
    with pytest.raises(ValueError, match="outside"):
        pz.step({a: 42 for a in pz.agents})
