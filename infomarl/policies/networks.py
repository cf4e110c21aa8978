"""Equinox MLPs of the VM3-AC learner: actors, centralized critics, variational distributions.

Each network is written for one example (no batch axis); batching and per-agent ensembles are
``jax.vmap`` / ``eqx.filter_vmap`` at the caller. Gaussian heads return a mean and a log
standard deviation clipped to ``[LOG_STD_MIN, LOG_STD_MAX]``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from infomarl._validation import check_positive_int
from infomarl.types import Array, PRNGKey

__all__ = ["MLP", "Actor", "Critic", "VariationalQ", "LOG_STD_MIN", "LOG_STD_MAX"]

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


def _check_hidden(hidden) -> tuple[int, ...]:
    hidden = tuple(hidden)
    if not hidden:
        raise ValueError("`hidden` must list at least one layer width")
    return tuple(check_positive_int("hidden", h) for h in hidden)


class MLP(eqx.Module):
    """A multilayer perceptron ``[in_size] -> [out_size]`` with ReLU hidden layers.

    Args:
        in_size: input length (0 is allowed: the network is then a learned constant).
        out_size: output length.
        hidden: widths of the hidden layers.
        key: initialisation key (keyword-only).
    """

    layers: tuple[eqx.nn.Linear, ...]

    def __init__(self, in_size: int, out_size: int, hidden: tuple[int, ...], *, key: PRNGKey):
        sizes = (int(in_size), *_check_hidden(hidden), int(out_size))
        keys = jax.random.split(key, len(sizes) - 1)
        self.layers = tuple(eqx.nn.Linear(a, b, key=k)
                            for a, b, k in zip(sizes[:-1], sizes[1:], keys, strict=True))

    def __call__(self, x: Array) -> Array:
        """``x[in_size] -> [out_size]``."""
        for layer in self.layers[:-1]:
            x = jax.nn.relu(layer(x))
        return self.layers[-1](x)


def _gaussian_head(out: Array, dim: int) -> tuple[Array, Array]:
    mean, log_std = out[:dim], out[dim:]
    return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class Actor(eqx.Module):
    """Policy network ``pi(a | o, z)`` of one agent.

    Args:
        obs_dim: length of the (flattened) observation ``o``.
        latent_dim: length of the shared latent ``z`` (0: no latent).
        action_dim: options ``n`` (discrete) or action length ``d`` (continuous).
        discrete: categorical (``True``) or Gaussian before a tanh squashing (``False``).
        hidden: hidden widths.
        key: initialisation key.

    Calling ``actor(obs[obs_dim], z[latent_dim])`` gives logits ``[n]`` (discrete) or
    ``(mean[d], log_std[d])`` of the pre-tanh Gaussian (continuous).
    """

    net: MLP
    action_dim: int = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)

    def __init__(self, obs_dim: int, latent_dim: int, action_dim: int, discrete: bool,
                 hidden: tuple[int, ...] = (64, 64), *, key: PRNGKey):
        self.action_dim, self.discrete = int(action_dim), bool(discrete)
        out = self.action_dim if self.discrete else 2 * self.action_dim
        self.net = MLP(obs_dim + latent_dim, out, hidden, key=key)

    def __call__(self, obs: Array, z: Array):
        out = self.net(jnp.concatenate([jnp.ravel(obs), jnp.ravel(z)]))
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

    net: MLP

    def __init__(self, state_dim: int, joint_action_dim: int, hidden: tuple[int, ...] = (64, 64),
                 *, key: PRNGKey):
        self.net = MLP(state_dim + joint_action_dim, 1, hidden, key=key)

    def __call__(self, state: Array, actions: Array) -> Array:
        return self.net(jnp.concatenate([jnp.ravel(state), jnp.ravel(actions)]))[0]


class VariationalQ(eqx.Module):
    """Variational distribution ``q^{ij}(a^j | a^i, s)`` of one ordered agent pair.

    Args:
        state_dim: length of the global state ``s``.
        action_dim: options ``n`` (discrete) or action length ``d`` (continuous).
        discrete: categorical over ``a^j`` (``True``) or a Gaussian over agent ``j``'s
            pre-tanh action (``False``).
        hidden: hidden widths.
        key: initialisation key.

    ``q(s[state_dim], a_i[action_dim])`` (``a_i`` one-hot, or in ``[-1, 1]``) gives logits
    ``[n]`` or ``(mean[d], log_std[d])``.
    """

    net: MLP
    action_dim: int = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)

    def __init__(self, state_dim: int, action_dim: int, discrete: bool,
                 hidden: tuple[int, ...] = (64, 64), *, key: PRNGKey):
        self.action_dim, self.discrete = int(action_dim), bool(discrete)
        out = self.action_dim if self.discrete else 2 * self.action_dim
        self.net = MLP(state_dim + action_dim, out, hidden, key=key)

    def __call__(self, state: Array, action_i: Array):
        out = self.net(jnp.concatenate([jnp.ravel(state), jnp.ravel(action_i)]))
        if self.discrete:
            return out
        return _gaussian_head(out, self.action_dim)
