"""MADDPG: the straight-through Gumbel-softmax, the actor loss by hand, its config, a
SMAX smoke run with masks, the MPE (continuous) smoke run, and the penalty game learned."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs import MatrixGame
from infomarl.envs.spec import EnvSpec
from infomarl.policies import maddpg, vm3ac
from infomarl.policies.vm3ac.policy import MASK_LOGIT
from infomarl.tree import take


def test_gumbel_softmax_is_a_one_hot_sample_with_the_softmax_gradient():
    """Forward: one-hot draws whose frequencies are ``softmax(logits)`` (20 000 draws: the
    binomial standard error of a frequency is at most 0.0035, so 0.015 is > 4 s.e.);
    masked options are never drawn. Backward: the gradient of
    ``softmax((logits + g) / tau)`` at the same noise."""
    logits = jnp.array([1.0, 0.0, -1.0, MASK_LOGIT])
    keys = jax.random.split(jax.random.key(0), 20_000)
    draws = jax.vmap(lambda k: maddpg.gumbel_softmax(k, logits, 0.5))(keys)
    assert set(np.unique(np.asarray(draws))) <= {0.0, 1.0}
    np.testing.assert_allclose(draws.sum(-1), 1.0, atol=1e-6)
    freq = np.asarray(draws.mean(0))
    np.testing.assert_allclose(freq, jax.nn.softmax(logits), atol=0.015)
    assert freq[3] == 0.0
    w = jnp.array([0.3, -1.0, 2.0, 0.5])
    key = jax.random.key(3)
    g = jax.grad(lambda lg: jnp.dot(w, maddpg.gumbel_softmax(key, lg, 0.5)))(logits)
    noise = jax.random.gumbel(key, logits.shape)
    want = jax.grad(lambda lg: jnp.dot(w, jax.nn.softmax((lg + noise) / 0.5)))(logits)
    np.testing.assert_allclose(g, want, rtol=1e-5, atol=1e-7)


@pytest.fixture(scope="module")
def cont():
    """2 agents, 2-d Box actions, obs length 1, MADDPG parameters."""
    spec = EnvSpec(("agent_0", "agent_1"), 1, 2, False, False, 2)
    cfg = maddpg.maddpg_config(hidden=(8,))
    return spec, jax.jit(lambda k: vm3ac.init_params(k, cfg, spec))(jax.random.key(1))


def test_actor_loss_by_hand(cont):
    """Continuous actions: ``-mean_{b, j} min_k Q_k(s, a^{-j}, tanh(mean^j))`` with the other
    agents' replayed actions, plus the regulariser on the means."""
    _, params = cont
    obs = jax.random.normal(jax.random.key(2), (3, 2, 1))
    state = obs.reshape(3, -1)
    replayed = jax.random.uniform(jax.random.key(3), (3, 2, 2), minval=-1, maxval=1)
    loss = maddpg.actor_loss(params.policy, params.critics, jax.random.key(4), obs, state,
                             replayed, None, temperature=1.0, policy_reg=0.1)
    total, reg = 0.0, 0.0
    for b in range(3):
        mean, _ = params.policy.dist(obs[b], jnp.zeros(0))
        for j in range(2):
            joint = np.asarray(replayed[b]).copy()
            joint[j] = np.tanh(np.asarray(mean[j]))
            q = min(float(take(params.critics, k)(state[b], jnp.asarray(joint)))
                    for k in range(2))
            total -= q
        reg += float(jnp.mean(mean ** 2))
    assert np.isclose(loss, total / 6 + 0.1 * reg / 3, rtol=1e-5)
    assert params.target_policy is not None  # the target actors start as the actors


def test_config_and_presets():
    cfg = maddpg.preset("smax", total_steps=20_000)
    assert cfg.algorithm == "maddpg" and cfg.z_size == 0 and not cfg.learn_alpha
    assert vm3ac.preset("mpe", "maddpg").exploration_noise == 0.1
    for bad, match in (({"beta_mi": 0.1}, "beta_mi"), ({"latent": "categorical"}, "latent"),
                       ({"learn_alpha": True}, "temperature")):
        with pytest.raises(ValueError, match=match):
            maddpg.maddpg_config(**bad)
    with pytest.raises(ValueError, match="maddpg_config"):
        vm3ac.VM3ACConfig(learner="maddpg")
    with pytest.raises(ValueError, match="learner"):
        vm3ac.VM3ACConfig(learner="ppo")
    with pytest.raises(ValueError, match="soft learner"):
        vm3ac.masac_config(learner="maddpg")


@pytest.mark.slow  # SMAX compiles for minutes on a loaded 2-core CPU
def test_smax_smoke_masks_and_win_rates():
    """SMAX 3m with the smax preset's replay (3-step returns, shared actor): every stored
    action is available under its mask, the critic loss is finite, the target actors move
    towards the actors, and the evaluation reports wins."""
    from infomarl.experiments.train import make_env

    env = make_env("smax:3m")
    cfg = maddpg.preset("smax", total_steps=400, num_envs=4, steps_per_chunk=25,
                        batch_size=16, buffer_size=400, learning_starts=40, hidden=(16, 16))
    state, metrics = jax.jit(vm3ac.make_train(cfg, env))(jax.random.key(0))
    exp = state.buffer.experience  # trajectory buffer [E, T, ...]
    masks = np.asarray(exp["mask"])  # [E, T, agents, actions]: SMAX 3m has 5 + 3 actions
    acts, masks = np.asarray(exp["action"]).reshape(-1, 3), masks.reshape(-1, 3, masks.shape[-1])
    assert not masks.all() and np.take_along_axis(masks, acts[..., None], -1).all()
    assert bool(jnp.all(jnp.isfinite(metrics["critic_loss"])))
    assert "win_rate" in metrics and bool(jnp.all(jnp.isnan(metrics["mi_bound"])))
    p, t = jax.tree.leaves(state.params.policy), jax.tree.leaves(state.params.target_policy)
    assert any(not np.allclose(a, b) for a, b in zip(p, t, strict=True))
    res = vm3ac.evaluate_episodes(jax.random.key(2), state.params.policy, env, 2,
                                  max_steps=120)
    assert res.won.dtype == jnp.bool_ and bool(jnp.all(res.length > 0))


@pytest.mark.slow
def test_mpe_smoke_continuous():
    """JaxMARL's MPE simple_spread with continuous actions: exploration stays inside the
    action bounds, the critic learns (finite losses), the policy acts inside ``[low, high]``."""
    import jaxmarl

    env = jaxmarl.make("MPE_simple_spread_v3", action_type="Continuous", max_steps=5)
    cfg = maddpg.preset("mpe", total_steps=64, num_envs=2, steps_per_chunk=8,
                        batch_size=8, buffer_size=64, learning_starts=16, hidden=(8, 8))
    state, metrics = jax.jit(vm3ac.make_train(cfg, env))(jax.random.key(0))
    acts = np.asarray(state.buffer.experience["action"])
    assert acts.min() >= -1.0 and acts.max() <= 1.0 and acts.std() > 0
    assert bool(jnp.all(jnp.isfinite(metrics["critic_loss"])))
    obs = jax.random.normal(jax.random.key(1), (3, 18))
    a = vm3ac.act(None, state.params.policy, obs)
    assert a.shape == (3, 5) and bool(jnp.all((a >= 0.0) & (a <= 1.0)))


@pytest.mark.slow  # ~1 min on a loaded 2-core CPU
def test_penalty_game_is_learned_with_the_matrix_preset():
    """The penalty game (k = -10), 8 seeds of the matrix preset: the greedy joint action is
    optimal ((0, 0) or (2, 2), payoff 10) in at least 4 of 8 seeds. A pair of uniformly
    random deterministic policies is optimal with probability 2/9, so 4 or more of 8 has
    probability 0.043 by chance (binomial); MASAC and VM3-AC reach 6 of 8 (test_vm3ac)."""
    env = MatrixGame("penalty", k=-10.0)
    cfg = vm3ac.preset("matrix", "maddpg")
    state, _ = jax.jit(jax.vmap(vm3ac.make_train(cfg, env)))(
        jax.random.split(jax.random.key(0), 8))
    solved = 0
    for s in range(8):
        a = vm3ac.act(None, take(state.params.policy, s), jnp.ones((2, 1)))
        solved += int(float(env.payoff[a[0], a[1]]) == 10.0)
    assert solved >= 4, solved
