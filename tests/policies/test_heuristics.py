"""Motion heuristics: valid, deterministic actions from agent views, coordination by messages."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import MOVES, PlumeSearch
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes import SourceParams
from infomarl.plumes.scenarios import default_scenario
from infomarl.policies import cost_weight_motion, info_gain_motion, random_motion
from infomarl.policies.heuristics import Plan, check_plan, null_position, per_agent, planner
from infomarl.tree import take

SCENARIO = default_scenario()


def env_and_state(start, num_particles=256):
    env = PlumeSearch(SCENARIO, len(start), 10, num_particles=num_particles,
                      start=jnp.asarray(start, jnp.float32))
    _, state = env.reset(jax.random.key(0), SourceParams(30.0, 50.0, 0.5))
    return env, state


@pytest.mark.parametrize("policy", [info_gain_motion(), cost_weight_motion(), random_motion()],
                         ids=lambda p: p.name)
@pytest.mark.slow
def test_actions_are_valid_and_deterministic(policy):
    env, state = env_and_state([[80.0, 50.0], [60.0, 20.0]])
    act = jax.jit(lambda k, s: policy.act(k, env.agent_views(s)))
    a = act(jax.random.key(1), state)
    assert a.shape == (2,) and a.dtype == jnp.int32
    np.testing.assert_array_equal(a, act(jax.random.key(1), state))
    # act is the plan's actions (the shorthand, compiled or not).
    plan = policy.plan(jax.random.key(1), env.agent_views(state))
    np.testing.assert_array_equal(a, plan.actions)


@pytest.mark.slow
def test_a_prohibitive_cost_keeps_the_info_agent_still():
    env, state = env_and_state([[80.0, 50.0]])
    a = info_gain_motion(cost_weight=1e6).act(jax.random.key(0), env.agent_views(state))
    assert int(a[0]) == 0


@pytest.mark.slow
def test_info_heuristic_heads_for_where_the_belief_says_the_plume_is():
    # The belief: a source certainly at (30, 50). An agent at (60, 60), downwind (wind +x)
    # and 10 m crosswind of the plume's axis, should move towards the axis (south), not away.
    env, state = env_and_state([[60.0, 60.0]])
    n = 256
    belief = ParticleBelief(SourceParams(jnp.full(n, 30.0), jnp.full(n, 50.0) +
                                         jax.random.normal(jax.random.key(3), (n,)) * 2.0,
                                         jnp.full(n, 0.5)), jnp.zeros(n))
    state = state._replace(filters=state.filters._replace(
        belief=take(belief, None)))
    a = int(info_gain_motion(horizon=5.0).act(jax.random.key(0), env.agent_views(state))[0])
    assert MOVES[a][1] < 0, f"moved {MOVES[a]}"


def test_cost_heuristic_heads_for_the_estimate():
    env, state = env_and_state([[90.0, 90.0]])
    belief = ParticleBelief(SourceParams(jnp.full(8, 10.0), jnp.full(8, 10.0), jnp.zeros(8)),
                            jnp.zeros(8))
    state = state._replace(filters=state.filters._replace(
        belief=take(belief, None)))
    a = int(cost_weight_motion().act(jax.random.key(0), env.agent_views(state))[0])
    np.testing.assert_allclose(MOVES[a], [-np.sqrt(0.5), -np.sqrt(0.5)], atol=1e-6)


def test_random_motion_is_roughly_uniform():
    env, state = env_and_state([[50.0, 50.0]])
    acts = jax.vmap(lambda k: random_motion().act(k, env.agent_views(state))[0])(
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


# -- coordination travels over the graph ------------------------------------------------------
START3 = [[80.0, 50.0], [80.0, 50.0], [80.0, 52.0]]  # close: alone they chase the same data
PLAN = jax.jit(lambda key, views: info_gain_motion().plan(key, views))


def stepped_state(**kwargs):
    """A 3-agent team at its start, planning on its prior beliefs (the filters are not run:
    announcements and their accounting do not depend on them, and the test stays cheap)."""
    env = PlumeSearch(SCENARIO, 3, 10, num_particles=256, start=jnp.asarray(START3),
                      belief_updates=False, **kwargs)
    _, state = env.reset(jax.random.key(0), SourceParams(30.0, 50.0, 0.5))
    return env, state


def step_with_plan(env, state, plan):
    step = jax.jit(lambda k, s, a, t: env.step_env(k, s, a, targets=t))
    return step(jax.random.key(3), state, {a: plan.actions[i] for i, a in enumerate(env.agents)},
                plan.targets)


def alone(views):
    """The views with every teammate's announcement lost: each agent plans alone."""
    return views._replace(links=jnp.eye(views.num_agents, dtype=bool))


@pytest.fixture(scope="module")
def full_team():
    return stepped_state()


@pytest.mark.slow
def test_with_full_links_agents_coordinate_and_announcements_are_messages(full_team):
    env, state = full_team
    views = env.agent_views(state)
    assert bool(jnp.all(views.links))  # full communication, no loss
    plan = PLAN(jax.random.key(2), views)
    solo = PLAN(jax.random.key(2), alone(views))
    # Agent 0 has nobody before it: the same choice either way; the later agents hear the
    # earlier targets and (on this seed) choose differently from planning alone.
    assert int(plan.actions[0]) == int(solo.actions[0])
    assert not np.array_equal(plan.actions, solo.actions)
    _, new, _, _, infos = step_with_plan(env, state, plan)
    np.testing.assert_array_equal(infos["announcements"], [2, 2, 2])  # one per link
    np.testing.assert_array_equal(infos["measurement_messages"], [2, 2, 2])
    np.testing.assert_array_equal(infos["messages"] - state.messages, [4, 4, 4])
    np.testing.assert_allclose(new.heard_target[1, 0], plan.targets[0])  # heard what 0 said


@pytest.mark.parametrize("kwargs", [{"communication": "none"}, {"message_loss": 1.0}],
                         ids=["no-communication", "all-messages-lost"])
@pytest.mark.slow
def test_without_delivered_messages_agents_plan_alone(kwargs):
    env, state = stepped_state(**kwargs)
    views = env.agent_views(state)
    np.testing.assert_array_equal(views.links, np.eye(3, dtype=bool))
    plan = PLAN(jax.random.key(2), views)
    solo = PLAN(jax.random.key(2), alone(views))
    np.testing.assert_array_equal(plan.actions, solo.actions)
    _, new, _, _, infos = step_with_plan(env, state, plan)
    # Lost messages still cost their transmission; with no links nothing is sent.
    sent = 0 if kwargs.get("communication") == "none" else 2
    np.testing.assert_array_equal(infos["announcements"], [sent] * 3)
    np.testing.assert_array_equal(new.heard_target, state.heard_target)  # nothing arrived


def test_a_null_slot_carries_no_information():
    # The slot of an unheard teammate: the joint EIG of {null, c} equals the EIG of {c}
    # exactly for a discrete sensor (the exact sum over outcomes: the null outcome has the
    # same probability under every particle, so it factors out).
    from infomarl.inference.information import expected_information_gain
    from infomarl.plumes import Scenario, ThresholdSensor

    scenario = Scenario(SCENARIO.plume, ThresholdSensor(1e-3), SCENARIO.prior)
    belief = ParticleBelief.from_prior(jax.random.key(4), scenario, 512)
    cand = jnp.array([[60.0, 50.0], [80.0, 30.0]])
    null = null_position(scenario)
    single = expected_information_gain(jax.random.key(5), belief, scenario, cand[:, None],
                                       joint=True).eig
    paired = expected_information_gain(
        jax.random.key(5), belief, scenario,
        jnp.stack([jnp.broadcast_to(null, (2, 2)), cand], axis=1), joint=True).eig
    assert float(single.min()) > 0.05  # the candidates are informative
    np.testing.assert_allclose(paired, single, rtol=1e-5)


def test_user_planners_plug_in_and_are_checked(full_team):
    env, state = full_team
    views = env.agent_views(state)
    west = planner("west", lambda key, v: jnp.full((v.num_agents,), 5, jnp.int32))
    np.testing.assert_array_equal(west.act(jax.random.key(0), views), [5, 5, 5])
    # A per-agent planner, vmapped over the agent axis of the views.
    towards_estimate = per_agent("mean", lambda key, v: jnp.int32(
        jnp.argmin(jnp.linalg.norm(v.position + jnp.asarray(MOVES) * v.max_speed
                                   - v.belief.mean()[:2], axis=-1))))
    team = cost_weight_motion(cost_weight=0.0).act(jax.random.key(0), views)
    np.testing.assert_array_equal(towards_estimate.act(jax.random.key(0), views), team)
    with pytest.raises(ValueError, match="shape"):
        check_plan(jnp.zeros(2, jnp.int32), 3)
    with pytest.raises(TypeError, match="dtype"):
        check_plan(jnp.zeros(3), 3)
    with pytest.raises(ValueError, match="targets"):
        check_plan(Plan(jnp.zeros(3, jnp.int32), jnp.zeros((3, 3))), 3)
    with pytest.raises(TypeError, match="Plan"):
        check_plan([0, 0, 0], 3)
