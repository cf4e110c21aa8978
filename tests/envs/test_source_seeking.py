"""SourceSeeking: OTTO's POMDP (start, initial hit, hits, arrival), teams, the shared API."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from infomarl.envs import SourceSeeking
from infomarl.envs.source_seeking import grid_moves
from infomarl.plumes.otto import HitModel, otto_mean_hits


@pytest.fixture(scope="module")
def model():
    return HitModel.otto(2, lambda_over_dx=1.0, r_dt=2.0)


def test_reset_is_otto_start(model):
    env = SourceSeeking(model)
    n = 4000
    _, states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), n))
    assert np.all(np.asarray(states.positions) == 9)
    h0 = np.asarray(states.initial_hit)
    # Initial hits: each value's frequency within 4 binomial standard errors of OTTO's law.
    p = np.asarray(model.initial_hit_probs)
    freq = np.bincount(h0, minlength=model.num_hits) / n
    assert np.all(np.abs(freq - p) <= 4 * np.sqrt(p * (1 - p) / n) + 1e-9), (freq, p)
    # The source is never in the start cell, and is drawn from the initial belief: the mean
    # distance to it matches the belief's own expectation (4 standard errors).
    src = np.asarray(states.source)
    assert not np.any(np.all(src == 9, -1))
    dist = np.linalg.norm(src - 9, axis=-1)
    lp = np.exp(np.asarray(env.initial_log_beliefs))  # [H, 19, 19]
    cells = np.stack(np.meshgrid(np.arange(19), np.arange(19), indexing="ij"), -1)
    expect = np.einsum("hij,ij->h", lp, np.linalg.norm(cells - 9, axis=-1))[h0]
    assert abs(dist.mean() - expect.mean()) <= 4 * dist.std() / np.sqrt(n)


def test_hits_follow_the_poisson_model(model):
    env = SourceSeeking(model)
    _, state = env.reset(jax.random.key(1))
    state = state._replace(source=jnp.array([9, 12]))  # 3 cells from the agent after +y
    n = 20000
    step = jax.jit(jax.vmap(lambda k: env.step_env(k, state, {"agent_0": jnp.int32(3)})))
    _, new, _, dones, info = step(jax.random.split(jax.random.key(2), n))
    assert np.all(np.asarray(new.positions) == [[[9, 10]]])  # action 3 = +y
    assert not np.any(np.asarray(info["found"]))
    hits = np.asarray(new.last_hits)[:, 0]
    mu = float(otto_mean_hits(2, 1.0, 2.0, 2.0))
    p = [stats.poisson.pmf(h, mu) for h in range(3)] + [stats.poisson.sf(2, mu)]
    freq = np.bincount(hits, minlength=4) / n
    assert np.all(np.abs(freq - p) <= 4 * np.sqrt(np.multiply(p, 1 - np.asarray(p)) / n))


def test_arrival_moves_and_walls(model):
    env = SourceSeeking(model, max_steps=5)
    _, state = env.reset(jax.random.key(3))
    state = state._replace(source=jnp.array([10, 9]), positions=jnp.array([[0, 9]]))
    # Off the grid (-x from column 0): stays put.
    _, s1, r, d, info = env.step_env(jax.random.key(4), state, {"agent_0": jnp.int32(0)})
    assert s1.positions.tolist() == [[0, 9]] and not bool(d["__all__"])
    assert float(r["agent_0"]) == -1
    # The belief excludes the visited cell.
    assert float(s1.beliefs.log_probs[0, 0, 9]) == -np.inf
    s2 = state._replace(positions=jnp.array([[9, 9]]))
    _, s3, _, d, info = env.step_env(jax.random.key(5), s2, {"agent_0": jnp.int32(1)})
    assert bool(info["found"]) and bool(d["__all__"]) and int(info["arrival"]) == 1
    # The step cap ends an episode unfound.
    s4 = state._replace(step=jnp.int32(4))
    _, _, _, d, info = env.step_env(jax.random.key(6), s4, {"agent_0": jnp.int32(2)})
    assert bool(d["__all__"]) and not bool(info["found"])
    np.testing.assert_array_equal(grid_moves(3)[5], [0, 0, 1])


@pytest.mark.slow
def test_team_sharing_and_api(model):
    env = SourceSeeking(model, num_agents=2)
    obs, state = env.reset(jax.random.key(7))
    state = state._replace(source=jnp.array([0, 0]))  # not found by the moves below
    assert set(obs) == {"agent_0", "agent_1"}
    assert obs["agent_0"].shape == env.observation_space("agent_0").shape
    acts = {"agent_0": jnp.int32(0), "agent_1": jnp.int32(1)}
    _, full, _, _, info = jax.jit(lambda k, s, a: env.step_env(k, s, a))(
        jax.random.key(8), state, acts)
    lp = np.asarray(full.beliefs.log_probs)
    np.testing.assert_array_equal(lp[0], lp[1])  # complete graph: one shared belief
    assert np.all(lp[:, 8, 9] == -np.inf) and np.all(lp[:, 10, 9] == -np.inf)
    assert info["messages"].tolist() == [1, 1]
    alone = SourceSeeking(model, num_agents=2, communication="none")
    _, st, _, _, info = alone.step_env(jax.random.key(8), state, acts)
    lp = np.asarray(st.beliefs.log_probs)
    assert lp[0, 8, 9] == -np.inf and lp[0, 10, 9] > -np.inf  # agent 0 knows only its cell
    assert info["messages"].tolist() == [0, 0]
    # The automatic reset of the shared API, under jit.
    _, s2, _, d, _ = jax.jit(lambda k, s, a: env.step(k, s, a))(jax.random.key(9), state, acts)
    assert s2.step.shape == () and env.action_space("agent_0").n == 4


def test_bad_input(model):
    with pytest.raises(TypeError, match="model"):
        SourceSeeking("otto")
    with pytest.raises(ValueError, match="num_agents"):
        SourceSeeking(model, num_agents=0)
    with pytest.raises(ValueError, match="communication"):
        SourceSeeking(model, 2, communication="ring")
    with pytest.raises(ValueError, match="communication"):
        SourceSeeking(model, 2, communication=np.ones((3, 3), bool))
