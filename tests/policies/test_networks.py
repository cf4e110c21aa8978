"""The equinox networks: output shapes, Gaussian heads, the latent's direct path, bad widths."""

import equinox as eqx
import jax
import jax.numpy as jnp
import pytest

from infomarl.policies.networks import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    Actor,
    Critic,
    VariationalQ,
    mlp,
)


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
