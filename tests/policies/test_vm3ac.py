"""VM3-AC: each loss against a hand computation, the MI bound, decentralized execution,
config and env validation, checkpoints, a short learning test and a resume round trip."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from infomarl.envs import Box, Discrete, MatrixGame
from infomarl.policies import vm3ac
from infomarl.policies.vm3ac import Sample, VM3ACConfig

TINY = dict(num_envs=2, steps_per_chunk=4, batch_size=8, buffer_size=64, learning_starts=8,
            hidden=(8,), latent_dim=2)


def _member(module, k):
    """The ``k``-th network of a stacked (vmapped) ensemble."""
    return jax.tree.map(lambda x: x[k], module)


def _spec(n=3, k=3, discrete=True, obs_dim=2):
    return vm3ac.EnvSpec(tuple(f"agent_{i}" for i in range(n)), obs_dim, obs_dim * n, False,
                         discrete, k)


_init_params = eqx.filter_jit(vm3ac.init_params)
_CACHE = {}


def _params(key=None, n=3, k=3, discrete=True, latent=2):
    """Tiny networks, built once per shape (initialisation compiles for seconds on a CPU)."""
    sig = (n, k, discrete, latent)
    if sig not in _CACHE:
        cfg = VM3ACConfig(hidden=(8,), latent_dim=latent, beta_mi=0.5)
        _CACHE[sig] = _init_params(jax.random.key(0), cfg, _spec(n, k, discrete))
    return _CACHE[sig]


@eqx.filter_jit
def _apply(module, k, *args):
    """Call the ``k``-th network of a stacked ensemble (jitted: the hand loops stay fast)."""
    return _member(module, k)(*args)


def _pairs(n):
    return [(i, j) for i in range(n) for j in range(n) if i != j]


def _log_softmax(x):
    x = np.asarray(x, np.float64)
    return x - np.log(np.sum(np.exp(x - x.max()))) - x.max()


def _gauss_logpdf(x, mean, log_std):
    x, mean, log_std = (np.asarray(v, np.float64) for v in (x, mean, log_std))
    return float(np.sum(-0.5 * ((x - mean) / np.exp(log_std)) ** 2 - log_std
                        - 0.5 * np.log(2 * np.pi)))


# ---------------------------------------------------------------- losses vs hand computations
def test_soft_target_by_hand():
    q_next = jnp.array([[1.0, 2.0], [3.0, -1.0]])
    logp = jnp.array([[-0.5, -1.0], [-2.0, 0.0]])
    r_mi = jnp.array([0.3, -0.2])
    y = vm3ac.soft_target(q_next, logp, r_mi, jnp.array([1.0, 0.5]), jnp.array([0.0, 1.0]),
                          gamma=0.9, alpha=0.1, beta=2.0)
    y0 = 1.0 + 0.9 * (1.0 + 0.1 * 1.5 + 2.0 * 0.3)
    assert np.allclose(y, [y0, 0.5], atol=1e-6)


def test_mi_regularizer_by_hand():
    logp = jnp.array([-1.0, -0.5, -2.0])
    log_q = jnp.array([-0.1, -0.2, -0.3, -0.4, -0.5, -0.6])
    expected = 3.5 + (-2.1) / 2
    assert np.isclose(vm3ac.mi_regularizer(logp, log_q, 3), expected, atol=1e-6)


def test_critic_loss_by_hand(key):
    params = _params(key, n=3, k=3)
    state = jax.random.normal(jax.random.key(1), (3, 6))
    idx = np.array([[0, 2, 1], [1, 1, 1], [2, 0, 0]])
    enc = jax.nn.one_hot(idx, 3)
    y = jnp.array([0.5, -1.0, 2.0])
    loss = vm3ac.critic_loss(params.critics, state, enc, y)
    total = 0.0
    for k in range(2):
        for b in range(3):
            total += (float(_apply(params.critics, k, state[b], enc[b])) - float(y[b])) ** 2
    assert np.isclose(loss, 0.5 * total / 6, rtol=1e-5)


def test_variational_loss_discrete_by_hand(key):
    params = _params(key, n=3, k=3)
    state = jax.random.normal(jax.random.key(2), (2, 6))
    idx = np.array([[0, 1, 2], [2, 2, 0]])
    enc = jax.nn.one_hot(idx, 3)
    smp = Sample(jnp.asarray(idx), enc, enc, jnp.zeros((2, 3)), jnp.zeros((2, 3)))
    loss = vm3ac.variational_loss(params.qnets, state, smp, True)
    vals = []
    for b in range(2):
        for p, (i, j) in enumerate(_pairs(3)):
            logits = _apply(params.qnets, p, state[b], enc[b, i])
            vals.append(_log_softmax(logits)[idx[b, j]])
    assert np.isclose(loss, -np.mean(vals), rtol=1e-5)


def test_variational_loss_continuous_by_hand(key):
    params = _params(key, n=2, k=2, discrete=False)
    state = jax.random.normal(jax.random.key(2), (2, 4))
    pre = jax.random.normal(jax.random.key(3), (2, 2, 2))
    smp = Sample(jnp.zeros((2, 2), jnp.int32), jnp.tanh(pre), pre, jnp.zeros((2, 2)),
                 jnp.zeros((2, 2)))
    loss = vm3ac.variational_loss(params.qnets, state, smp, False)
    vals = []
    for b in range(2):
        for p, (i, j) in enumerate(_pairs(2)):
            mean, log_std = _apply(params.qnets, p, state[b], jnp.tanh(pre[b, i]))
            vals.append(_gauss_logpdf(pre[b, j], mean, log_std))
    assert np.isclose(loss, -np.mean(vals), rtol=1e-5)


def test_actor_loss_discrete_by_hand(key):
    n, k, alpha, beta = 3, 3, 0.3, 0.7
    params = _params(key, n=n, k=k)
    obs = jax.random.normal(jax.random.key(4), (2, n, 2))
    state = obs.reshape(2, -1)
    z = jax.random.normal(jax.random.key(5), (2, 2))
    idx = np.array([[0, 2, 1], [1, 1, 0]])
    loss = vm3ac.actor_loss_discrete(params.policy, params.critics, params.qnets, obs, state, z,
                                     jnp.asarray(idx), alpha=alpha, beta=beta, use_mi=True)
    pairs = _pairs(n)
    total = 0.0
    for b in range(2):
        for j in range(n):
            logp = _log_softmax(_apply(params.policy.actors, j, obs[b, j], z[b]))
            for c in range(k):
                joint = idx[b].copy()
                joint[j] = c
                enc = jax.nn.one_hot(joint, k)
                q = min(float(_apply(params.critics, m, state[b], enc)) for m in range(2))
                lq = 0.0
                for p, (pi, pj) in enumerate(pairs):
                    if j in (pi, pj):
                        logits = _apply(params.qnets, p, state[b], enc[pi])
                        lq += _log_softmax(logits)[joint[pj]]
                per = (alpha + beta) * logp[c] - q - beta / (n - 1) * lq
                total += np.exp(logp[c]) * per
    assert np.isclose(loss, total / 2, rtol=1e-4)


def test_actor_loss_continuous_by_hand(key):
    n, d, alpha, beta = 2, 2, 0.2, 0.5
    params = _params(key, n=n, k=d, discrete=False)
    obs = jax.random.normal(jax.random.key(4), (3, n, 2))
    state = obs.reshape(3, -1)
    z = jax.random.normal(jax.random.key(5), (3, 2))
    noise = jax.random.normal(jax.random.key(6), (3, n, d))
    loss = vm3ac.actor_loss_continuous(params.policy, params.critics, params.qnets, obs, state,
                                       z, noise, alpha=alpha, beta=beta, use_mi=True)
    total = 0.0
    for b in range(3):
        u, a, logp, logp_u = [], [], [], []
        for j in range(n):
            mean, log_std = _apply(params.policy.actors, j, obs[b, j], z[b])
            uj = np.asarray(mean + jnp.exp(log_std) * noise[b, j], np.float64)
            lu = _gauss_logpdf(uj, mean, log_std)
            u.append(uj)
            a.append(np.tanh(uj))
            logp_u.append(lu)
            logp.append(lu - float(np.sum(np.log(1 - np.tanh(uj) ** 2))))
        enc = jnp.asarray(np.stack(a), jnp.float32)
        q = min(float(_apply(params.critics, m, state[b], enc)) for m in range(2))
        lq = 0.0
        for p, (i, j) in enumerate(_pairs(n)):
            mean, log_std = _apply(params.qnets, p, state[b], enc[i])
            lq += _gauss_logpdf(u[j], mean, log_std)
        r_mi = -sum(logp_u) + lq / (n - 1)
        total += -(q - alpha * sum(logp) + beta * r_mi)
    assert np.isclose(loss, total / 3, rtol=1e-4, atol=1e-5)


def test_temperature_loss_gradient_sign():
    grad = jax.grad(vm3ac.temperature_loss)
    # Entropy below the target: descending the loss raises log_alpha (negative gradient).
    assert float(grad(jnp.asarray(0.0), jnp.array([0.1, 0.2]), 1.0)) == pytest.approx(-0.85)
    assert float(grad(jnp.asarray(0.0), jnp.array([2.0]), 1.0)) == pytest.approx(1.0)


def test_sampling_log_probs_match_the_distributions(key):
    params = _params(key, n=2, k=2, discrete=False)
    obs, z = jnp.ones((2, 2)), jnp.zeros(2)
    smp = vm3ac.sample_actions(jax.random.key(9), params.policy, obs, z)
    mean, log_std = params.policy.dist(obs, z)
    for j in range(2):
        lu = _gauss_logpdf(smp.pre[j], mean[j], log_std[j])
        assert np.isclose(smp.logp_mi[j], lu, rtol=1e-5)
        corr = float(np.sum(np.log(1 - np.tanh(np.asarray(smp.pre[j], np.float64)) ** 2)))
        assert np.isclose(smp.logp[j], lu - corr, rtol=1e-4)
    assert bool(jnp.all(jnp.abs(smp.enc) <= 1.0))


# ---------------------------------------------------------------- the MI lower bound
def test_mi_lower_bound_is_below_the_plug_in_mi(key):
    """H(pi^j | z) + E log q(a^j | a^i) <= I(a^i; a^j) for any q: fit q, then compare the
    bound of the pair (i, j) = (0, 1) with the plug-in MI of the empirical joint of
    (a^0, a^1) on M = 40000 joint samples (3 agents, 3 options)."""
    k, m = 3, 40_000
    params = _params(key, n=3, k=k)
    # Zero observations and biases, weights x 10: each agent's logits are a sharp function of
    # the direction of z alone, so the agents' actions are dependent through z.
    layers = params.policy.actors.net.layers
    policy = eqx.tree_at(
        lambda p: [p.actors.net.layers[i].bias for i in range(2)]
        + [p.actors.net.layers[i].weight for i in range(2)], params.policy,
        [jnp.zeros_like(layers[i].bias) for i in range(2)]
        + [10.0 * layers[i].weight for i in range(2)])
    obs, state = jnp.zeros((3, 2)), jnp.ones(6)

    def draw(key, num):
        key_z, key_a = jax.random.split(key)
        z = jax.random.normal(key_z, (num, 2))
        smp = jax.vmap(lambda kk, zz: vm3ac.sample_actions(kk, policy, obs, zz))(
            jax.random.split(key_a, num), z)
        return z, smp

    opt = optax.adam(1e-2)
    qnets = params.qnets

    @jax.jit
    def fit(qnets, opt_state, key):
        _, smp = draw(key, 256)
        states = jnp.broadcast_to(state, (256, 6))
        loss, g = jax.value_and_grad(vm3ac.variational_loss)(qnets, states, smp, True)
        upd, opt_state = opt.update(g, opt_state, qnets)
        return optax.apply_updates(qnets, upd), opt_state

    opt_state = opt.init(qnets)
    for kk in jax.random.split(jax.random.key(1), 300):
        qnets, opt_state = fit(qnets, opt_state, kk)

    z, smp = draw(jax.random.key(2), m)
    probs = jax.vmap(lambda zz: jax.nn.softmax(policy.dist(obs, zz)))(z)  # [M, 3, K]
    h1 = -jnp.sum(jax.scipy.special.xlogy(probs[:, 1], probs[:, 1]), -1)
    logits = jax.vmap(lambda e: _apply(qnets, 0, state, e))(smp.enc[:, 0])  # q^{01}
    lq = jnp.sum(smp.enc[:, 1] * jax.nn.log_softmax(logits), -1)
    bound_terms = np.asarray(h1 + lq, np.float64)
    bound = bound_terms.mean()
    se = bound_terms.std() / math.sqrt(m)

    joint = np.zeros((k, k))
    np.add.at(joint, (np.asarray(smp.index[:, 0]), np.asarray(smp.index[:, 1])), 1.0)
    joint /= m
    outer = joint.sum(1, keepdims=True) * joint.sum(0, keepdims=True)
    nz = joint > 0
    plug_in = float(np.sum(joint[nz] * np.log(joint[nz] / outer[nz])))
    assert plug_in > 0.02  # the shared latent makes the actions dependent
    assert bound <= plug_in + 3 * se


# ---------------------------------------------------------------- decentralized execution
def test_act_with_zero_latent_is_deterministic_per_observation(key):
    params = _params(key, n=3, k=3)
    obs = jax.random.normal(jax.random.key(1), (3, 2))
    a1, a2 = vm3ac.act(params, obs), vm3ac.act(params, obs, jnp.zeros(2))
    assert a1.dtype == jnp.int32 and a1.shape == (3,)
    assert a1.tolist() == a2.tolist()
    # Decentralized: agent 0's action does not change when the others see something else.
    other = obs.at[1:].set(jax.random.normal(jax.random.key(2), (2, 2)) * 5)
    assert int(vm3ac.act(params, other)[0]) == int(a1[0])
    as_dict = vm3ac.act(params, {f"agent_{i}": obs[i] for i in range(3)})
    assert as_dict.tolist() == a1.tolist()


def test_act_continuous_maps_onto_the_env_bounds(key):
    base = _params(key, n=2, k=2, discrete=False)
    policy = vm3ac.Policy(base.policy.actors, False, 2, 0.0, 1.0)  # Box(0, 1) actions
    a = vm3ac.act(policy, jnp.ones((2, 2)))
    mean, _ = policy.dist(jnp.ones((2, 2)), jnp.zeros(2))
    assert np.allclose(a, (jnp.tanh(mean) + 1) / 2, atol=1e-6)
    sampled = vm3ac.act(policy, jnp.ones((2, 2)), key=jax.random.key(0))
    assert bool(jnp.all((sampled >= 0) & (sampled <= 1)))
    assert not np.allclose(sampled, a)


def test_shared_seed_gives_every_agent_the_same_latent():
    seed = jax.random.key(42)
    per_agent = [[vm3ac.shared_latent(seed, t, 4) for t in range(5)] for _ in range(3)]
    for t in range(5):
        for i in (1, 2):
            assert np.array_equal(per_agent[0][t], per_agent[i][t])
    assert not np.allclose(per_agent[0][0], per_agent[0][1])  # a sequence, not a constant


def test_act_rejects_bad_shapes(key):
    params = _params(key, n=3, k=3)
    with pytest.raises(ValueError, match="obs"):
        vm3ac.act(params, jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="`z`"):
        vm3ac.act(params, jnp.ones((3, 2)), jnp.zeros(5))
    with pytest.raises(TypeError, match="params"):
        vm3ac.act("weights", jnp.ones((3, 2)))


# ---------------------------------------------------------------- config and env validation
@pytest.mark.parametrize(("kwargs", "match"), [
    ({"actor_lr": 0.0}, "actor_lr"), ({"critic_lr": -1e-3}, "critic_lr"),
    ({"q_lr": float("nan")}, "q_lr"), ({"alpha_lr": 0}, "alpha_lr"),
    ({"batch_size": 0}, "batch_size"), ({"buffer_size": -5}, "buffer_size"),
    ({"num_envs": 0}, "num_envs"), ({"total_steps": 0}, "total_steps"),
    ({"beta_mi": -0.1}, "beta_mi"), ({"latent_dim": -1}, "latent_dim"),
    ({"gamma": 1.5}, "gamma"), ({"tau": 0.0}, "tau"), ({"hidden": ()}, "hidden"),
    ({"bootstrap": "sometimes"}, "bootstrap"),
    ({"batch_size": 128, "buffer_size": 64}, "buffer_size")])
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VM3ACConfig(**kwargs)


def test_masac_config_switches_the_mi_off():
    cfg = vm3ac.masac_config(batch_size=32)
    assert cfg.beta_mi == 0 and cfg.latent_dim == 0 and not cfg.use_mi
    with pytest.raises(ValueError, match="beta_mi"):
        vm3ac.masac_config(beta_mi=0.5)
    assert VM3ACConfig.from_dict(cfg.to_dict()) == cfg


class _NoStep:
    agents = ("a", "b")

    def reset(self, key):
        return {}, None


class _WeirdSpace:
    shape = (2,)


class _WeirdEnv(MatrixGame):
    def action_space(self, agent):
        return _WeirdSpace()


class _MixedEnv(MatrixGame):
    def action_space(self, agent):
        return Discrete(3) if agent == "agent_0" else Discrete(4)


class _UnboundedEnv(MatrixGame):
    def action_space(self, agent):
        return Box(-np.inf, np.inf, (1,))


def test_env_validation():
    with pytest.raises(TypeError, match="step_env"):
        vm3ac.env_spec(_NoStep())
    with pytest.raises(TypeError, match="unsupported action space"):
        vm3ac.env_spec(_WeirdEnv())
    with pytest.raises(ValueError, match="same action space"):
        vm3ac.env_spec(_MixedEnv())
    with pytest.raises(ValueError, match="finite bounds"):
        vm3ac.env_spec(_UnboundedEnv())
    with pytest.raises(TypeError, match="config"):
        vm3ac.make_trainer({"batch_size": 8}, MatrixGame())
    spec = vm3ac.env_spec(MatrixGame("same", num_options=5))
    assert (spec.num_agents, spec.obs_dim, spec.state_dim, spec.discrete, spec.action_dim) == (
        2, 1, 2, True, 5)


# ---------------------------------------------------------------- training
def test_learning_same_game_most_seeds_coordinate():
    """VM3-AC on the pick-the-same game (K = 3), 8 seeds in one vmapped run of 300
    iterations x 16 envs: with z = 0 the greedy joint action is a coordinated one in most
    seeds (a random pair of deterministic policies coordinates with probability 1/3)."""
    env = MatrixGame("same")
    cfg = VM3ACConfig(total_steps=4800, num_envs=16, steps_per_chunk=75, batch_size=64,
                      buffer_size=2000, learning_starts=320, hidden=(32,), gamma=0.0,
                      actor_lr=3e-3, critic_lr=3e-3, q_lr=3e-3, alpha_lr=3e-3, alpha=0.5,
                      beta_mi=0.5, latent_dim=4)
    state, metrics = jax.jit(jax.vmap(vm3ac.make_train(cfg, env)))(
        jax.random.split(jax.random.key(0), 8))
    assert metrics["env_steps"].shape == (8, 4)
    coordinated = 0
    for s in range(8):
        opts = env.options(vm3ac.act(_member(state.params.policy, s), jnp.ones((2, 1))))
        coordinated += int(opts[0] == opts[1])
    assert coordinated >= 6
    assert bool(jnp.all(jnp.isfinite(metrics["critic_loss"])))
    # evaluate: z = 0 replays the greedy joint action; the shared-seed mode runs too.
    policy = _member(state.params.policy, 0)
    zero = vm3ac.evaluate(jax.random.key(1), policy, env, 4, mode="zero")
    greedy = env.options(vm3ac.act(policy, jnp.ones((2, 1))))
    assert np.allclose(zero, float(env.payoff[greedy[0], greedy[1]]))
    shared = vm3ac.evaluate(jax.random.key(1), policy, env, 4, mode="shared")
    assert shared.shape == (4,) and bool(jnp.all((shared == 0) | (shared == 1)))
    with pytest.raises(ValueError, match="mode"):
        vm3ac.evaluate(jax.random.key(1), policy, env, 4, mode="greedy")
    with pytest.raises(ValueError, match="num_episodes"):
        vm3ac.evaluate(jax.random.key(1), policy, env, 0)


def test_chunks_resume_exactly_from_a_checkpoint(tmp_path):
    """Two chunks in a row == one chunk, checkpoint, load into a fresh state, one chunk."""
    cfg = VM3ACConfig(total_steps=16, **TINY)
    trainer = vm3ac.make_trainer(cfg, MatrixGame("climbing", action_mode="continuous"))
    init, chunk = jax.jit(trainer.init), jax.jit(trainer.chunk)
    s0 = init(jax.random.key(0))
    s1, m1 = chunk(s0)
    s2, m2 = chunk(s1)
    vm3ac.save_checkpoint(tmp_path / "ck", s1, {"algorithm": "vm3ac", "chunks_done": 1})
    fresh = init(jax.random.key(123))
    loaded, header = vm3ac.load_checkpoint(tmp_path / "ck", fresh, {"algorithm": "vm3ac"})
    assert header["chunks_done"] == 1
    r2, n2 = chunk(loaded)
    for k in m2:
        assert np.array_equal(np.asarray(m2[k]), np.asarray(n2[k]), equal_nan=True), k
    for a, b in zip(jax.tree.leaves(vm3ac._keys_to_data(s2)),
                    jax.tree.leaves(vm3ac._keys_to_data(r2)), strict=True):
        assert np.array_equal(a, b)
    # Bad checkpoints: a mismatched header, corrupted bytes, another model's leaves.
    with pytest.raises(vm3ac.CheckpointError, match="algorithm"):
        vm3ac.load_checkpoint(tmp_path / "ck", fresh, {"algorithm": "masac"})
    other = fresh._replace(episode_return=jnp.zeros(5))  # another run's shapes
    with pytest.raises(vm3ac.CheckpointError, match="does not fit"):
        vm3ac.load_checkpoint(tmp_path / "ck", other)
    raw = bytearray((tmp_path / "ck.eqx").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "ck.eqx").write_bytes(bytes(raw))
    with pytest.raises(vm3ac.CheckpointError, match="corrupted"):
        vm3ac.load_checkpoint(tmp_path / "ck", fresh)
    (tmp_path / "ck.json").write_text("{not json")
    with pytest.raises(vm3ac.CheckpointError, match="JSON"):
        vm3ac.load_checkpoint(tmp_path / "ck", fresh)
    with pytest.raises(vm3ac.CheckpointError, match="no checkpoint"):
        vm3ac.load_checkpoint(tmp_path / "missing", fresh)


def test_smoke_plume_search():
    from infomarl.envs import PlumeSearch
    from infomarl.experiments.demo import default_scenario

    env = PlumeSearch(default_scenario(), num_agents=2, max_steps=4, num_particles=32)
    cfg = VM3ACConfig(total_steps=16, **TINY)
    state, metrics = jax.jit(vm3ac.make_train(cfg, env))(jax.random.key(0))
    assert metrics["env_steps"].tolist() == [8, 16]
    assert int(metrics["episodes"].sum()) == 4  # 2 envs x 8 steps, 4-step episodes
    assert bool(jnp.isfinite(metrics["critic_loss"][-1]))
    assert state.buffer.experience["obs"].shape[-1] == env.obs_size


def test_smoke_jaxmarl_mpe():
    import jaxmarl

    env = jaxmarl.make("MPE_simple_spread_v3", action_type="Continuous", max_steps=5)
    spec = vm3ac.env_spec(env)
    assert (spec.num_agents, spec.obs_dim, spec.discrete, spec.low, spec.high) == (
        3, 18, False, 0.0, 1.0)
    cfg = VM3ACConfig(total_steps=16, bootstrap="truncation", **TINY)
    state, metrics = jax.jit(vm3ac.make_train(cfg, env))(jax.random.key(0))
    assert bool(jnp.all(jnp.isfinite(metrics["critic_loss"])))
    assert float(jnp.max(state.buffer.experience["terminated"])) == 0.0
    returns = vm3ac.evaluate(jax.random.key(1), state.params.policy, env, 2)
    assert returns.shape == (2,) and bool(jnp.all(returns < 0))  # distances are penalised
