"""Seeking heuristics: exact scores against brute force, OTTO's tie-break, teams, validation."""

import importlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs.source_seeking import SourceSeeking, grid_moves
from infomarl.inference.grid import GridBelief
from infomarl.plumes.otto import HitModel
from infomarl.tree import take

# ``infomarl.policies.seeking`` the attribute is the re-exported function; the module:
it = importlib.import_module("infomarl.policies.seeking")


@pytest.fixture(scope="module")
def model():
    return HitModel.otto(2, lambda_over_dx=1.0, r_dt=2.0)


@pytest.fixture(scope="module")
def belief(model):
    """A lopsided belief after a few hits (no symmetry left to hide errors)."""
    b = GridBelief(model.initial_log_belief()[1], (0.0, 0.0), (1.0, 1.0))
    return b.update(model, jnp.array([[9, 10], [10, 10], [10, 11]]), jnp.array([0, 2, 1]))


def _act(policy, env):
    return jax.jit(lambda key, views: policy.act(key, env, views))


def _space_aware_numpy(p, model, cell):
    """OTTO's space-aware value of moving to ``cell``, by enumeration in float64."""
    p = np.asarray(p, np.float64)
    lik = np.exp(np.asarray(model.hit_log_likelihood(jnp.asarray(cell)), np.float64))
    n = model.grid_size
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    dist = np.abs(ii - cell[0]) + np.abs(jj - cell[1])
    p_end = p[tuple(cell)]
    rest = p.copy()
    rest[tuple(cell)] = 0.0
    rest /= rest.sum()
    value = 0.0
    for h in range(model.num_hits):
        post = rest * lik[h]
        ph = post.sum()
        if ph <= 1e-12:
            continue
        post /= ph
        ok = post > 0
        ent = -np.sum(post[ok] * np.log2(post[ok]))
        value += (1 - p_end) * ph * math.log2(np.sum(post * dist) + 2 ** (ent - 1) - 0.5)
    return value


@pytest.mark.parametrize("cell", [(9, 9), (0, 4), (18, 18), (17, 0)])
def test_lone_agent_fast_paths_equal_the_general_scores(model, belief, cell):
    cell = jnp.array(cell)
    cand = it._move_cells(model, cell)
    inside = np.all((np.asarray(cell) + grid_moves(2) >= 0)
                    & (np.asarray(cell) + grid_moves(2) < 19), -1)  # off-grid moves are masked

    @jax.jit
    def scores(cell):
        cand, mask = it._move_cells(model, cell), jnp.array([True])
        return (it._eig_alone(belief, model, cell),
                jax.vmap(lambda c: it._joint_eig(belief, model, c[None], mask))(cand),
                it._space_aware_alone(belief, model, cell),
                jax.vmap(lambda c: it._space_aware_value(belief, model, c[None], mask))(cand))

    fast_eig, general_eig, fast_sa, general_sa = scores(cell)
    np.testing.assert_allclose(np.asarray(fast_eig)[inside], np.asarray(general_eig)[inside],
                               rtol=1e-4, atol=1e-6)
    exact = belief.expected_information_gain(None, model, cand)
    np.testing.assert_allclose(np.asarray(general_eig), np.asarray(exact.eig), rtol=1e-4,
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(fast_sa)[inside], np.asarray(general_sa)[inside],
                               rtol=1e-4, atol=1e-5)
    want = [_space_aware_numpy(belief.probs(), model, np.asarray(c))
            for c, ok in zip(cand, inside, strict=True) if ok]
    np.testing.assert_allclose(np.asarray(general_sa)[inside], want, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_infotaxis_minimizes_expected_entropy_with_otto_tie_break(model, belief):
    env = SourceSeeking(model)
    pol = _act(it.infotaxis(), env)
    views = env.agent_views(env.reset(jax.random.key(0))[1])
    views = views._replace(belief=GridBelief(belief.log_probs[None], (0.0, 0.0), (1.0, 1.0)))
    a = int(pol(jax.random.key(1), views)[0])
    cand = it._move_cells(model, jnp.array([9, 9]))
    eig = np.asarray(belief.expected_information_gain(None, model, cand).eig)
    assert a == int(np.argmax(eig))
    # At the start the belief is symmetric: all four moves tie; OTTO takes the first (-x).
    _, state = env.reset(jax.random.key(2))
    assert int(pol(jax.random.key(3), env.agent_views(state))[0]) == 0
    sai = _act(it.space_aware_infotaxis(), env)
    assert int(sai(jax.random.key(3), env.agent_views(state))[0]) == 0


def test_team_chooses_jointly(model):
    env = SourceSeeking(model, num_agents=2)
    _, state = env.reset(jax.random.key(4))
    views = env.agent_views(state)
    acts = np.asarray(_act(it.infotaxis(), env)(jax.random.key(5), views))
    assert acts[0] != acts[1]  # same start cell: the second agent does not follow the first
    # Agent 1's move maximizes the joint EIG given agent 0's announced cell.
    b0 = take(views.belief, 0)
    moves = grid_moves(2)
    first = np.array([9, 9]) + moves[acts[0]]
    sets = jnp.asarray(np.stack([np.stack([first, np.array([9, 9]) + m]) for m in moves]))
    joint = np.asarray(b0.expected_information_gain(None, model, sets, joint=True).eig)
    assert joint[acts[1]] >= joint.max() - 1e-5
    assert it.announcement_messages(env.adjacency) == 1
    assert it.announcement_messages(np.eye(3, dtype=bool)) == 0


@pytest.mark.slow
def test_random_walk_and_greedy_stay_on_the_grid(model):
    env = SourceSeeking(model)
    _, state = env.reset(jax.random.key(6))
    state = state._replace(positions=jnp.array([[0, 18]]))
    views = env.agent_views(state)
    keys = jax.random.split(jax.random.key(7), 200)
    walk = _act(it.random_walk(), env)
    acts = np.asarray(jax.vmap(lambda k: walk(k, views))(keys))[:, 0]
    assert set(acts.tolist()) == {1, 2}  # +x and -y only, from the corner (0, 18)
    for name in ("greedy", "mean_distance"):
        a = int(_act(it.make_seeking_policy(name), env)(jax.random.key(0), views)[0])
        assert a in (1, 2)


def test_bad_input(model):
    with pytest.raises(ValueError, match="policy"):
        it.make_seeking_policy("levy")
    env = SourceSeeking(model)
    views = env.agent_views(env.reset(jax.random.key(0))[1])
    with pytest.raises(TypeError, match="SourceSeeking"):
        it.infotaxis().act(jax.random.key(0), "env", views)
