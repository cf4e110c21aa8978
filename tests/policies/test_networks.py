"""The equinox networks: output shapes, Gaussian heads, the latent's direct path, the bilinear
actor's shared trunk, bad widths."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.envs.spec import EnvSpec
from infomarl.policies.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    Actor,
    Critic,
    VariationalQ,
    mlp,
    mlp_at_slot_options,
)
from infomarl.policies.vm3ac import losses as L
from infomarl.policies.vm3ac.policy import Sample, init_policy


def test_mlp_is_an_equinox_mlp_and_matches_a_hand_forward_pass(key):
    net = mlp(3, 2, (4,), key=key)
    assert isinstance(net, eqx.nn.MLP)
    x = jnp.array([0.5, -1.0, 2.0])
    l0, l1 = net.layers
    expected = l1.weight @ jax.nn.relu(l0.weight @ x + l0.bias) + l1.bias
    assert jnp.allclose(net(x), expected, atol=1e-6)
    # No non-array leaves: the networks travel through lax.scan / cond and optax as is.
    assert all(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(net))


@pytest.mark.slow
def test_actor_heads(key):
    disc = Actor(5, 3, 4, True, (8,), key=key)
    assert disc(jnp.ones(5), jnp.zeros(3)).shape == (4,)
    cont = Actor(5, 0, 2, False, (8,), key=key)
    mean, log_std = cont(jnp.ones(5), jnp.zeros(0))
    assert mean.shape == log_std.shape == (2,)
    big = jax.tree.map(lambda w: w * 1e3, cont)
    _, ls = big(jnp.ones(5) * 10, jnp.zeros(0))
    assert bool(jnp.all((ls >= LOG_STD_MIN) & (ls <= LOG_STD_MAX)))


def test_latent_moves_the_logits_through_its_head(key):
    """With the MLP's output layer at zero, the logits are the latent head's column."""
    actor = Actor(2, 3, 4, True, (8,), key=key)
    last = actor.net.layers[-1]
    actor = eqx.tree_at(lambda a: (a.net.layers[-1].weight, a.net.layers[-1].bias),
                        actor, (jnp.zeros_like(last.weight), jnp.zeros_like(last.bias)))
    z = jnp.array([0.0, 1.0, 0.0])
    assert jnp.allclose(actor(jnp.ones(2), z), actor.latent_head[:, 1], atol=1e-6)


@pytest.mark.slow
def test_critic_and_variational_q(key):
    critic = Critic(6, 4, (8, 8), key=key)
    assert critic(jnp.ones(6), jnp.ones(4)).shape == ()
    q = VariationalQ(6, 2, 3, True, (8,), key=key)
    assert q(jnp.ones(6), jnp.array([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])).shape == (3,)
    qc = VariationalQ(6, 3, 2, False, (8,), key=key)
    mean, log_std = qc(jnp.ones(6), jnp.zeros(6))
    assert mean.shape == log_std.shape == (2,)


@pytest.mark.parametrize("action_input", ["first", "late"])
def test_slot_options_equal_one_call_per_variant(key, x64, action_input):
    """Every agent's every option with the others held: the one-first-layer evaluation gives
    the values of one network call per variant (float64, so only the summation order of the
    first layer differs: 1e-12), with the actions in the first layer or after the state
    layer."""
    num_agents, k, state_dim = 3, 4, 5
    state = jax.random.normal(key, (state_dim,))
    onehot = jax.nn.one_hot(jnp.array([1, 0, 3]), k)
    critic = Critic(state_dim, num_agents * k, (8, 8), action_input=action_input,
                    key=jax.random.key(1))
    want = [[critic(state, onehot.at[j].set(jax.nn.one_hot(c, k))) for c in range(k)]
            for j in range(num_agents)]
    np.testing.assert_allclose(critic.at_own_options(state, onehot), want, rtol=0, atol=1e-12)
    q = VariationalQ(state_dim, num_agents, k, True, (8,) * (1 + (action_input == "late")),
                     action_input=action_input, key=jax.random.key(2))
    rest = onehot.at[1].set(0.0)  # agent 1's input: its own slot zeroed
    want = [[q(state, rest.at[j].set(jax.nn.one_hot(c, k))) for c in range(k)]
            for j in range(num_agents)]
    np.testing.assert_allclose(q.at_slot_options(state, rest), want, rtol=0, atol=1e-12)
    # The helper on a plain network, slots in the middle of the input.
    net = mlp(2 + 2 * 3 + 1, 2, (6,), key=jax.random.key(3))
    x = jnp.concatenate([jnp.ones(2), jax.nn.one_hot(jnp.array([2, 0]), 3).ravel(), -jnp.ones(1)])
    got = mlp_at_slot_options(net, x, 2, 2, 3)
    assert got.shape == (2, 3, 2)
    np.testing.assert_allclose(got[1, 2], net(x.at[5:8].set(jnp.array([0.0, 0.0, 1.0]))),
                               atol=1e-12)


def test_late_action_input(key):
    """``action_input="late"``: one state layer, then an MLP of ``[relu(trunk(s)), a]`` (by
    hand); the first-layer form keeps its initialisation; bad options are refused."""
    critic = Critic(4, 6, (8, 8), action_input="late", key=key)
    s, a = jnp.array([0.5, -1.0, 2.0, 0.1]), jnp.arange(6.0) / 6
    h = jax.nn.relu(critic.body.trunk.weight @ s + critic.body.trunk.bias)
    l0, l1 = critic.net.layers
    want = l1.weight @ jax.nn.relu(l0.weight @ jnp.concatenate([h, a]) + l0.bias) + l1.bias
    np.testing.assert_allclose(critic(s, a), want[0], rtol=1e-5, atol=1e-6)
    assert critic.net.in_size == 8 + 6 and critic.net.depth == 1
    first = Critic(4, 6, (8, 8), key=key)
    ref = mlp(10, 1, (8, 8), key=key)
    for x, y in zip(jax.tree.leaves(first), jax.tree.leaves(ref), strict=True):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="two hidden layers"):
        Critic(4, 6, (8,), action_input="late", key=key)
    with pytest.raises(ValueError, match="action_input"):
        VariationalQ(4, 2, 3, True, (8, 8), action_input="middle", key=key)


def test_shared_actor_reads_the_agent_index(key):
    """``shared=True``: one actor for every agent, each observation followed by the agent's
    one-hot index (by hand); ``obs_dim`` excludes the index and counts the frames."""
    spec = EnvSpec(("agent_0", "agent_1", "agent_2"), 2, 6, False, True, 4)
    pol = init_policy(key, spec, 0, "gaussian", (8,), shared=True, history=3)
    assert pol.obs_dim == 6 and pol.frame_dim == 2 and pol.actors.in_size == 9
    obs = jax.random.normal(key, (3, 6))
    want = jnp.stack([pol.actors(jnp.concatenate([obs[i], jnp.eye(3)[i]]), jnp.zeros(0))
                      for i in range(3)])
    np.testing.assert_allclose(pol.dist(obs, jnp.zeros(0)), want, rtol=1e-6, atol=1e-6)
    # Agents with the same observation act differently through their index.
    same = jnp.broadcast_to(obs[0], (3, 6))
    logits = pol.dist(same, jnp.zeros(0))
    assert not jnp.allclose(logits[0], logits[1])


@pytest.mark.slow
def test_vmap_builds_an_ensemble(key):
    actors = eqx.filter_vmap(lambda k: Actor(2, 1, 3, True, (4,), key=k))(
        jax.random.split(key, 3))
    out = eqx.filter_vmap(lambda a, o: a(o, jnp.zeros(1)))(actors, jnp.ones((3, 2)))
    assert out.shape == (3, 3)


@pytest.mark.parametrize("hidden", [(), (0,), (4, -1), (4, 8)])
def test_bad_hidden_widths(key, hidden):
    with pytest.raises(ValueError, match="hidden"):
        mlp(2, 2, hidden, key=key)


def test_bilinear_actor_shares_its_trunk_across_latents(key):
    """The bilinear actor: the trunk does not see ``z``; the output is ``c + T z`` with
    ``[c, vec(T)]`` linear in the trunk's features (plus the latent head in ``T``); the
    distribution under each latent is the same whether the actor is called per latent or from
    the features computed once, and the marginal-bound pieces (``mixture_probs``,
    ``policy_entropies``) agree with per-latent calls. An unknown ``latent_input`` is
    refused."""
    with pytest.raises(ValueError, match="latent_input"):
        Actor(3, 2, 4, True, (8,), latent_input="film", key=key)
    actor = Actor(3, 2, 4, False, (8, 8), latent_input="bilinear", key=key)
    assert (actor.in_size, actor.feature_size) == (5, 8 * 3)
    obs, zs = jnp.array([0.3, -1.0, 2.0]), jax.random.normal(key, (5, 2))
    feats, h = actor.features(obs), actor.net(obs)
    assert feats.shape == (24,) and h.shape == (8,)
    lin = actor.out_layer(h)
    c, t = lin[:8], lin[8:].reshape(8, 2) + actor.latent_head
    for z in zs:
        out = c + t @ z  # by hand
        by_hand = (out[:4], jnp.clip(out[4:], LOG_STD_MIN, LOG_STD_MAX))
        for a, b, ref in zip(actor(obs, z), actor.head(feats, z), by_hand, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(a, ref, rtol=1e-5, atol=1e-5)
    # The latent moves the distribution.
    assert not jnp.allclose(actor(obs, zs[0])[0], actor(obs, zs[1])[0])

    spec = EnvSpec(("agent_0", "agent_1"), 3, 6, False, True, 4)
    pol = init_policy(key, spec, 3, "categorical", (8,), "bilinear")
    o, zs = jax.random.normal(key, (2, 3)), jnp.eye(3)
    per_call = jnp.stack([jax.nn.softmax(pol.dist(o, z)) for z in zs])
    np.testing.assert_allclose(L.mixture_probs(pol, o, zs, None), per_call, rtol=1e-5,
                               atol=1e-7)
    p = per_call.mean(0)
    smp = Sample(jnp.zeros(2, jnp.int32), jnp.zeros((2, 4)), jnp.zeros((2, 4)), jnp.zeros(2),
                 jnp.zeros(2))
    h = L.policy_entropies(pol, o, zs[0], zs, jnp.full(3, -jnp.log(3.0)), smp, "marginal")
    np.testing.assert_allclose(h, -jnp.sum(p * jnp.log(p), -1), rtol=1e-5)


def test_concat_actor_keeps_its_initialisation(key):
    """``latent_input="concat"`` (the default) draws the same weights as before the option
    existed: the MLP from the first of two keys, the latent head from the second."""
    actor = Actor(5, 3, 4, True, (8,), key=key)
    key_net, key_head = jax.random.split(key)
    ref = mlp(8, 4, (8,), key=key_net)
    for a, b in zip(jax.tree.leaves(actor.net), jax.tree.leaves(ref), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(actor.latent_head,
                                  jax.random.normal(key_head, (4, 3)) / 3 ** 0.5)
    assert actor.out_layer is None and actor.feature_size == 5
