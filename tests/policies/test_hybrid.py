"""HybridPlumeSearch: decisions, message-driven sharing, reward terms, accounting, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import PlumeSearch
from infomarl.plumes import SourceParams
from infomarl.plumes.scenarios import default_scenario
from infomarl.policies.heuristics import cost_weight_motion
from infomarl.policies.hybrid import (
    COMMUNICATE,
    FOLLOW,
    HOLD,
    QUIET,
    HybridPlumeSearch,
    HybridRewardConfig,
    normalized_entropy,
)

SOURCE = SourceParams(30.0, 50.0, 0.5)
START = jnp.array([[80.0, 40.0], [80.0, 50.0], [80.0, 60.0]])


def make_env(communication="full", comm_range=30.0, start=START, **kwargs):
    # The cost heuristic moves the agents (cheap to compile); FOLLOW's motion is the same
    # code path for any heuristic.
    base = PlumeSearch(default_scenario(), 3, 10, num_particles=64, start=start,
                       communication=communication, comm_range=comm_range)
    return HybridPlumeSearch(base, cost_weight_motion(), macro_steps=5, **kwargs)


ENV = make_env()
MACRO = jax.jit(lambda k, s, d: ENV.macro_step(k, s, d))
LOW = jax.jit(lambda k, b, d: ENV.low_level_step(k, b, d))


def reset(env=ENV):
    return env.reset(jax.random.key(0), SOURCE)


@pytest.mark.slow
def test_spaces_and_observations():
    obs, state = reset()
    assert ENV.action_space("agent_0").n == 4 and ENV.num_macro_steps == 2
    for agent in ENV.agents:
        assert obs[agent].shape == (ENV.obs_size,) and obs[agent].dtype == jnp.float32
        assert ENV.observation_space(agent).contains(obs[agent])
    np.testing.assert_allclose(obs["agent_0"][0], 1.0, atol=0.05)  # h = 1 at the prior
    np.testing.assert_array_equal(obs["agent_0"][-4:], 0.0)  # no decision yet


@pytest.mark.slow
def test_quiet_moves_senses_and_sends_nothing():
    _, state = reset()
    decisions = jnp.array([QUIET, COMMUNICATE, COMMUNICATE])
    new, reward, infos, _ = MACRO(jax.random.key(1), state, decisions)
    b0, b1 = state.base, new.base
    np.testing.assert_allclose(b1.positions[0], b0.positions[0])
    assert int(b1.sensed[0]) == 0 and int(b1.messages[0]) == 0
    assert int(b1.filters.log.count[0]) == 0  # nothing sensed, nothing received
    assert float(infos["energy"][0]) == 0.0 and float(infos["exposure"][0]) == 0.0
    # The talkers heard each other, not the quiet agent: 5 own + 5 of the other talker.
    np.testing.assert_array_equal(b1.filters.log.count[1:], [10, 10])


def test_without_communicate_no_filter_receives_a_teammates_measurement():
    _, state = reset()
    for decisions in ([FOLLOW] * 3, [HOLD, FOLLOW, HOLD]):
        new, *_ = MACRO(jax.random.key(2), state, jnp.array(decisions))
        np.testing.assert_array_equal(new.base.filters.log.count, new.base.sensed)
        np.testing.assert_array_equal(new.base.messages, 0)
        np.testing.assert_array_equal(new.base.heard_target, state.base.heard_target)


@pytest.mark.slow
def test_communicate_without_neighbours_in_range_sends_nothing():
    far = jnp.array([[5.0, 5.0], [50.0, 95.0], [95.0, 5.0]])
    env = make_env(communication="range", comm_range=10.0, start=far)
    _, state = reset(env)
    new, *_ = jax.jit(lambda k, s, d: env.macro_step(k, s, d))(
        jax.random.key(3), state, jnp.full(3, COMMUNICATE))
    np.testing.assert_array_equal(new.base.messages, 0)
    np.testing.assert_array_equal(new.base.filters.log.count, [5, 5, 5])


@pytest.mark.slow
def test_macro_step_accounting_equals_the_sums_of_the_base_steps():
    _, state = reset()
    decisions = jnp.array([COMMUNICATE, FOLLOW, HOLD])
    key = jax.random.key(4)
    new, reward, infos, trace = MACRO(key, state, decisions)
    base, gains, sent = state.base, [], []
    for k in jax.random.split(key, ENV.macro_steps):  # the same keys, one low step at a time
        base, low = LOW(k, base, decisions)
        gains.append(low["information_gain"])
        sent.append(low["measurement_messages"] + low["announcements"])
    np.testing.assert_allclose(infos["information_gain"], np.sum(gains, 0), rtol=1e-5)
    np.testing.assert_array_equal(infos["messages"], np.sum(sent, 0))
    np.testing.assert_allclose(infos["distance"], base.distance, rtol=1e-6)
    np.testing.assert_array_equal(infos["sensed"], [5, 5, 5])
    # Only agent 0 talks: 2 links x 5 measurements = 10 messages (the cost heuristic
    # announces no targets; the information heuristic would add 10 announcements).
    np.testing.assert_array_equal(infos["messages"], [10, 0, 0])
    # Energy and exposure from the documented unit costs (hand computation).
    cfg = ENV.reward
    d = np.asarray(base.distance)
    energy = cfg.move_energy * d + cfg.sense_energy * 5 + cfg.transmit_energy * np.array(
        [10, 0, 0])
    exposure = cfg.move_exposure * d + cfg.transmit_exposure * np.array([10, 0, 0])
    np.testing.assert_allclose(infos["energy"], energy, rtol=1e-5)
    np.testing.assert_allclose(infos["exposure"], exposure, rtol=1e-5)
    assert d[2] == 0.0 and d[0] > 0  # HOLD stays
    assert trace["estimate_error"].shape == (5, 3)


H_PRIOR = 0.5 * np.sum(np.log(2 * np.pi * np.e * np.array([100 ** 2 / 12] * 2 + [1.0])))
H_FLOOR = 0.5 * np.sum(np.log(2 * np.pi * np.e * np.array([1.0, 1.0, 0.05 ** 2])))


def _normalized_entropy(filters):
    # h from the belief covariance: the prior is uniform on the 100 m box with log-rate sd 1;
    # the floor is 1 m (confident_sd) and 5 % of the log-rate sd.
    covs = jax.vmap(lambda b: b.cov())(filters.belief)
    return np.asarray(normalized_entropy(covs, H_PRIOR, H_FLOOR))


@pytest.mark.parametrize("gain", ["filter", pytest.param("entropy", marks=pytest.mark.slow)])
def test_reward_terms_against_a_hand_computation(gain):
    env = ENV if gain == "filter" else make_env(reward=HybridRewardConfig(gain=gain))
    macro = MACRO if gain == "filter" else jax.jit(lambda k, s, d: env.macro_step(k, s, d))
    _, state = reset(env)
    decisions = jnp.array([COMMUNICATE, COMMUNICATE, FOLLOW])
    new, reward, infos, _ = macro(jax.random.key(5), state, decisions)
    cfg = env.reward
    h, h_new = _normalized_entropy(state.base.filters), _normalized_entropy(new.base.filters)
    # "entropy": the drop of the clipped Gaussian entropy (nats); "filter": the filter's KLs.
    measured = ((h - h_new) * (H_PRIOR - H_FLOOR) if gain == "entropy"
                else np.asarray(infos["information_gain"]))
    assert np.all(measured > 0.1)  # the first 5 readings inform every agent
    np.testing.assert_allclose(new.gain, measured, rtol=1e-4, atol=1e-5)
    truth = np.array([30.0, 50.0])
    means = np.asarray(jax.vmap(lambda b: b.mean())(new.base.filters.belief))[:, :2]
    error = np.linalg.norm(means - truth, axis=-1)
    expected = (h * cfg.information * measured - cfg.error * error
                - (1 - h) * (cfg.energy * np.asarray(infos["energy"])
                             + cfg.exposure * np.asarray(infos["exposure"])))
    np.testing.assert_allclose(infos["estimate_error"], error, rtol=1e-4)
    np.testing.assert_allclose(reward, expected, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_the_constant_schedule_weighs_every_term_fully():
    cfg = HybridRewardConfig(schedule="constant")
    decisions = jnp.array([COMMUNICATE, COMMUNICATE, FOLLOW])
    const = make_env(reward=cfg)
    _, s2 = reset(const)
    _, r2, inf2, _ = jax.jit(lambda k, s, d: const.macro_step(k, s, d))(
        jax.random.key(5), s2, decisions)
    np.testing.assert_allclose(
        r2, np.asarray(inf2["information_gain"]) - cfg.error * np.asarray(
            inf2["estimate_error"]) - np.asarray(inf2["energy"]) - np.asarray(inf2["exposure"]),
        rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_episode_ends_after_max_steps_and_resets():
    obs, state = reset()
    step = jax.jit(lambda k, s, a: ENV.step(k, s, a))
    acts = {a: jnp.int32(FOLLOW) for a in ENV.agents}
    _, state, _, dones, _ = step(jax.random.key(6), state, acts)
    assert not bool(dones["__all__"]) and int(state.base.step) == 5
    _, state, _, dones, infos = step(jax.random.key(7), state, acts)
    assert bool(dones["__all__"]) and int(state.base.step) == 0  # automatic reset
    np.testing.assert_array_equal(infos["steps"], 10)


def test_bad_input():
    base = PlumeSearch(default_scenario(), 2, 10, num_particles=16)
    with pytest.raises(ValueError, match="macro_steps"):
        HybridPlumeSearch(base, macro_steps=0)
    with pytest.raises(ValueError, match="multiple"):
        HybridPlumeSearch(base, macro_steps=3)
    with pytest.raises(ValueError, match="belief"):
        HybridPlumeSearch(PlumeSearch(default_scenario(), 2, 10, belief_updates=False))
    with pytest.raises(TypeError, match="PlumeSearch"):
        HybridPlumeSearch("plume")
    with pytest.raises(ValueError, match="transmit_energy"):
        HybridRewardConfig(transmit_energy=-1.0)
    with pytest.raises(ValueError, match="schedule"):
        HybridRewardConfig(schedule="linear")
    with pytest.raises(ValueError, match="gain"):
        HybridRewardConfig(gain="kl")
    env = HybridPlumeSearch(base, macro_steps=5)
    _, state = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match="decisions"):
        env.step(jax.random.key(1), state, {"agent_0": jnp.int32(4), "agent_1": jnp.int32(0)})
    with pytest.raises(TypeError, match="integers"):
        env.step(jax.random.key(1), state, {"agent_0": 0.5, "agent_1": 0.0})
