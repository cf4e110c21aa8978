"""Equinox networks of the VM3-AC learner: actors, centralized critics, variational q.

Each network is written for one example (no batch axis); batching and per-agent ensembles are
``jax.vmap`` / ``eqx.filter_vmap`` at the caller. The bodies are ``equinox.nn.MLP``s (ReLU
hidden layers of one width). Gaussian heads return a mean and a log standard deviation clipped
to ``[LOG_STD_MIN, LOG_STD_MAX]``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from infomarl._validation import check_positive_int
from infomarl.types import Array, PRNGKey

__all__ = ["mlp", "Actor", "Critic", "VariationalQ", "LOG_STD_MIN", "LOG_STD_MAX"]

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


class _ReLU(eqx.Module):
    """ReLU as a module without fields: no pytree leaves, so networks carry through
    ``lax.scan`` / ``lax.cond`` and optax as pure arrays."""

    def __call__(self, x: Array) -> Array:
        return jax.nn.relu(x)


class _Identity(eqx.Module):
    def __call__(self, x: Array) -> Array:
        return x


def mlp(in_size: int, out_size: int, hidden: tuple[int, ...], *, key: PRNGKey) -> eqx.nn.MLP:
    """An ``equinox.nn.MLP`` ``[in_size] -> [out_size]`` with ``len(hidden)`` ReLU layers.

    Args:
        in_size: input length (0 is allowed: the network is then a learned constant).
        out_size: output length.
        hidden: widths of the hidden layers (one width, repeated: ``(64, 64)``).
        key: initialisation key (keyword-only).

    Raises:
        ValueError: no hidden layer, a width that is not a positive integer, or mixed widths.
    """
    hidden = tuple(hidden)
    if not hidden:
        raise ValueError("`hidden` must list at least one layer width")
    hidden = tuple(check_positive_int("hidden", h) for h in hidden)
    if len(set(hidden)) != 1:
        raise ValueError(f"`hidden` widths must be equal (equinox.nn.MLP), got {hidden}")
    return eqx.nn.MLP(int(in_size), int(out_size), hidden[0], len(hidden),
                      activation=_ReLU(), final_activation=_Identity(), key=key)


def _gaussian_head(out: Array, dim: int) -> tuple[Array, Array]:
    mean, log_std = out[:dim], out[dim:]
    return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class Actor(eqx.Module):
    """Policy network ``pi(a | o, z)`` of one agent.

    The output is ``net([o, z]) + latent_head(z)``: besides entering the MLP, the latent has a
    linear path straight to the logits / means, so a latent value can move the action
    distribution whatever the hidden activations do (with ``z`` one-hot, ``latent_head`` is a
    table of per-latent offsets).

    Args:
        obs_dim: length of the (flattened) observation ``o``.
        latent_dim: length of the shared latent ``z`` (0: no latent; a one-hot for categorical
            latents).
        action_dim: options ``n`` (discrete) or action length ``d`` (continuous).
        discrete: categorical (``True``) or Gaussian before a tanh squashing (``False``).
        hidden: hidden widths.
        key: initialisation key.

    Calling ``actor(obs[obs_dim], z[latent_dim])`` gives logits ``[n]`` (discrete) or
    ``(mean[d], log_std[d])`` of the pre-tanh Gaussian (continuous).
    """

    net: eqx.nn.MLP
    latent_head: Array
    action_dim: int = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)

    def __init__(self, obs_dim: int, latent_dim: int, action_dim: int, discrete: bool,
                 hidden: tuple[int, ...] = (64, 64), *, key: PRNGKey):
        self.action_dim, self.discrete = int(action_dim), bool(discrete)
        out = self.action_dim if self.discrete else 2 * self.action_dim
        key_net, key_head = jax.random.split(key)
        self.net = mlp(obs_dim + latent_dim, out, hidden, key=key_net)
        scale = 1.0 / max(latent_dim, 1) ** 0.5
        self.latent_head = scale * jax.random.normal(key_head, (out, int(latent_dim)))

    @property
    def in_size(self) -> int:
        """``obs_dim + latent_dim``."""
        return self.net.in_size

    def __call__(self, obs: Array, z: Array):
        z = jnp.ravel(z)
        out = self.net(jnp.concatenate([jnp.ravel(obs), z])) + self.latent_head @ z
        if self.discrete:
            return out
        return _gaussian_head(out, self.action_dim)


class Critic(eqx.Module):
    """Centralized soft Q-function ``Q(s, a)``: global state and every agent's action.

    Args:
        state_dim: length of the global state ``s``.
        joint_action_dim: length of the joint action encoding (one-hot or ``[-1, 1]`` actions
            of all agents, concatenated).
        hidden: hidden widths.
        key: initialisation key.

    ``critic(s[state_dim], a[joint_action_dim])`` is a scalar.
    """

    net: eqx.nn.MLP

    def __init__(self, state_dim: int, joint_action_dim: int, hidden: tuple[int, ...] = (64, 64),
                 *, key: PRNGKey):
        self.net = mlp(state_dim + joint_action_dim, 1, hidden, key=key)

    def __call__(self, state: Array, actions: Array) -> Array:
        return self.net(jnp.concatenate([jnp.ravel(state), jnp.ravel(actions)]))[0]


class VariationalQ(eqx.Module):
    """One-vs-rest variational distribution ``q^j(a^j | a^{-j}, s)`` of one agent ``j``.

    Args:
        state_dim: length of the global state ``s``.
        num_agents: ``N``.
        action_dim: options ``n`` (discrete) or action length ``d`` (continuous).
        discrete: categorical over ``a^j`` (``True``) or a Gaussian over agent ``j``'s
            pre-tanh action (``False``).
        hidden: hidden widths.
        key: initialisation key.

    ``q(s[state_dim], rest[N * action_dim])``, with ``rest`` the joint action encoding
    (one-hot, or in ``[-1, 1]``) with agent ``j``'s own slot zeroed, gives logits ``[n]`` or
    ``(mean[d], log_std[d])``.
    """

    net: eqx.nn.MLP
    action_dim: int = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)

    def __init__(self, state_dim: int, num_agents: int, action_dim: int, discrete: bool,
                 hidden: tuple[int, ...] = (64, 64), *, key: PRNGKey):
        self.action_dim, self.discrete = int(action_dim), bool(discrete)
        out = self.action_dim if self.discrete else 2 * self.action_dim
        self.net = mlp(state_dim + int(num_agents) * self.action_dim, out, hidden, key=key)

    def __call__(self, state: Array, rest: Array):
        out = self.net(jnp.concatenate([jnp.ravel(state), jnp.ravel(rest)]))
        if self.discrete:
            return out
        return _gaussian_head(out, self.action_dim)
