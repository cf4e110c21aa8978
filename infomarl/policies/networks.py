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

__all__ = ["mlp", "mlp_at_slot_options", "Actor", "Critic", "VariationalQ", "LOG_STD_MIN",
           "LOG_STD_MAX", "LATENT_INPUTS", "ACTION_INPUTS"]

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
LATENT_INPUTS = ("concat", "bilinear")
ACTION_INPUTS = ("first", "late")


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
    width, depth = _widths(hidden)
    return eqx.nn.MLP(int(in_size), int(out_size), width, depth,
                      activation=_ReLU(), final_activation=_Identity(), key=key)


def mlp_at_slot_options(net: eqx.nn.MLP, x: Array, start: int, num_slots: int,
                        slot_size: int) -> Array:
    """``net`` at every variant of ``x`` with one slot set to one option: ``[S, K, out]``.

    ``x[start:start + S * K]`` holds ``S`` slots of ``K`` entries (one-hot options, or
    zeros); entry ``[s, c]`` of the result is ``net(x')`` where ``x'`` is ``x`` with slot
    ``s`` replaced by the one-hot of option ``c``. The same values as ``S * K`` calls of
    ``net``, but the first layer, which is linear, runs once: a variant's pre-activation is
    the base one plus the difference of two weight columns (``W x' = W x - W_s x_s + W_{s,c}``),
    so each variant costs only the layers after the first. This is what the discrete actor
    loss needs (every agent's every option with the others' options held), where the state
    part of the input is most of the first layer.

    Args:
        net: a network built by :func:`mlp` (ReLU hidden layers, a linear output).
        x: ``[in_size]`` the base input.
        start, num_slots, slot_size: where the slots are (static ints).
    """
    first = net.layers[0]
    width = first.weight.shape[0]
    w = first.weight[:, start:start + num_slots * slot_size].reshape(width, num_slots,
                                                                     slot_size)
    held = jnp.einsum("hsk,sk->sh", w, x[start:start + num_slots * slot_size].reshape(
        num_slots, slot_size))  # [S, H]: each slot's current contribution
    pre = first(x)[None, None] - held[:, None, :] + jnp.transpose(w, (1, 2, 0))  # [S, K, H]

    def rest(h):
        for layer in net.layers[1:]:
            h = layer(jax.nn.relu(h))
        return h

    return jax.vmap(jax.vmap(rest))(pre)


def _widths(hidden: tuple[int, ...]) -> tuple[int, int]:
    """``(width, number of layers)`` of validated hidden widths (see :func:`mlp`)."""
    hidden = tuple(hidden)
    if not hidden:
        raise ValueError("`hidden` must list at least one layer width")
    hidden = tuple(check_positive_int("hidden", h) for h in hidden)
    if len(set(hidden)) != 1:
        raise ValueError(f"`hidden` widths must be equal (equinox.nn.MLP), got {hidden}")
    return hidden[0], len(hidden)


def _gaussian_head(out: Array, dim: int) -> tuple[Array, Array]:
    mean, log_std = out[..., :dim], out[..., dim:]
    return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class Actor(eqx.Module):
    """Policy network ``pi(a | o, z)`` of one agent.

    Two ways for the latent to enter (``latent_input``):

    - ``"concat"`` (default): ``net([o, z]) + latent_head @ z``: the latent is an input of the
      MLP and also has a linear path straight to the logits / means, so a latent value can
      move the action distribution whatever the hidden activations do (with ``z`` one-hot,
      ``latent_head`` is a table of per-latent offsets).
    - ``"bilinear"``: a latent-free trunk ``h = relu(trunk(o))`` (all hidden layers) and a
      head affine in ``z`` with coefficients linear in ``h``: ``out = c + T z`` where
      ``[c, vec(T)] = out_layer(h)`` (one linear layer ``width -> out * (1 + latent_dim)``)
      and ``T`` gets ``latent_head`` added. A bilinear layer in ``(h, z)``; the FiLM head
      ``W (h * (1 + G z)) + b + L z`` is the special case ``T = W diag(h) G + L``. ``c`` and
      ``T`` are computed once per observation, so the distributions under many latents (the
      mixture of the marginal MI bound) cost one trunk pass plus one ``[out, latent_dim]``
      matrix-vector product per latent.

    The call splits as ``actor(o, z) == actor.head(actor.features(o), z)``: ``features`` is
    the part that does not depend on ``z`` (the raw observation for ``"concat"``; ``[c,
    vec(T)]`` for ``"bilinear"``), to be computed once and shared across latents.

    Args:
        obs_dim: length of the (flattened) observation ``o``.
        latent_dim: length of the shared latent ``z`` (0: no latent; a one-hot for categorical
            latents).
        action_dim: options ``n`` (discrete) or action length ``d`` (continuous).
        discrete: categorical (``True``) or Gaussian before a tanh squashing (``False``).
        hidden: hidden widths.
        latent_input: ``"concat"`` or ``"bilinear"`` (keyword-only).
        key: initialisation key.

    Calling ``actor(obs[obs_dim], z[latent_dim])`` gives logits ``[n]`` (discrete) or
    ``(mean[d], log_std[d])`` of the pre-tanh Gaussian (continuous).

    Raises:
        ValueError: an unknown ``latent_input``.
    """

    net: eqx.nn.MLP
    latent_head: Array
    out_layer: eqx.nn.Linear | None
    action_dim: int = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)
    latent_size: int = eqx.field(static=True)
    latent_input: str = eqx.field(static=True)

    def __init__(self, obs_dim: int, latent_dim: int, action_dim: int, discrete: bool,
                 hidden: tuple[int, ...] = (64, 64), *, latent_input: str = "concat",
                 key: PRNGKey):
        if latent_input not in LATENT_INPUTS:
            raise ValueError(f"unknown `latent_input` {latent_input!r}; choose from "
                             f"{LATENT_INPUTS}")
        self.action_dim, self.discrete = int(action_dim), bool(discrete)
        self.latent_size, self.latent_input = int(latent_dim), latent_input
        out = self.out_size
        # Two keys for "concat": the same initialisation as before the option existed.
        key_net, key_head, *key_out = jax.random.split(key, 2 if latent_input == "concat" else 3)
        scale = 1.0 / max(latent_dim, 1) ** 0.5
        self.latent_head = scale * jax.random.normal(key_head, (out, int(latent_dim)))
        if latent_input == "concat":
            self.net = mlp(obs_dim + latent_dim, out, hidden, key=key_net)
            self.out_layer = None
            return
        width, layers = _widths(hidden)
        # The trunk: every hidden layer, ReLU after the last one too (``depth`` counts the
        # hidden layers after the first linear map).
        self.net = eqx.nn.MLP(int(obs_dim), width, width, layers - 1, activation=_ReLU(),
                              final_activation=_ReLU(), key=key_net)
        self.out_layer = eqx.nn.Linear(width, out * (1 + int(latent_dim)), key=key_out[0])

    @property
    def in_size(self) -> int:
        """``obs_dim + latent_dim``."""
        return self.net.in_size + (self.latent_size if self.latent_input == "bilinear" else 0)

    @property
    def out_size(self) -> int:
        """Length of the raw output: ``n`` (discrete) or ``2 d`` (mean and log std)."""
        return self.action_dim if self.discrete else 2 * self.action_dim

    @property
    def feature_size(self) -> int:
        """Length of :meth:`features`: ``obs_dim`` (``"concat"``) or
        ``out_size * (1 + latent_dim)`` (``"bilinear"``)."""
        if self.latent_input == "concat":
            return self.net.in_size - self.latent_size
        return self.out_size * (1 + self.latent_size)

    def features(self, obs: Array) -> Array:
        """The latent-free part of the call: ``obs [obs_dim]`` -> ``[feature_size]``."""
        obs = jnp.ravel(obs)
        if self.latent_input == "concat":
            return obs
        out = self.out_layer(self.net(obs))  # [c, vec(T)]: [out * (1 + Z)]
        # + [0, vec(latent_head)] as a plain sum (``.at[].add`` is a scatter, slow once vmapped).
        return out + jnp.concatenate([jnp.zeros(self.out_size, out.dtype),
                                      jnp.ravel(self.latent_head)])

    def head(self, feats: Array, z: Array):
        """Distribution parameters from ``features(o) [feature_size]`` and ``z [latent_dim]``:
        logits ``[n]`` or ``(mean[d], log_std[d])``."""
        z = jnp.ravel(z)
        if self.latent_input == "concat":
            out = self.net(jnp.concatenate([feats, z])) + self.latent_head @ z
        else:
            k = self.out_size
            out = feats[:k] + feats[k:].reshape(k, self.latent_size) @ z
        return self._split(out)

    def heads(self, feats: Array, zs: Array):
        """:meth:`head` at every latent of ``zs [M, latent_dim]``: logits ``[M, n]`` or
        ``(mean[M, d], log_std[M, d])``: the values of a vmap of :meth:`head` over ``zs``.
        The bilinear head is written as one ``[out, Z] x [Z, M]`` product, which stays a
        matrix product once batched over transitions and seeds (a broadcast-and-sum form
        of it was several times slower on a CPU)."""
        if self.latent_input == "concat":
            return jax.vmap(lambda z: self.head(feats, z))(zs)
        k = self.out_size
        out = feats[None, :k] + jnp.einsum("oz,mz->mo", feats[k:].reshape(k, self.latent_size),
                                           zs)
        return self._split(out)

    def _split(self, out: Array):
        if self.discrete:
            return out
        return _gaussian_head(out, self.action_dim)

    def __call__(self, obs: Array, z: Array):
        return self.head(self.features(obs), z)


class _StateActionNet(eqx.Module):
    """An MLP of ``(state, actions)`` whose actions enter at the first layer (``"first"``) or
    after one state-only layer (``"late"``, as in DDPG's critic): ``head([relu(trunk(s)),
    a])``. Late, the variants of :func:`mlp_at_slot_options` (one agent's option changed)
    cost only the layers after the action enters, and the state layer runs once."""

    net: eqx.nn.MLP
    trunk: eqx.nn.Linear | None
    action_input: str = eqx.field(static=True)

    def __init__(self, state_dim: int, action_size: int, out_size: int,
                 hidden: tuple[int, ...], action_input: str, key: PRNGKey):
        if action_input not in ACTION_INPUTS:
            raise ValueError(f"unknown `action_input` {action_input!r}; choose from "
                             f"{ACTION_INPUTS}")
        self.action_input = action_input
        if action_input == "first":
            self.net = mlp(state_dim + action_size, out_size, hidden, key=key)
            self.trunk = None
            return
        width, layers = _widths(hidden)
        if layers < 2:
            raise ValueError(f"`action_input='late'` needs at least two hidden layers (one "
                             f"before the actions enter), got {tuple(hidden)}")
        key_trunk, key_net = jax.random.split(key)
        self.trunk = eqx.nn.Linear(int(state_dim), width, key=key_trunk)
        self.net = mlp(width + action_size, out_size, (width,) * (layers - 1), key=key_net)

    def _input(self, state: Array, actions: Array) -> Array:
        state = jnp.ravel(state)
        if self.trunk is not None:
            state = jax.nn.relu(self.trunk(state))
        return jnp.concatenate([state, jnp.ravel(actions)])

    def __call__(self, state: Array, actions: Array) -> Array:
        return self.net(self._input(state, actions))

    def at_slot_options(self, state: Array, actions: Array) -> Array:
        """``[N, n, out]`` at every variant of ``actions [N, n]`` with slot ``s`` set to
        option ``c`` (see :func:`mlp_at_slot_options`)."""
        n, k = actions.shape
        x = self._input(state, actions)
        return mlp_at_slot_options(self.net, x, x.shape[0] - n * k, n, k)


class Critic(eqx.Module):
    """Centralized soft Q-function ``Q(s, a)``: global state and every agent's action.

    Args:
        state_dim: length of the global state ``s``.
        joint_action_dim: length of the joint action encoding (one-hot or ``[-1, 1]`` actions
            of all agents, concatenated).
        hidden: hidden widths.
        action_input: ``"first"`` (default: ``[s, a]`` is the MLP's input) or ``"late"``
            (the actions join after one state-only layer; needs two hidden layers or more),
            keyword-only.
        key: initialisation key.

    ``critic(s[state_dim], a[joint_action_dim])`` is a scalar.

    Raises:
        ValueError: an unknown ``action_input``, or ``"late"`` with one hidden layer.
    """

    body: _StateActionNet

    def __init__(self, state_dim: int, joint_action_dim: int, hidden: tuple[int, ...] = (64, 64),
                 *, action_input: str = "first", key: PRNGKey):
        self.body = _StateActionNet(state_dim, joint_action_dim, 1, hidden, action_input, key)

    @property
    def net(self) -> eqx.nn.MLP:
        """The MLP that reads the actions (the whole network for ``"first"``)."""
        return self.body.net

    def __call__(self, state: Array, actions: Array) -> Array:
        return self.body(state, actions)[0]

    def at_own_options(self, state: Array, onehot: Array) -> Array:
        """``[N, n]`` values with agent ``j`` playing option ``c`` and the others their options
        in ``onehot [N, n]``: ``critic(state, onehot with row j = e_c)`` at every ``(j, c)``,
        with one pass of the layers before the actions' slots change
        (:func:`mlp_at_slot_options`)."""
        return self.body.at_slot_options(state, onehot)[..., 0]


class VariationalQ(eqx.Module):
    """One-vs-rest variational distribution ``q^j(a^j | a^{-j}, s)`` of one agent ``j``.

    Args:
        state_dim: length of the global state ``s``.
        num_agents: ``N``.
        action_dim: options ``n`` (discrete) or action length ``d`` (continuous).
        discrete: categorical over ``a^j`` (``True``) or a Gaussian over agent ``j``'s
            pre-tanh action (``False``).
        hidden: hidden widths.
        action_input: ``"first"`` or ``"late"`` (see :class:`Critic`), keyword-only.
        key: initialisation key.

    ``q(s[state_dim], rest[N * action_dim])``, with ``rest`` the joint action encoding
    (one-hot, or in ``[-1, 1]``) with agent ``j``'s own slot zeroed, gives logits ``[n]`` or
    ``(mean[d], log_std[d])``.
    """

    body: _StateActionNet
    action_dim: int = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)

    def __init__(self, state_dim: int, num_agents: int, action_dim: int, discrete: bool,
                 hidden: tuple[int, ...] = (64, 64), *, action_input: str = "first",
                 key: PRNGKey):
        self.action_dim, self.discrete = int(action_dim), bool(discrete)
        out = self.action_dim if self.discrete else 2 * self.action_dim
        self.body = _StateActionNet(state_dim, int(num_agents) * self.action_dim, out, hidden,
                                    action_input, key)

    @property
    def net(self) -> eqx.nn.MLP:
        """The MLP that reads the actions (the whole network for ``"first"``)."""
        return self.body.net

    def __call__(self, state: Array, rest: Array):
        out = self.body(state, rest)
        if self.discrete:
            return out
        return _gaussian_head(out, self.action_dim)

    def at_slot_options(self, state: Array, rest: Array) -> Array:
        """Discrete ``q``: logits ``[N, n, n]`` at every variant of ``rest [N, n]`` with slot
        ``s`` set to option ``c`` (entry ``[s, c]``), with one pass of the layers before the
        slots change (:func:`mlp_at_slot_options`). The variant of the own (zeroed) slot is
        not an input ``q`` is ever given; the caller ignores it."""
        return self.body.at_slot_options(state, rest)
