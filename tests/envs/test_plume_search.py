"""PlumeSearch: the functional API, communication modes, batching, PettingZoo, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from infomarl.envs import MOVES, MatrixGame, PlumeSearch
from infomarl.envs.pettingzoo import to_pettingzoo
from infomarl.plumes import SourceParams
from infomarl.plumes.scenarios import default_scenario, get_scenario

SCENARIO = default_scenario()


def small_env(**kwargs):
    args = {"num_agents": 3, "max_steps": 6, "num_particles": 64} | kwargs
    return PlumeSearch(SCENARIO, args.pop("num_agents"), args.pop("max_steps"), **args)


def west(env):
    return {a: jnp.int32(5) for a in env.agents}  # MOVES[5] = (-1, 0)


@pytest.mark.slow
def test_reset_and_spaces():
    env = small_env()
    obs, state = env.reset(jax.random.key(0))
    assert env.agents == ("agent_0", "agent_1", "agent_2") and env.num_agents == 3
    for agent in env.agents:
        assert obs[agent].shape == (env.obs_size,) and obs[agent].dtype == jnp.float32
        assert bool(jnp.all(jnp.isfinite(obs[agent])))
    assert state.positions.shape == (3, 2)
    assert state.filters.belief.log_weights.shape == (3, 64)
    assert env.action_space("agent_0").n == len(MOVES) == 9
    with pytest.raises(ValueError, match="agent"):
        env.action_space("agent_9")


@pytest.mark.slow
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
    # The reward is each agent's information gain, and the first readings rule something out.
    np.testing.assert_array_equal([rewards[a] for a in env.agents], infos["information_gain"])
    assert float(np.sum(infos["information_gain"])) > 0
    assert infos["estimate_error"].shape == (3,)


@pytest.mark.parametrize(("mode", "counts", "messages"),
                         [("none", [1, 1, 1], [0, 0, 0]), ("full", [3, 3, 3], [2, 2, 2])])
@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


def test_pettingzoo_reset_can_fix_the_release():
    env = small_env(max_steps=8)
    pz = to_pettingzoo(env)
    source = SourceParams(30.0, 50.0, 0.5)
    obs, _ = pz.reset(seed=1, options={"source": source})
    np.testing.assert_allclose(np.asarray(pz.state().source.stack()), [30.0, 50.0, 0.5])
    # The same seed without the option draws the release from the prior.
    pz.reset(seed=1)
    assert not np.allclose(np.asarray(pz.state().source.stack()), [30.0, 50.0, 0.5])
    with pytest.raises(ValueError, match="source"):
        to_pettingzoo(MatrixGame("climbing")).reset(seed=0, options={"source": source})


def test_views_carry_nothing_derived_from_the_source():
    env = small_env(belief_updates=False)
    _, state = env.reset(jax.random.key(0), SourceParams(30.0, 50.0, 0.5))
    _, state, *_ = env.step_env(jax.random.key(1), state, west(env))
    other = state._replace(source=SourceParams(*(jnp.asarray(v, jnp.float32)
                                                 for v in (70.0, 20.0, -0.5))))
    views, views_other = env.agent_views(state), env.agent_views(other)
    for u, v in zip(jax.tree.leaves(views), jax.tree.leaves(views_other), strict=True):
        np.testing.assert_array_equal(u, v)
    obs, obs_other = env.get_obs(state), env.get_obs(other)
    for agent in env.agents:
        np.testing.assert_array_equal(obs[agent], obs_other[agent])
    assert views.position.shape == (3, 2) and views.teammate_position.shape == (3, 3, 2)
    one = views.agent(1)
    np.testing.assert_array_equal(one.position, views.position[1])
    assert one.belief.log_weights.shape == (64,)


def test_teammates_are_known_only_through_messages():
    env = small_env(communication="none", belief_updates=False)
    _, state = env.reset(jax.random.key(0))
    start = state.positions
    for k in range(3):
        _, state, *_ = env.step_env(jax.random.key(k), state, west(env))
    views = env.agent_views(state)
    # Agent 0 still "sees" teammates where they were deployed, 3 steps old; itself, now.
    np.testing.assert_allclose(views.teammate_position[0, 1:], start[1:])
    np.testing.assert_array_equal(views.teammate_age[0], [0, 3, 3])
    np.testing.assert_allclose(views.teammate_position[0, 0], state.positions[0])


def test_views_of_another_envs_state_raise():
    _, state = small_env(num_agents=2).reset(jax.random.key(0))
    with pytest.raises(ValueError, match="2 beliefs"):
        small_env(num_agents=3).agent_views(state)
    with pytest.raises(TypeError, match="PlumeSearchState"):
        small_env().agent_views({"positions": 1})


@pytest.mark.slow
def test_step_controls_transmit_and_active():
    env = small_env()
    _, state = env.reset(jax.random.key(0))
    transmit = jnp.array([True, False, True])
    active = jnp.array([True, True, False])
    _, new, rewards, _, infos = env.step_env(jax.random.key(1), state, west(env),
                                             transmit=transmit, active=active)
    # Agent 2 is down: it does not move, sense or receive; agent 1 senses but is silent.
    np.testing.assert_allclose(new.positions[2], state.positions[2])
    np.testing.assert_array_equal(new.sensed, [1, 1, 0])
    np.testing.assert_array_equal(new.filters.log.count, [1 + 0, 1 + 1, 0])
    np.testing.assert_array_equal(infos["measurement_messages"], [1, 0, 0])
    assert float(rewards["agent_2"]) == 0.0
    with pytest.raises(ValueError, match="transmit"):
        env.step_env(jax.random.key(1), state, west(env), transmit=jnp.ones(2, bool))


@pytest.mark.parametrize("start", ["upwind", "crosswind"])
def test_start_layouts(start):
    env = small_env(start=start)
    pos = np.asarray(env.initial_positions(jax.random.key(0)))
    if start == "upwind":  # wind towards +x: the upwind edge is x = 0
        np.testing.assert_allclose(pos[:, 0], 5.0, atol=1e-4)
    else:
        np.testing.assert_allclose(pos[:, 1], 5.0, atol=1e-4)


@pytest.mark.slow
def test_sparse_scenario_readings_are_mostly_background():
    named = get_scenario("sparse")
    env = PlumeSearch(named.scenario, 5, 60, num_particles=16, belief_updates=False,
                      start=named.start, max_speed=named.max_speed)
    _, state = env.reset(jax.random.key(0), SourceParams(200.0, 250.0, 0.0))

    def body(state, k):
        k_act, k_step = jax.random.split(k)
        acts = jax.random.randint(k_act, (5,), 0, len(MOVES))
        _, state, _, _, info = env.step_env(k_step, state, dict(zip(env.agents, acts,
                                                                     strict=True)))
        return state, info["above_background"]

    _, above = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.key(1), 60))
                       )(state)
    # 300 readings of a random team starting upwind: the plume is far downwind, so only
    # noise excursions above 3 sd count (P = 0.13 % each): far below half.
    assert float(jnp.mean(above)) < 0.05
    with pytest.raises(ValueError, match="scenario"):
        get_scenario("dense")


@pytest.mark.slow  # compiles a team of filters and a puff world: about a minute on 2 cores
def test_a_puff_world_drives_the_readings():
    from infomarl.plumes import GaussianSensor, IntermittentSensor, PuffPlume, Scenario

    world = PuffPlume()
    robust = Scenario(SCENARIO.plume, IntermittentSensor(GaussianSensor(1e-3, relative=0.1)),
                      SCENARIO.prior)
    env = PlumeSearch(robust, 3, 6, num_particles=32, world=world, step_seconds=2.0,
                      world_spin_up_s=30.0)
    # the instrument reads the world: the robust model is the agents' belief, not the hardware
    assert env.world_sensor == robust.sensor.base
    key = jax.random.key(4)
    _, state = env.reset(key)
    assert int(state.world.steps) == 300  # 30 s of 0.1 s steps
    _, new, *_ = env.step_env(key, state, west(env))
    assert int(new.world.steps) == 320  # one step = 2 s
    # each agent's reading is the instrument's at the world's instantaneous concentration
    # where it now is (the step's noise key, the env's first split)
    key_noise = jax.random.split(key, 3)[0]
    conc = world.concentration(new.world, new.positions)
    expected = env.world_sensor.sample(key_noise, conc)
    np.testing.assert_allclose(new.last_measurement, expected, rtol=1e-6)
    # the true source stays the world's: the views carry nothing of it
    assert new.world.source == new.source
    # without a world the state carries none
    assert small_env().reset(key)[1].world is None


def test_bad_world_arguments_raise():
    from infomarl.plumes import PuffPlume

    with pytest.raises(TypeError, match="`world`"):
        small_env(world="puff")
    with pytest.raises(TypeError, match="`world_sensor`"):
        small_env(world=PuffPlume(), world_sensor="gaussian")
    with pytest.raises(ValueError, match="`step_seconds`"):
        small_env(world=PuffPlume(), step_seconds=0.15)
    with pytest.raises(ValueError, match="`world_spin_up_s`"):
        small_env(world=PuffPlume(), world_spin_up_s=-1.0)
