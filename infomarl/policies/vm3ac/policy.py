"""Decentralized actors, the shared latent, sampling and execution (:func:`act`)."""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from infomarl.envs.spec import EnvSpec
from infomarl.policies.networks import Actor
from infomarl.types import Array, PRNGKey

__all__ = ["Policy", "Sample", "init_policy", "sample_actions", "sample_from_noise",
           "sample_from_logits", "act",
           "shared_latent", "draw_latent", "mixture_latents", "stack_frames",
           "EXECUTION_LATENTS", "MASK_LOGIT"]

MASK_LOGIT = -1e9  # logit of an unavailable action: probability 0, log-probability finite
EXECUTION_LATENTS = ("zero", "best")


class Policy(eqx.Module):
    """The decentralized actors: one :class:`~infomarl.policies.networks.Actor` per agent,
    stacked on a leading axis ``N``, and the execution latent chosen after training.

    Attributes:
        actors: stacked actors (each leaf has a leading axis ``N``).
        best_z: ``[z_size]`` the latent ``z*`` the centralized critic rated best (zeros until
            chosen); ``act(..., z="best")`` uses it.
        has_best: float32 scalar, 1.0 once ``best_z`` was chosen (a float: the policy is
            optimised as a whole, and receives a zero gradient there).
        agents: agent names; the order of every ``[N, ...]`` array.
        discrete: categorical (``True``) or tanh-Gaussian (``False``) actions.
        latent: ``"gaussian"`` or ``"categorical"``.
        z_size: length of the latent input (``latent_dim``, or ``num_latents`` one-hot; 0:
            no latent).
        low, high: env bounds of ``Box`` actions.
        shared: one actor for every agent (no leading axis on ``actors``), each agent's
            observation followed by its one-hot index (parameter sharing).
        history: observations per actor input (the last ``history`` of the agent's, oldest
            first: see :func:`stack_frames`).
    """

    actors: Actor
    best_z: Array
    has_best: Array
    agents: tuple[str, ...] = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)
    latent: str = eqx.field(static=True)
    z_size: int = eqx.field(static=True)
    low: float = eqx.field(static=True)
    high: float = eqx.field(static=True)
    shared: bool = eqx.field(static=True, default=False)
    history: int = eqx.field(static=True, default=1)

    @property
    def num_agents(self) -> int:
        """``N``."""
        return len(self.agents)

    @property
    def obs_dim(self) -> int:
        """Observation length each actor reads (``history`` frames of :attr:`frame_dim`)."""
        return self.actors.in_size - self.z_size - (self.num_agents if self.shared else 0)

    @property
    def frame_dim(self) -> int:
        """Length of one of the agent's observations (``obs_dim / history``)."""
        return self.obs_dim // self.history

    def _per_agent(self, fn, *args):
        """``fn(actor, *per-agent args)`` for every agent: the stacked actors vmapped, or the
        shared one broadcast."""
        if self.shared:
            return jax.vmap(lambda *a: fn(self.actors, *a))(*args)
        return eqx.filter_vmap(fn)(self.actors, *args)

    @property
    def latent_dim(self) -> int:
        """Alias of :attr:`z_size` (the latent input's length)."""
        return self.z_size

    def features(self, obs: Array) -> Array:
        """The latent-free part of every actor (:meth:`Actor.features
        <infomarl.policies.networks.Actor.features>`): ``[N, obs_dim]`` -> ``[N, F]``. Compute
        it once and pass it to :meth:`dist_from_features` for each latent."""
        if self.shared:  # the agent's one-hot index follows its observation
            obs = jnp.concatenate([obs, jnp.eye(self.num_agents, dtype=obs.dtype)], axis=-1)
        return self._per_agent(lambda actor, o: actor.features(o), obs)

    def dist_from_features(self, feats: Array, z: Array, mask: Array | None = None):
        """:meth:`dist` from ``features(obs) [N, F]``: the same outputs."""
        out = self._per_agent(lambda actor, h: actor.head(h, z), feats)
        if self.discrete and mask is not None:
            out = jnp.where(mask, out, MASK_LOGIT)
        return out

    def dists_from_features(self, feats: Array, zs: Array, mask: Array | None = None):
        """:meth:`dist_from_features` at every latent of ``zs [M, z_size]``: logits
        ``[M, N, n]`` or ``(mean, log_std)`` each ``[M, N, d]``."""
        out = self._per_agent(lambda actor, h: actor.heads(h, zs), feats)
        out = jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1), out)  # [N, M, ...] -> [M, N, ...]
        if self.discrete and mask is not None:
            out = jnp.where(mask[None], out, MASK_LOGIT)
        return out

    def dist(self, obs: Array, z: Array, mask: Array | None = None):
        """Distribution parameters for observations ``[N, obs_dim]``, one ``z[z_size]`` and
        optional available-action masks ``[N, n]``: logits ``[N, n]`` (unavailable actions
        at ``MASK_LOGIT``) or ``(mean, log_std)`` each ``[N, d]``."""
        return self.dist_from_features(self.features(obs), z, mask)

    def zero_latent(self) -> Array:
        """The ``z = 0`` execution latent: zeros (Gaussian) or the first value (one-hot)."""
        if self.latent == "categorical" and self.z_size:
            return jax.nn.one_hot(0, self.z_size, dtype=jnp.float32)
        return jnp.zeros(self.z_size, jnp.float32)

    def to_env(self, enc: Array, index: Array) -> Array:
        """Internal actions -> env actions: option indices ``[N]``, or ``[-1, 1]`` actions
        ``[N, d]`` mapped affinely onto ``[low, high]``."""
        if self.discrete:
            return index
        return self.low + (enc + 1.0) * 0.5 * (self.high - self.low)


def init_policy(key: PRNGKey, spec: EnvSpec, z_size: int, latent: str,
                hidden: tuple[int, ...], latent_input: str = "concat", *, shared: bool = False,
                history: int = 1) -> Policy:
    """Fresh actors for ``spec``: one per agent, stacked (or one shared by every agent,
    ``shared``), reading ``history`` stacked observations; ``latent_input``: how ``z``
    enters each actor (``"concat"`` or ``"bilinear"``, see
    :class:`~infomarl.policies.networks.Actor`)."""
    obs_in = spec.obs_dim * int(history) + (spec.num_agents if shared else 0)

    def make(k):
        return Actor(obs_in, z_size, spec.action_dim, spec.discrete, hidden,
                     latent_input=latent_input, key=k)

    actors = make(key) if shared else eqx.filter_vmap(make)(jax.random.split(key,
                                                                            spec.num_agents))
    return Policy(actors, jnp.zeros(z_size, jnp.float32), jnp.zeros((), jnp.float32), spec.agents,
                  spec.discrete, latent, int(z_size), spec.low, spec.high, bool(shared),
                  int(history))


def stack_frames(history: Array, obs: Array, first: Array | bool = False) -> Array:
    """The frame history after observing ``obs``: ``[..., H, O]``, oldest first.

    Args:
        history: ``[..., H, O]`` the last ``H`` observations.
        obs: ``[..., O]`` the new one.
        first: where ``True`` a new episode starts and the older frames are zeroed: a bool
            of the leading axes or of a prefix of them (e.g. ``[E]`` for ``[E, N, H, O]``).

    Returns:
        ``[..., H, O]``: ``history`` shifted by one with ``obs`` last.
    """
    shifted = jnp.concatenate([history[..., 1:, :], obs[..., None, :]], axis=-2)
    first = jnp.asarray(first, bool)
    first = first.reshape(first.shape + (1,) * (history.ndim - first.ndim))  # leading axes
    fresh = jnp.concatenate([jnp.zeros_like(history[..., 1:, :]), obs[..., None, :]], axis=-2)
    return jnp.where(first, fresh, shifted)


def draw_latent(key: PRNGKey, latent: str, z_size: int) -> Array:
    """``z`` from its prior: ``N(0, I)`` (Gaussian) or a uniform one-hot (categorical)."""
    if latent == "categorical" and z_size:
        return jax.nn.one_hot(jax.random.randint(key, (), 0, z_size), z_size,
                              dtype=jnp.float32)
    return jax.random.normal(key, (z_size,))


def mixture_latents(key: PRNGKey, z: Array, latent: str, z_size: int,
                    mixture_size: int) -> tuple[Array, Array]:
    """Latents and weights of the marginal ``pi^j(a | o) = E_z pi^j(a | o, z)``.

    Categorical: every value, weight ``1 / L`` (exact; ``z`` is among them). Gaussian: ``z``
    itself and ``K = mixture_size`` prior draws, weight ``1 / (K + 1)`` each. No latent: ``z``
    alone.

    Returns:
        ``(zs [M, z_size], log_w [M])``.
    """
    if z_size == 0:
        return z[None], jnp.zeros(1)
    if latent == "categorical":
        return jnp.eye(z_size, dtype=jnp.float32), jnp.full(z_size, -math.log(z_size))
    extra = jax.random.normal(key, (mixture_size, z_size))
    zs = jnp.concatenate([z[None], extra])
    return zs, jnp.full(mixture_size + 1, -math.log(mixture_size + 1))


def shared_latent(key: PRNGKey, t, latent_dim: int, *, categorical: bool = False) -> Array:
    """The shared latent ``z_t`` drawn with ``fold_in(key, t)``.

    Every agent holding the same ``key`` computes the same ``z_t`` at step ``t`` without
    communicating.

    Args:
        key: the common seed.
        t: the step (int).
        latent_dim: ``z``'s length (the number of values for a categorical latent).
        categorical: a uniform one-hot value instead of ``N(0, I)``.

    Returns:
        ``[latent_dim]``.
    """
    return draw_latent(jax.random.fold_in(key, t), "categorical" if categorical else "gaussian",
                       latent_dim)


class Sample(NamedTuple):
    """A joint action of all agents under one ``z``.

    Attributes:
        index: ``[N]`` option indices (discrete; zeros for continuous).
        enc: ``[N, A]``: one-hot options, or the squashed actions ``tanh(u)`` in ``[-1, 1]``.
        pre: ``[N, A]``: one-hot options, or the pre-tanh Gaussian draws ``u``.
        logp: ``[N]`` ``log pi^j(a^j | o^j, z)`` of the executed (squashed) actions.
        logp_mi: ``[N]`` the policy log density in the space of ``q`` (categorical, or the
            pre-tanh Gaussian).
    """

    index: Array
    enc: Array
    pre: Array
    logp: Array
    logp_mi: Array


def gaussian_logpdf(x: Array, mean: Array, log_std: Array) -> Array:
    """Diagonal Gaussian log density, summed over the last axis."""
    return jnp.sum(-0.5 * ((x - mean) / jnp.exp(log_std)) ** 2 - log_std
                   - 0.5 * math.log(2 * math.pi), axis=-1)


def tanh_log_det(u: Array) -> Array:
    """``sum log(1 - tanh(u)^2)`` over the last axis, computed stably."""
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def sample_from_noise(policy: Policy, obs: Array, z: Array, noise: Array,
                      mask: Array | None = None, *, features: Array | None = None) -> Sample:
    """A joint action from explicit noise (reparameterized; differentiable for Box actions).

    Args:
        policy: the actors.
        obs: ``[N, obs_dim]``.
        z: ``[z_size]``.
        noise: discrete: ``[N]`` uniform ``(0, 1)`` draws (inverse-CDF sampling); continuous:
            ``[N, d]`` standard normal draws.
        mask: ``[N, n]`` available actions (discrete), or ``None``.
        features: ``policy.features(obs) [N, F]`` when already computed (shared with other
            latents), else ``None``.
    """
    if features is None:
        features = policy.features(obs)
    if policy.discrete:
        return sample_from_logits(policy.dist_from_features(features, z, mask), noise)
    mean, log_std = policy.dist_from_features(features, z)
    u = mean + jnp.exp(log_std) * noise
    logp_u = gaussian_logpdf(u, mean, log_std)
    logp = logp_u - tanh_log_det(u)
    return Sample(jnp.zeros(obs.shape[0], jnp.int32), jnp.tanh(u), u, logp, logp_u)


def sample_from_logits(logits: Array, noise: Array) -> Sample:
    """The discrete draw of :func:`sample_from_noise` from its logits ``[..., n]`` (masked
    actions at ``MASK_LOGIT``) and uniform ``(0, 1)`` draws ``noise [...]`` (inverse CDF);
    for a learner that already has the logits (the discrete actor loss draws its joint
    actions from the logits it differentiates)."""
    logp_all = jax.nn.log_softmax(logits)
    cdf = jnp.cumsum(jnp.exp(logp_all), axis=-1)
    index = jnp.minimum(jnp.sum(cdf < noise[..., None] * cdf[..., -1:], axis=-1),
                        logits.shape[-1] - 1)
    onehot = jax.nn.one_hot(index, logits.shape[-1], dtype=jnp.float32)
    logp = jnp.sum(onehot * logp_all, axis=-1)
    return Sample(index.astype(jnp.int32), onehot, onehot, logp, logp)


def sample_actions(key: PRNGKey, policy: Policy, obs: Array, z: Array,
                   mask: Array | None = None) -> Sample:
    """A joint action ``a ~ pi(. | o, z)`` of all agents under one shared ``z``.

    Args:
        key: PRNG key.
        policy: the actors.
        obs: ``[N, obs_dim]``.
        z: ``[z_size]``.
        mask: ``[N, n]`` available actions (discrete), or ``None``.
    """
    n = obs.shape[0]
    if policy.discrete:
        noise = jax.random.uniform(key, (n,))
    else:
        noise = jax.random.normal(key, (n, policy.actors.action_dim))
    return sample_from_noise(policy, obs, z, noise, mask)


def _resolve_latent(policy: Policy, z) -> Array:
    if z is None or (isinstance(z, str) and z == "zero"):
        return policy.zero_latent()
    if isinstance(z, str):
        if z != "best":
            raise ValueError(f"unknown `z` {z!r}; pass an array, an int (categorical), or one "
                             f"of {EXECUTION_LATENTS}")
        if not isinstance(policy.has_best, jax.core.Tracer) and not float(policy.has_best) > 0.5:
            raise ValueError("`z='best'`: this policy has no chosen latent z* (train with "
                             "make_train, or choose one with choose_latent)")
        return eqx.error_if(policy.best_z, policy.has_best < 0.5,
                            "z='best': this policy has no chosen latent z*")
    if policy.latent == "categorical" and jnp.ndim(z) == 0:
        return jax.nn.one_hot(z, policy.z_size, dtype=jnp.float32)
    z = jnp.asarray(z, jnp.float32)
    if z.shape != (policy.z_size,):
        raise ValueError(f"`z` must be [{policy.z_size}], got shape {z.shape}")
    return z


def _is_key(x) -> bool:
    """A PRNG key: a typed key array, or a raw ``uint32[2]`` one."""
    dtype = getattr(x, "dtype", None)
    if dtype is None:
        return False
    if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return True
    return dtype == jnp.uint32 and getattr(x, "shape", None) == (2,)


def _is_params(x) -> bool:
    return isinstance(getattr(x, "policy", x), Policy)


_LEGACY = object()


def act(key: PRNGKey | None, params=None, obs=None, /, z=None, *, mask=None,
        **legacy) -> Array:
    """Decentralized actions of all agents: agent ``i`` uses only ``obs^i`` and ``z``.

    ``act(key, params, obs, z)``, the key first like every function of the library. The
    earlier order ``act(params, obs, z=None, key=None)`` still works for one release, with a
    ``DeprecationWarning`` (told apart by the first argument: a policy, not a key or
    ``None``).

    Args:
        key: a PRNG key to sample the actions, or ``None`` for the deterministic action
            (argmax, or ``tanh`` of the Gaussian mean).
        params: a :class:`~infomarl.policies.vm3ac.train.Params` or a :class:`Policy`.
        obs: dict keyed by agent name (stacked in the policy's agent order; other keys such
            as ``world_state`` are ignored) or an array ``[N, obs_dim]`` in that order.
        z: ``None`` / ``"zero"``: ``z = 0`` (the first value of a categorical latent);
            ``"best"``: the critic-chosen ``z*`` stored with the policy; an int (categorical:
            the latent value); or an array ``[z_size]`` (use :func:`shared_latent` for the
            shared-seed mode).
        mask: ``[N, n]`` bool available actions (discrete), or a dict of ``[n]`` per agent.

    Returns:
        env actions: int32 ``[N]`` (discrete) or float ``[N, d]`` in ``[low, high]``.

    Raises:
        TypeError: ``params`` is neither, or ``key`` is not a PRNG key.
        ValueError: wrong shapes, missing agents, ``z="best"`` without a chosen ``z*``.
    """
    if _is_params(key):  # the earlier order: act(params, obs, z=None, key=None)
        import warnings

        warnings.warn("vm3ac.act(params, obs, z, key) is deprecated: call "
                      "act(key, params, obs, z) (key=None for the deterministic action); the "
                      "old order goes in the next release", DeprecationWarning, stacklevel=2)
        old_key = legacy.pop("key", _LEGACY)
        if obs is not None and z is not None and old_key is not _LEGACY:
            raise TypeError("act() got the key both positionally and as key=")
        if obs is not None:  # the latent came third
            key, params, obs, z = (z if old_key is _LEGACY else old_key), key, params, obs
        else:
            key, params, obs = (None if old_key is _LEGACY else old_key), key, params
    if legacy:
        raise TypeError(f"act() got unexpected keyword arguments {sorted(legacy)}")
    if key is not None and not _is_key(key):
        raise TypeError(f"`key` must be a PRNG key (jax.random.key) or None, got "
                        f"{type(key).__name__}")
    policy = getattr(params, "policy", params)
    if not isinstance(policy, Policy):
        raise TypeError(f"`params` must be Params or Policy, got {type(params).__name__}")
    n, obs_dim = policy.num_agents, policy.obs_dim
    if isinstance(obs, dict) and policy.history > 1:
        raise ValueError(f"this policy reads each agent's last {policy.history} observations: "
                         f"pass them stacked as an array [{n}, {obs_dim}] (oldest first; see "
                         f"stack_frames), not a dict of single observations")
    if isinstance(obs, dict):
        missing = [a for a in policy.agents if a not in obs]
        if missing:
            raise ValueError(f"`obs` is missing agents {missing}")
        obs = jnp.stack([jnp.ravel(jnp.asarray(obs[a], jnp.float32)) for a in policy.agents])
    obs = jnp.asarray(obs, jnp.float32)
    if obs.ndim != 2 or obs.shape != (n, obs_dim):
        raise ValueError(f"`obs` must be [{n}, {obs_dim}], got shape {obs.shape}")
    if isinstance(mask, dict):
        mask = jnp.stack([jnp.asarray(mask[a], bool) for a in policy.agents])
    if mask is not None:
        mask = jnp.asarray(mask, bool)
        if not policy.discrete or mask.shape != (n, policy.actors.action_dim):
            raise ValueError(f"`mask` must be [{n}, {policy.actors.action_dim}] for discrete "
                             f"actions, got shape {mask.shape}")
    z = _resolve_latent(policy, z)
    if key is not None:
        smp = sample_actions(key, policy, obs, z, mask)
        return policy.to_env(smp.enc, smp.index)
    if policy.discrete:
        return jnp.argmax(policy.dist(obs, z, mask), axis=-1).astype(jnp.int32)
    mean, _ = policy.dist(obs, z)
    return policy.to_env(jnp.tanh(mean), None)
