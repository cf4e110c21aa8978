"""VM3-AC losses and MI bounds against hand computations (float64 NumPy), and the
regulariser-only check that the marginal bound, not the published one, makes actions coordinate.

Networks are tiny and built once per module (initialisation compiles for seconds on a CPU)."""

import itertools
import math

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from infomarl.envs.spec import EnvSpec
from infomarl.inference.information import action_mutual_information
from infomarl.policies import vm3ac
from infomarl.policies.vm3ac import losses as L
from infomarl.policies.vm3ac.policy import Sample
from infomarl.tree import take

N, A, LATENTS = 2, 3, 4


def _member(module, k):
    """The ``k``-th network of a stacked (vmapped) ensemble."""
    return take(module, k)


@eqx.filter_jit
def _apply(module, k, *args):
    return _member(module, k)(*args)


def _log_softmax(x):
    x = np.asarray(x, np.float64)
    return x - x.max() - np.log(np.sum(np.exp(x - x.max())))


def _gauss_logpdf(x, mean, log_std):
    x, mean, log_std = (np.asarray(v, np.float64) for v in (x, mean, log_std))
    return float(np.sum(-0.5 * ((x - mean) / np.exp(log_std)) ** 2 - log_std
                        - 0.5 * np.log(2 * np.pi)))


def _entropy(p):
    p = np.asarray(p, np.float64)
    return float(-np.sum(p[p > 0] * np.log(p[p > 0])))


def _mi(joint):
    joint = np.asarray(joint, np.float64)
    outer = joint.sum(1, keepdims=True) * joint.sum(0, keepdims=True)
    nz = joint > 0
    return float(np.sum(joint[nz] * np.log(joint[nz] / outer[nz])))


@pytest.fixture(scope="module")
def disc():
    """2 agents, 3 actions, a categorical latent with 4 values, obs length 1."""
    spec = EnvSpec(("agent_0", "agent_1"), 1, 2, False, True, A)
    cfg = vm3ac.VM3ACConfig(hidden=(8,), latent="categorical", num_latents=LATENTS)
    return spec, eqx.filter_jit(vm3ac.init_params)(jax.random.key(0), cfg, spec)


@pytest.fixture(scope="module")
def cont():
    """2 agents, 2-d Box actions, a Gaussian latent of length 2, obs length 1."""
    spec = EnvSpec(("agent_0", "agent_1"), 1, 2, False, False, 2)
    cfg = vm3ac.VM3ACConfig(hidden=(8,), latent_dim=2)
    return spec, eqx.filter_jit(vm3ac.init_params)(jax.random.key(1), cfg, spec)


def _table_policy(policy, table):
    """Actors whose logits are ``table[j, :, l]`` under latent value ``l`` (any observation):
    zero MLP output, the latent head set to the table."""
    nets = policy.actors.net
    last = len(nets.layers) - 1
    policy = eqx.tree_at(lambda p: (p.actors.net.layers[last].weight,
                                    p.actors.net.layers[last].bias, p.actors.latent_head),
                         policy, (jnp.zeros_like(nets.layers[last].weight),
                                  jnp.zeros_like(nets.layers[last].bias),
                                  jnp.asarray(table, jnp.float32)))
    return policy


# ---------------------------------------------------------------- pieces by hand
def test_soft_target_by_hand():
    q_next = jnp.array([[1.0, 2.0], [3.0, -1.0]])
    logp = jnp.array([[-0.5, -1.0], [-2.0, 0.0]])
    bound = jnp.array([0.3, -0.2])
    y = L.soft_target(q_next, logp, bound, jnp.array([1.0, 0.5]), jnp.array([0.0, 1.0]),
                      gamma=0.9, alpha=0.1, beta=2.0)
    y0 = 1.0 + 0.9 * (1.0 + 0.1 * 1.5 + 2.0 * 0.3)
    assert np.allclose(y, [y0, 0.5], atol=1e-6)


def test_rest_inputs_zero_the_own_slot():
    enc = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    rest = np.asarray(L.rest_inputs(enc))
    assert rest.shape == (3, 6)
    np.testing.assert_array_equal(rest[0], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(rest[2], [1, 0, 0, 1, 0, 0])


@pytest.mark.slow
def test_critic_and_variational_losses_by_hand(disc):
    _, params = disc
    state = jax.random.normal(jax.random.key(1), (3, 2))
    idx = np.array([[0, 2], [1, 1], [2, 0]])
    enc = jax.nn.one_hot(idx, A)
    y = jnp.array([0.5, -1.0, 2.0])
    total = sum((float(_apply(params.critics, k, state[b], enc[b])) - float(y[b])) ** 2
                for k in range(2) for b in range(3))
    assert np.isclose(L.critic_loss(params.critics, state, enc, y), 0.5 * total / 6, rtol=1e-5)
    smp = Sample(jnp.asarray(idx), enc, enc, jnp.zeros((3, N)), jnp.zeros((3, N)))
    vals = []
    for b in range(3):
        for j in range(N):
            rest = np.asarray(enc[b]).copy()
            rest[j] = 0.0
            logits = _apply(params.qnets, j, state[b], jnp.asarray(rest.ravel()))
            vals.append(_log_softmax(logits)[idx[b, j]])
    assert np.isclose(L.variational_loss(params.qnets, state, smp, True), -np.mean(vals),
                      rtol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("bound", ["paper", "marginal"])
def test_actor_loss_discrete_by_hand(disc, bound):
    _, params = disc
    alpha, beta = 0.3, 0.7
    obs = jax.random.normal(jax.random.key(4), (2, N, 1))
    state = obs.reshape(2, -1)
    z = jax.nn.one_hot(jnp.array([1, 3]), LATENTS)
    zs = jnp.broadcast_to(jnp.eye(LATENTS), (2, LATENTS, LATENTS))
    lw = jnp.full((2, LATENTS), -math.log(LATENTS))
    idx = np.array([[0, 2], [1, 1]])
    mask = jnp.ones((2, N, A), bool).at[1, 0, 2].set(False)  # one unavailable action
    loss = L.actor_loss_discrete(params.policy, params.critics, params.qnets, obs, state, z,
                                 zs, lw, jnp.asarray(idx), mask, alpha=alpha, beta=beta,
                                 bound=bound, use_mi=True)
    total = 0.0
    for b in range(2):
        logits = np.asarray(params.policy.dist(obs[b], z[b], mask[b]), np.float64)
        for j in range(N):
            logp = _log_softmax(logits[j])
            for c in range(A):
                joint = idx[b].copy()
                joint[j] = c
                enc = np.eye(A)[joint]
                q = min(float(_apply(params.critics, m, state[b], jnp.asarray(enc)))
                        for m in range(2))
                lq = 0.0
                for k in range(N):
                    rest = enc.copy()
                    rest[k] = 0.0
                    out = _apply(params.qnets, k, state[b], jnp.asarray(rest.ravel()))
                    lq += _log_softmax(out)[joint[k]]
                value = q - alpha * logp[c] + beta * lq - (beta * logp[c] if bound == "paper"
                                                           else 0.0)
                total -= np.exp(logp[c]) * value
            if bound == "marginal":
                mix = np.mean([np.exp(_log_softmax(np.asarray(
                    params.policy.dist(obs[b], jnp.eye(LATENTS)[m], mask[b]))[j]))
                    for m in range(LATENTS)], axis=0)
                total -= beta * _entropy(mix)
    assert np.isclose(loss, total / 2, rtol=1e-4)


@pytest.mark.slow
def test_actor_loss_continuous_marginal_by_hand(cont):
    _, params = cont
    alpha, beta, d = 0.2, 0.5, 2
    obs = jax.random.normal(jax.random.key(4), (3, N, 1))
    state = obs.reshape(3, -1)
    z = jax.random.normal(jax.random.key(5), (3, 2))
    extra = jax.random.normal(jax.random.key(6), (3, 2, 2))
    zs = jnp.concatenate([z[:, None], extra], axis=1)  # own z first, then 2 draws
    lw = jnp.full((3, 3), -math.log(3))
    noise = jax.random.normal(jax.random.key(7), (3, N, d))
    loss = L.actor_loss_continuous(params.policy, params.critics, params.qnets, obs, state,
                                   z, zs, lw, noise, alpha=alpha, beta=beta, bound="marginal",
                                   use_mi=True)
    total = 0.0
    for b in range(3):
        mean, log_std = (np.asarray(x, np.float64) for x in params.policy.dist(obs[b], z[b]))
        u = mean + np.exp(log_std) * np.asarray(noise[b], np.float64)
        a = np.tanh(u)
        logp_u = [_gauss_logpdf(u[j], mean[j], log_std[j]) for j in range(N)]
        logp = [logp_u[j] - float(np.sum(np.log(1 - np.tanh(u[j]) ** 2))) for j in range(N)]
        q = min(float(_apply(params.critics, m, state[b], jnp.asarray(a, jnp.float32)))
                for m in range(2))
        bound = 0.0
        for j in range(N):
            comps = []
            for m in range(3):
                mm, ls = (np.asarray(x, np.float64) for x in params.policy.dist(obs[b], zs[b, m]))
                comps.append(_gauss_logpdf(u[j], mm[j], ls[j]))
            h = -(np.logaddexp.reduce(comps) - math.log(3))
            rest = a.copy()
            rest[j] = 0.0
            qm, qs = _apply(params.qnets, j, state[b], jnp.asarray(rest.ravel(), jnp.float32))
            bound += h + _gauss_logpdf(u[j], qm, qs)
        total -= q - alpha * sum(logp) + beta * bound
    assert np.isclose(loss, total / 3, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("discrete", [True, False])
def test_shared_mixture_with_own_latent_first_is_the_per_transition_mixture(disc, cont,
                                                                           discrete):
    """The learner's form of the mixture (``own=True``: ``K`` latents shared by the batch,
    each transition's own ``z`` as the first component) gives the loss and the actors'
    gradient of the per-transition mixture ``[z_b, shared]`` (checked by hand above), for
    both action kinds. Both sides are float32 sums of the same terms in another order, hence
    1e-5 relative on the loss and the entropies, and 1e-4 on the gradients (whose smallest
    entries lose more digits to cancellation)."""
    _, params = disc if discrete else cont
    b, k = 3, 2
    z_size = LATENTS if discrete else 2
    obs = jax.random.normal(jax.random.key(4), (b, N, 1))
    state = obs.reshape(b, -1)
    z = jax.random.normal(jax.random.key(5), (b, z_size))  # Gaussian latents, also for disc
    shared = jax.random.normal(jax.random.key(6), (k, z_size))
    per_transition = jnp.concatenate([z[:, None], jnp.broadcast_to(shared, (b, k, z_size))],
                                     axis=1)
    lw = jnp.full(k + 1, -math.log(k + 1))
    kw = dict(alpha=0.3, beta=0.7, bound="marginal", use_mi=True)
    if discrete:
        loss_fn, last = L.actor_loss_discrete, (jnp.array([[0, 2], [1, 1], [2, 0]]), None)
    else:
        loss_fn, last = L.actor_loss_continuous, (jax.random.normal(jax.random.key(7),
                                                                    (b, N, 2)),)

    def loss(policy, zs, log_w, own):
        return loss_fn(policy, params.critics, params.qnets, obs, state, z, zs, log_w, *last,
                       **kw, own=own)

    full, g_full = jax.value_and_grad(loss)(params.policy, per_transition,
                                            jnp.broadcast_to(lw, (b, k + 1)), False)
    own, g_own = jax.value_and_grad(loss)(params.policy, shared, lw, True)
    assert np.isclose(own, full, rtol=1e-5)
    for a, e in zip(jax.tree.leaves(g_own), jax.tree.leaves(g_full), strict=True):
        np.testing.assert_allclose(a, e, rtol=1e-4, atol=1e-6)
    # The per-agent entropies of the bound agree as well.
    smp = vm3ac.sample_from_noise(params.policy, obs[0], z[0],
                                  jnp.array([0.3, 0.8]) if discrete else last[0][0])
    h_own = L.policy_entropies(params.policy, obs[0], z[0], shared, lw, smp, "marginal",
                               own=True)
    h_full = L.policy_entropies(params.policy, obs[0], z[0], per_transition[0], lw, smp,
                                "marginal")
    np.testing.assert_allclose(h_own, h_full, rtol=1e-5)


@pytest.mark.parametrize("cross", ["exact", "score"])
@pytest.mark.parametrize("bound", ["paper", "marginal"])
def test_actor_objective_discrete_is_the_loss_and_the_q_loss_at_its_draws(disc, cross, bound):
    """The learner's one-pass objective (:func:`actor_objective_discrete`, ``fit_q``): it draws
    the options ``sample_from_noise`` draws from the same noise, its actor part is
    :func:`actor_loss_discrete` at them, its q part :func:`variational_loss`, its entropies
    the exact ones, and its gradient with respect to ``(policy, qnets)`` is the pair of the
    two losses' own gradients (no gradient of the actor's terms reaches ``q``). The same
    float32 operations on the same inputs, in another grouping: 1e-6 relative on the
    values, 1e-5 (atol 1e-7) on the gradients."""
    _, params = disc
    b = 4
    obs = jax.random.normal(jax.random.key(11), (b, N, 1))
    state = obs.reshape(b, -1)
    z = jax.nn.one_hot(jnp.array([0, 3, 1, 2]), LATENTS)
    zs, lw = jnp.eye(LATENTS), jnp.full(LATENTS, -math.log(LATENTS))
    mask = jnp.ones((b, N, A), bool).at[0, 1, 0].set(False).at[2, 0, 2].set(False)
    noise = jax.random.uniform(jax.random.key(12), (b, N))
    kw = dict(alpha=0.3, beta=0.7, bound=bound, use_mi=True, cross=cross)

    def objective(policy, qnets):
        return L.actor_objective_discrete(policy, params.critics, qnets, obs, state, z, zs, lw,
                                          noise, mask, fit_q=True, **kw)

    (total, aux), (g_pi, g_q) = jax.value_and_grad(objective, argnums=(0, 1), has_aux=True)(
        params.policy, params.qnets)
    drawn = jax.vmap(lambda o, zz, e, m: vm3ac.sample_from_noise(params.policy, o, zz, e, m))(
        obs, z, noise, mask)
    for a, e in zip(aux.sample, drawn, strict=True):
        np.testing.assert_array_equal(a, e)

    def actor(policy):
        return L.actor_loss_discrete(policy, params.critics, params.qnets, obs, state, z, zs,
                                     lw, drawn.index, mask, **kw)

    def q_loss(qnets):
        return L.variational_loss(qnets, state, drawn, True)

    a_val, a_grad = jax.value_and_grad(actor)(params.policy)
    q_val, q_grad = jax.value_and_grad(q_loss)(params.qnets)
    assert np.isclose(aux.actor_loss, a_val, rtol=1e-6)
    assert np.isclose(aux.q_loss, q_val, rtol=1e-6)
    assert np.isclose(total, a_val + q_val, rtol=1e-6)
    for got, want in ((g_pi, a_grad), (g_q, q_grad)):
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    ent = jax.vmap(lambda o, zz, m: L.entropy(params.policy.dist(o, zz, m)))(obs, z, mask)
    np.testing.assert_allclose(aux.entropy, ent, rtol=1e-6)
    # Without fit_q the q loss is 0 and the objective the actor's loss; fit_q needs the MI.
    alone, aux0 = L.actor_objective_discrete(params.policy, params.critics, params.qnets, obs,
                                             state, z, zs, lw, noise, mask, **kw)
    assert np.isclose(alone, a_val, rtol=1e-6) and float(aux0.q_loss) == 0.0
    with pytest.raises(ValueError, match="use_mi"):
        L.actor_objective_discrete(params.policy, params.critics, params.qnets, obs, state, z,
                                   zs, lw, noise, mask, fit_q=True,
                                   **{**kw, "use_mi": False})


@pytest.mark.parametrize("discrete", [True, False])
def test_reward_weight_zero_leaves_the_critic_out(disc, cont, discrete):
    """``reward_weight = 0`` (the MI warm-up) is the loss with the critics zeroed, for both
    action kinds; 1 is the default."""
    _, params = disc if discrete else cont
    b = 2
    obs = jax.random.normal(jax.random.key(4), (b, N, 1))
    state = obs.reshape(b, -1)
    kw = dict(alpha=0.3, beta=0.7, bound="marginal", use_mi=True)
    if discrete:
        z = jax.nn.one_hot(jnp.array([1, 3]), LATENTS)
        zs = jnp.broadcast_to(jnp.eye(LATENTS), (b, LATENTS, LATENTS))
        lw = jnp.full((b, LATENTS), -math.log(LATENTS))
        loss_fn, last = L.actor_loss_discrete, (jnp.array([[0, 2], [1, 1]]), None)
    else:
        z = jax.random.normal(jax.random.key(5), (b, 2))
        zs, lw = z[:, None], jnp.zeros((b, 1))
        loss_fn, last = L.actor_loss_continuous, (jax.random.normal(jax.random.key(7),
                                                                    (b, N, 2)),)

    def loss(critics, **extra):
        return loss_fn(params.policy, critics, params.qnets, obs, state, z, zs, lw, *last,
                       **kw, **extra)

    zeroed = jax.tree.map(jnp.zeros_like, params.critics)
    assert np.isclose(loss(params.critics, reward_weight=0.0), loss(zeroed), rtol=1e-6)
    assert np.isclose(loss(params.critics, reward_weight=1.0), loss(params.critics))
    assert not np.isclose(loss(params.critics), loss(zeroed))


@pytest.mark.slow
@pytest.mark.parametrize("bound", ["paper", "marginal"])
def test_score_function_cross_terms_have_the_exact_gradient_in_expectation(disc, bound):
    """``cross="score"``: over every joint action of a 2-transition batch (9 x 9, weighted
    by the current policies' probabilities), the mean actor gradient equals the exact
    estimator's mean gradient: the leave-one-out baseline adds no bias. Both sides are
    float32 sums of 81 weighted gradients of O(1) entries, so they agree to rounding (1e-5
    absolute); at a single joint action the two estimates differ (checked below)."""
    _, params = disc
    b = 2
    obs = jax.random.normal(jax.random.key(8), (b, N, 1))
    state = obs.reshape(b, -1)
    z = jax.nn.one_hot(jnp.array([2, 0]), LATENTS)
    zs, lw = jnp.eye(LATENTS), jnp.full(LATENTS, -math.log(LATENTS))
    mask = jnp.ones((b, N, A), bool).at[0, 1, 0].set(False)
    kw = dict(alpha=0.3, beta=0.7, bound=bound, use_mi=True)
    probs = np.stack([np.exp(np.asarray(jax.nn.log_softmax(
        params.policy.dist(obs[i], z[i], mask[i])), np.float64)) for i in range(b)])
    joints = np.array(list(itertools.product(range(A), repeat=N)))  # [9, N]
    combos = np.array([[j0, j1] for j0 in joints for j1 in joints])  # [81, b, N]
    weights = np.array([np.prod([probs[i, k, c[i, k]] for i in range(b) for k in range(N)])
                        for c in combos])
    assert np.isclose(weights.sum(), 1.0)

    def flat_grad(index, cross, qnets):
        g = jax.grad(L.actor_loss_discrete)(params.policy, params.critics, qnets, obs, state,
                                            z, zs, lw, index, mask, cross=cross, **kw)
        return jax.flatten_util.ravel_pytree(g)[0]

    def expected(cross, qnets=params.qnets):  # the mean gradient over the 81 joint actions
        grads = jax.jit(jax.vmap(lambda i: flat_grad(i, cross, qnets)))(jnp.asarray(combos))
        return np.einsum("c,cp->p", weights, np.asarray(grads, np.float64))

    exact, score = expected("exact"), expected("score")
    np.testing.assert_allclose(score, exact, rtol=0, atol=1e-5)
    # Not equal sample by sample: the two estimators differ at a single joint action.
    one = jnp.asarray(combos[5])
    assert np.max(np.abs(flat_grad(one, "score", params.qnets)
                         - flat_grad(one, "exact", params.qnets))) > 1e-3


def test_temperature_loss_gradient_sign():
    grad = jax.grad(L.temperature_loss)
    # Entropy below the target: descending the loss raises log_alpha (negative gradient).
    assert float(grad(jnp.asarray(0.0), jnp.array([0.1, 0.2]), 1.0)) == pytest.approx(-0.85)
    assert float(grad(jnp.asarray(0.0), jnp.array([2.0]), 1.0)) == pytest.approx(1.0)


# ---------------------------------------------------------------- the two bounds
def _joint_and_conditionals(probs):
    """probs [L, 2, A] per-latent policies -> the joint p(a0, a1) and exact q's."""
    joint = np.einsum("la,lb->ab", probs[:, 0], probs[:, 1]) / probs.shape[0]
    q1 = joint / joint.sum(1, keepdims=True)  # q(a1 | a0)
    q0 = (joint / joint.sum(0, keepdims=True)).T  # q(a0 | a1), indexed [a1, a0]
    return joint, q0, q1


@pytest.mark.parametrize("seed", range(4))
def test_bounds_against_the_exact_mi(disc, seed):
    """2 agents, 3 actions, 4 latent values; every expectation enumerated exactly. The
    "paper" bound is <= 0 for any q (even the exact one); the "marginal" bound is <= the
    exact MI for any q and equal to it for the exact q; the logged diagnostics agree."""
    _, params = disc
    rng = np.random.default_rng(seed)
    table = rng.normal(0.0, 2.0, (N, A, LATENTS))
    policy = _table_policy(params.policy, table)
    obs, zs = jnp.ones((N, 1)), jnp.eye(LATENTS)
    lw = jnp.full(LATENTS, -math.log(LATENTS))
    probs = np.asarray(jax.vmap(lambda z: jax.nn.softmax(policy.dist(obs, z)))(zs), np.float64)
    joint, q0, q1 = _joint_and_conditionals(probs)
    exact = _mi(joint)
    other0 = rng.dirichlet(np.ones(A), (A,))  # arbitrary q's: [conditioning, predicted]
    other1 = rng.dirichlet(np.ones(A), (A,))

    def expected_bound(bound, qa, qb):
        """E over (z, a0, a1) of the per-agent bound terms, mean over agents."""
        total = 0.0
        for m, a0, a1 in itertools.product(range(LATENTS), range(A), range(A)):
            w = probs[m, 0, a0] * probs[m, 1, a1] / LATENTS
            if w == 0:
                continue
            smp = Sample(jnp.array([a0, a1]), jax.nn.one_hot(jnp.array([a0, a1]), A),
                         jax.nn.one_hot(jnp.array([a0, a1]), A), jnp.zeros(2), jnp.zeros(2))
            h = np.asarray(L.policy_entropies(policy, obs, zs[m], zs, lw, smp, bound))
            log_qs = np.log([qa[a1, a0], qb[a0, a1]])
            total += w * np.mean(np.asarray(L.mi_bound_terms(jnp.asarray(h), log_qs)))
        return total

    for qa, qb in ((q0, q1), (other0, other1)):
        assert expected_bound("paper", qa, qb) <= 1e-6
        assert expected_bound("marginal", qa, qb) <= exact + 1e-5
    assert expected_bound("marginal", q0, q1) == pytest.approx(exact, abs=1e-5)
    assert float(L.discrete_action_mi(jnp.asarray(probs), lw)) == pytest.approx(exact, abs=1e-5)
    latent = np.mean([_entropy(probs[:, j].mean(0)) - np.mean([_entropy(p) for p in probs[:, j]])
                      for j in range(N)])
    assert float(L.discrete_latent_mi(jnp.asarray(probs), lw)) == pytest.approx(latent, abs=1e-5)


@pytest.mark.slow
def test_ascending_the_marginal_bound_coordinates_the_paper_bound_does_not(disc):
    """Regulariser only (critics at 0, alpha = 0, beta = 1): 300 Adam steps (lr 0.02) of the
    learner's own actor loss, q refit before each on fresh joint samples (3 Adam steps of the
    variational loss, lr 0.05: a q that lags the policy lets ``E log q`` pull the policies to
    deterministic actions, where the bound is 0 and its gradient vanishes). The
    plug-in MI of 4 000 sampled joint actions (its upward bias for independent 3-action
    agents is ~ (3 - 1)^2 / (2 * 4000) = 5e-4 nats) rises above 0.5 nats (of log 3 = 1.10)
    with the marginal bound; with the paper bound it falls toward 0."""
    _, params = disc
    critics = jax.tree.map(jnp.zeros_like, params.critics)
    b, obs = 256, jnp.ones((256, N, 1))
    states = obs.reshape(b, -1)
    zs = jnp.broadcast_to(jnp.eye(LATENTS), (b, LATENTS, LATENTS))
    lw = jnp.full((b, LATENTS), -math.log(LATENTS))
    opt_pi, opt_q = optax.adam(0.02), optax.adam(0.05)

    def draw(key, policy):
        key_z, key_a = jax.random.split(key)
        z = jax.nn.one_hot(jax.random.randint(key_z, (b,), 0, LATENTS), LATENTS)
        smp = jax.vmap(lambda k, o, zz: vm3ac.sample_actions(k, policy, o, zz))(
            jax.random.split(key_a, b), obs, z)
        return z, smp

    def run(bound):
        def step(carry, key):
            policy, qnets, s_pi, s_q = carry
            key_q, key_a = jax.random.split(key)
            for k in jax.random.split(key_q, 3):
                _, smp = draw(k, policy)
                g_q = jax.grad(L.variational_loss)(qnets, states, smp, True)
                upd, s_q = opt_q.update(g_q, s_q)
                qnets = optax.apply_updates(qnets, upd)
            z, smp = draw(key_a, policy)
            g_pi = jax.grad(L.actor_loss_discrete)(policy, critics, qnets, obs, states, z, zs,
                                                   lw, smp.index, None, alpha=0.0, beta=1.0,
                                                   bound=bound, use_mi=True)
            upd, s_pi = opt_pi.update(g_pi, s_pi)
            return (optax.apply_updates(policy, upd), qnets, s_pi, s_q), None

        init = (params.policy, params.qnets, opt_pi.init(params.policy),
                opt_q.init(params.qnets))
        (policy, *_), _ = jax.lax.scan(step, init, jax.random.split(jax.random.key(3), 300))
        return policy

    results = {}
    for bound in ("marginal", "paper"):
        policy = jax.jit(run, static_argnums=0)(bound)
        z = jax.nn.one_hot(jax.random.randint(jax.random.key(9), (4000,), 0, LATENTS), LATENTS)
        acts = jax.vmap(lambda k, zz, p=policy: vm3ac.sample_actions(k, p, jnp.ones((N, 1)),
                                                                       zz))(
            jax.random.split(jax.random.key(8), 4000), z).index
        results[bound] = float(action_mutual_information(acts[:, 0], acts[:, 1],
                                                         num_actions=A))
    assert results["marginal"] > 0.5, results
    assert results["paper"] < 0.1, results
