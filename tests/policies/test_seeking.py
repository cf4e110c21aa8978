"""Seeking heuristics: choices against brute-force scores, OTTO's tie-break, teams, the
planner shape, validation."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs.source_seeking import SeekingView, SourceSeeking, grid_moves
from infomarl.inference.grid import GridBelief
from infomarl.plumes.otto import HitModel
from infomarl.policies import seeking as it
from infomarl.policies.heuristics import Plan
from infomarl.tree import take


@pytest.fixture(scope="module")
def model():
    return HitModel.otto(2, lambda_over_dx=1.0, r_dt=2.0)


@pytest.fixture(scope="module")
def belief(model):
    """A lopsided belief after a few hits (no symmetry left to hide errors)."""
    b = GridBelief(model.initial_log_belief()[1], (0.0, 0.0), (1.0, 1.0))
    return b.update(model, jnp.array([[9, 10], [10, 10], [10, 11]]), jnp.array([0, 2, 1]))


def _act(policy):
    return jax.jit(policy.act)


def _move_cells(cell):
    return np.clip(np.asarray(cell) + grid_moves(2), 0, 18)


def _lone_views(env, belief, cell):
    views = env.agent_views(env.reset(jax.random.key(0))[1])
    return views._replace(belief=GridBelief(belief.log_probs[None], (0.0, 0.0), (1.0, 1.0)),
                          position=jnp.asarray(cell, jnp.int32)[None])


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
@pytest.mark.parametrize("name", ["infotaxis", "space_aware_infotaxis"])
def test_a_lone_agent_takes_the_best_move_on_either_path(model, belief, cell, name):
    """A lone agent's move is the best by the brute-force score (the exact EIG of
    ``GridBelief``, or OTTO's space-aware value enumerated in float64), whether its views'
    model is a constant (the precomputed lone-agent matrices) or traced (the general joint
    scores). Ties within the planner's relative 1e-5 may pick either of the tied moves."""
    env = SourceSeeking(model)
    views = _lone_views(env, belief, cell)
    policy = it.make_seeking_policy(name)
    fast = int(jax.jit(lambda key: policy.act(key, views))(jax.random.key(0))[0])
    general = int(_act(policy)(jax.random.key(0), views)[0])  # the model traced
    inside = np.all((np.asarray(cell) + grid_moves(2) >= 0)
                    & (np.asarray(cell) + grid_moves(2) < 19), -1)  # off-grid moves excluded
    cand = _move_cells(cell)
    if name == "infotaxis":
        score = np.asarray(belief.expected_information_gain(None, model, jnp.asarray(cand)).eig)
    else:
        score = -np.array([_space_aware_numpy(belief.probs(), model, c) for c in cand])
    score = np.where(inside, score, -np.inf)
    tol = 1e-4 * max(abs(score.max()), 1.0)
    for a in (fast, general):
        assert inside[a] and score[a] >= score.max() - tol, (a, score)


@pytest.mark.slow
def test_infotaxis_minimizes_expected_entropy_with_otto_tie_break(model, belief):
    env = SourceSeeking(model)
    pol = _act(it.infotaxis())
    views = _lone_views(env, belief, (9, 9))
    a = int(pol(jax.random.key(1), views)[0])
    eig = np.asarray(belief.expected_information_gain(None, model,
                                                      jnp.asarray(_move_cells((9, 9)))).eig)
    assert a == int(np.argmax(eig))
    # At the start the belief is symmetric: all four moves tie; OTTO takes the first (-x).
    _, state = env.reset(jax.random.key(2))
    assert int(pol(jax.random.key(3), env.agent_views(state))[0]) == 0
    sai = _act(it.space_aware_infotaxis())
    assert int(sai(jax.random.key(3), env.agent_views(state))[0]) == 0


def test_team_chooses_jointly(model):
    env = SourceSeeking(model, num_agents=2)
    _, state = env.reset(jax.random.key(4))
    views = env.agent_views(state)
    plan = jax.jit(it.infotaxis().plan)(jax.random.key(5), views)
    acts = np.asarray(plan.actions)
    # The announced cells are where the moves lead.
    np.testing.assert_array_equal(plan.targets, np.array([9, 9]) + grid_moves(2)[acts])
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
    walk = _act(it.random_walk())
    acts = np.asarray(jax.vmap(lambda k: walk(k, views))(keys))[:, 0]
    assert set(acts.tolist()) == {1, 2}  # +x and -y only, from the corner (0, 18)
    for name in ("greedy", "mean_distance"):
        a = int(_act(it.make_seeking_policy(name))(jax.random.key(0), views)[0])
        assert a in (1, 2)


def test_bad_input(model):
    with pytest.raises(ValueError, match="policy"):
        it.make_seeking_policy("levy")
    env = SourceSeeking(model)
    views = env.agent_views(env.reset(jax.random.key(0))[1])
    with pytest.raises(TypeError, match="SeekingView"):
        it.infotaxis().act(jax.random.key(0), "views")
    with pytest.raises(ValueError, match="agent_views"):
        it.infotaxis().act(jax.random.key(0), views._replace(model=None))


def test_the_planner_shape_and_the_deprecated_env_argument(model):
    """``plan(key, views) -> Plan`` like every planner; ``act(key, env, views)`` still gives the
    same moves for one release, with a DeprecationWarning, and still checks the env."""
    env = SourceSeeking(model, num_agents=2)
    views = env.agent_views(env.reset(jax.random.key(0))[1])
    assert isinstance(views, SeekingView) and views.model is env.model
    policy = it.greedy()
    plan = policy.plan(jax.random.key(1), views)
    assert isinstance(plan, Plan) and plan.actions.shape == (2,) and plan.targets.shape == (2, 2)
    with pytest.warns(DeprecationWarning, match=r"act\(key, views\)"):
        old = policy.act(jax.random.key(1), env, views._replace(model=None))
    np.testing.assert_array_equal(old, plan.actions)
    with pytest.warns(DeprecationWarning), pytest.raises(TypeError, match="SourceSeeking"):
        policy.act(jax.random.key(0), "env", views)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        np.testing.assert_array_equal(policy.act(jax.random.key(1), views), plan.actions)


def test_seeking_names_moved_out_of_heuristics():
    from infomarl.policies import heuristics

    with pytest.warns(DeprecationWarning, match="infomarl.policies.seeking.infotaxis"):
        assert heuristics.infotaxis is it.infotaxis
    with pytest.raises(AttributeError):
        heuristics.levy  # noqa: B018
