"""VM3-AC / MASAC training: smoke runs on PlumeSearch, JaxMARL's MPE and SMAX (action masks
honoured, win rates), and the learning test on the penalty game with the matrix preset."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import MatrixGame
from infomarl.policies import vm3ac
from infomarl.policies.vm3ac import VM3ACConfig
from infomarl.tree import take

TINY = dict(num_envs=2, steps_per_chunk=4, batch_size=8, buffer_size=64, learning_starts=8,
            hidden=(8,), latent_dim=2)


def _member(tree, s):
    return take(tree, s)


@pytest.mark.slow
def test_smoke_plume_search():
    from infomarl.envs import PlumeSearch
    from infomarl.experiments.demo import default_scenario

    env = PlumeSearch(default_scenario(), num_agents=2, max_steps=4, num_particles=32)
    cfg = VM3ACConfig(total_steps=16, **TINY)
    state, metrics = jax.jit(vm3ac.make_train(cfg, env))(jax.random.key(0))
    assert int(metrics["episodes"].sum()) == 4  # 2 envs x 8 steps, 4-step episodes
    assert bool(jnp.isfinite(metrics["critic_loss"][-1]))
    assert state.buffer.experience["obs"].shape[-1] == env.obs_size


@pytest.mark.slow
def test_smoke_jaxmarl_mpe():
    import jaxmarl

    env = jaxmarl.make("MPE_simple_spread_v3", action_type="Continuous", max_steps=5)
    spec = vm3ac.env_spec(env)
    assert (spec.num_agents, spec.obs_dim, spec.discrete, spec.low, spec.high) == (
        3, 18, False, 0.0, 1.0)
    cfg = VM3ACConfig(total_steps=16, bootstrap="truncation", **TINY)
    state, metrics = jax.jit(vm3ac.make_train(cfg, env))(jax.random.key(0))
    assert bool(jnp.all(jnp.isfinite(metrics["critic_loss"])))
    for name in vm3ac.MI_NAMES:  # the KSG action MI, I(a; z) and the bound are logged
        assert bool(jnp.isfinite(metrics[name][-1])), name
    returns = vm3ac.evaluate(jax.random.key(1), state.params.policy, env, 2, mode="best")
    assert returns.shape == (2,) and bool(jnp.all(returns < 0))  # distances are penalised


@pytest.mark.slow  # SMAX compiles for minutes on a loaded 2-core CPU
def test_smax_masks_are_honoured_and_wins_are_counted():
    """SMAX 3m (JaxMARL, heuristic enemy): every stored action is available under the mask
    stored with it (exploration and policy actions alike); the chunk metrics and the
    evaluation report win rates."""
    from infomarl.experiments.train import make_env

    env = make_env("smax:3m")
    spec = vm3ac.env_spec(env)
    assert spec.action_masks and spec.world_state and spec.discrete
    cfg = VM3ACConfig(total_steps=48, latent="categorical", num_latents=2,
                      **{**TINY, "latent_dim": 0, "learning_starts": 16})
    state, metrics = jax.jit(vm3ac.make_train(cfg, env))(jax.random.key(0))
    exp = state.buffer.experience  # flashbax: [1, capacity, ...]; 48 of 64 slots filled
    acts, masks = np.asarray(exp["action"][0, :48]), np.asarray(exp["mask"][0, :48])
    filled = 48
    assert masks.shape == (filled, 3, spec.action_dim) and not masks.all()  # masks bind
    assert np.take_along_axis(masks, acts[..., None], -1).all()
    assert "win_rate" in metrics
    res = vm3ac.evaluate_episodes(jax.random.key(2), state.params.policy, env, 2, mode="best",
                                  max_steps=20)
    assert res.won.dtype == jnp.bool_ and res.returns.shape == (2,)


@pytest.mark.slow  # ~1 min (MASAC) and ~4 min (VM3-AC) on a loaded 2-core CPU, mostly compiling
@pytest.mark.parametrize("algorithm", ["masac", "vm3ac"])
def test_penalty_game_is_solved_with_the_matrix_preset(algorithm):
    """The penalty game (k = -10), 8 seeds in one vmapped run of the matrix preset: the
    greedy joint action (at z = 0 for MASAC, at the critic-chosen z* for VM3-AC) is an
    optimal one ((0, 0) or (2, 2), payoff 10) in at least 6 of 8 seeds. A pair of
    independent uniformly random deterministic policies is optimal with probability 2/9."""
    env = MatrixGame("penalty", k=-10.0)
    cfg = vm3ac.preset("matrix", algorithm)
    state, metrics = jax.jit(jax.vmap(vm3ac.make_train(cfg, env)))(
        jax.random.split(jax.random.key(0), 8))
    assert metrics["env_steps"].shape == (8, cfg.num_chunks)
    solved = 0
    for s in range(8):
        policy = _member(state.params.policy, s)
        a = vm3ac.act(None, policy, jnp.ones((2, 1)), "best")
        solved += int(float(env.payoff[a[0], a[1]]) == 10.0)
    assert solved >= 6, solved
    # evaluate replays the same greedy joint action with z*.
    policy = _member(state.params.policy, 0)
    a = vm3ac.act(None, policy, jnp.ones((2, 1)), "best")
    best = vm3ac.evaluate(jax.random.key(1), policy, env, 3, mode="best")
    assert np.allclose(best, float(env.payoff[a[0], a[1]]))
