r"""VM3-AC: variational maximum mutual information multi-agent actor-critic (and MASAC).

Centralized training, decentralized execution, for ``N`` agents with observations ``o^i``,
actions ``a^i`` and a global state ``s`` (the env's ``obs["world_state"]`` where it provides
one, the JaxMARL convention; otherwise the concatenated observations).

The algorithm, with the symbols of issue 6:

- **Objective.** The team return plus ``beta`` times the mutual information between the
  simultaneous actions of agent pairs (and the usual entropy bonus, temperature ``alpha``).
  A shared latent ``z ~ N(0, I_d)`` (``d = latent_dim``, default 8) enters every actor
  ``pi^i(a^i | o^i, z)``; that shared input is what makes the actions' MI non-zero. The MI is
  bounded below with a learned variational distribution ``q^{ij}``:
  ``I(a^i; a^j | s) >= H(pi^j(. | o^j, z)) + E[log q^{ij}(a^j | a^i, s)]``.
- **Regulariser** of one transition (:func:`mi_regularizer`)::

      R_MI = sum_j [ -log pi^j(a^j | o^j, z) + 1/(N-1) sum_{i != j} log q^{ij}(a^j | a^i, s) ]

- **Critic.** Twin centralized soft ``Q_k(s, a)``, ``k = 1, 2``, with Polyak targets
  ``Q'_k <- (1 - tau) Q'_k + tau Q_k``; target (:func:`soft_target`)::

      y = r + gamma (1 - d) [ min_k Q'_k(s', a') - alpha sum_j log pi^j(a'^j | o'^j, z')
                              + beta R_MI(s', a', z') ],   a' ~ pi(. | o', z'),  z' ~ N(0, I)

  with a fresh ``z'``; ``r`` is the team reward (the mean of the agents' rewards) and ``d``
  marks a *termination*: time-limit truncations bootstrap (the true next observation is
  stored; the learner runs ``env.step_env`` and resets itself, so the next observation of the
  transition is never the reset one). :func:`critic_loss` is ``1/2 mean_k (Q_k - y)^2``.
- **Actor** (:func:`actor_loss_continuous`, :func:`actor_loss_discrete`): maximize
  ``min_k Q_k(s, a) - alpha sum_j log pi^j + beta R_MI`` with all agents' actions sampled
  jointly from the current policies under one ``z``. Continuous actions are tanh-Gaussian and
  reparameterized. Discrete actions take, for each agent ``j``, the exact expectation over its
  own action with the others' actions sampled (their samples are constants).
- **Variational q** (:func:`variational_loss`): maximize ``E[log q^{ij}(a^j | a^i, s)]`` on
  joint samples from the current policies at replayed states. Discrete: categorical over
  ``a^j``. Continuous: a Gaussian over agent ``j``'s *pre-tanh* action ``u^j`` given the
  squashed ``a^i = tanh(u^i)``; since ``tanh`` is a bijection the MI is the same in either
  space, and in ``R_MI`` the policy term ``-log pi^j`` is then the pre-tanh Gaussian log
  density too, so both terms of the bound live in one space. The entropy bonus ``alpha`` uses
  the tanh-corrected density, in the squashed ``[-1, 1]`` action space.
- **Temperature** (:func:`temperature_loss`): ``alpha`` is fixed, or (``learn_alpha=True``)
  tuned SAC-style so that the mean per-agent policy entropy tracks ``target_entropy``.
  ``beta_mi`` is fixed.
- **Decentralized execution** (:func:`act`): each agent needs only its own observation and
  ``z``: either ``z = 0``, or every agent draws the same ``z_t`` from a shared seed,
  ``z_t = N(0, I)`` sampled with ``jax.random.fold_in(key, t)`` (:func:`shared_latent`), with
  no communication.
- **MASAC** is the same code with ``beta_mi = 0`` and ``latent_dim = 0``
  (:func:`masac_config`); the entropy regularization is kept.

Engineering: :func:`make_trainer` gives ``init(key) -> TrainState`` and
``chunk(state) -> (state, metrics)`` (``steps_per_chunk`` iterations in one ``lax.scan``:
step ``num_envs`` batched envs, add the transitions to a flashbax item buffer, then
``updates_per_step`` gradient updates); :func:`make_train` gives ``train(key)``, the scan of
all chunks, jittable and ``vmap``-able over seeds. A PettingZoo env wrapped by
:func:`infomarl.envs.pettingzoo.from_pettingzoo` runs the same jitted action and update
functions from a host loop (one env, not jittable, not vmap-able).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import flashbax as fbx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from infomarl.envs.base import Box, Discrete
from infomarl.envs.pettingzoo import PettingZooEnv
from infomarl.policies.networks import Actor, Critic, VariationalQ
from infomarl.types import Array, PRNGKey

__all__ = [
    "VM3ACConfig", "masac_config", "EnvSpec", "env_spec", "Policy", "Params", "TrainState",
    "Trainer", "Sample", "init_params", "make_trainer", "make_train", "act", "shared_latent",
    "sample_actions", "log_q_pairs", "mi_regularizer", "soft_target", "critic_loss",
    "actor_loss_continuous", "actor_loss_discrete", "variational_loss", "temperature_loss",
    "evaluate", "save_checkpoint", "load_checkpoint", "CheckpointError", "BOOTSTRAP_MODES",
]

BOOTSTRAP_MODES = ("auto", "truncation", "termination")
CHECKPOINT_FORMAT = 1


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VM3ACConfig:
    """Hyperparameters of a VM3-AC (or MASAC) run; validated on construction.

    Attributes:
        total_steps: environment transitions of the run, summed over the ``num_envs`` envs
            (rounded up to whole chunks).
        num_envs: environments stepped in parallel (1 for a PettingZoo host env).
        steps_per_chunk: iterations per jitted chunk (one iteration = one step of every env
            plus ``updates_per_step`` updates); the progress bar's and checkpoints' grain.
        updates_per_step: gradient updates per iteration.
        buffer_size: replay capacity (transitions).
        batch_size: transitions per gradient update.
        learning_starts: transitions collected with uniform random actions before learning.
        gamma: discount.
        tau: Polyak rate of the target critics.
        actor_lr, critic_lr, q_lr, alpha_lr: Adam learning rates (actors, critics,
            variational q, log temperature).
        max_grad_norm: global-norm gradient clipping.
        alpha: the (initial) entropy temperature.
        learn_alpha: tune ``alpha`` toward ``target_entropy``.
        target_entropy: per-agent entropy target (nats); ``None``: ``-d`` for continuous
            actions of length ``d``, ``0.5 log n`` for ``n`` discrete options.
        beta_mi: weight of the MI regulariser (>= 0; 0 turns it off).
        latent_dim: length of the shared latent ``z`` (0: no latent).
        hidden: hidden widths of every network.
        bootstrap: how ``dones`` are read: ``"termination"`` (no bootstrap), ``"truncation"``
            (always bootstrap: pure time limits, as in JaxMARL's MPE), or ``"auto"``: bootstrap
            where the env's infos carry ``truncated`` (PettingZoo envs do), else termination.
    """

    total_steps: int = 10_000
    num_envs: int = 8
    steps_per_chunk: int = 100
    updates_per_step: int = 1
    buffer_size: int = 100_000
    batch_size: int = 256
    learning_starts: int = 1_000
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    q_lr: float = 3e-4
    alpha_lr: float = 3e-4
    max_grad_norm: float = 10.0
    alpha: float = 0.2
    learn_alpha: bool = True
    target_entropy: float | None = None
    beta_mi: float = 0.1
    latent_dim: int = 8
    hidden: tuple[int, ...] = (64, 64)
    bootstrap: str = "auto"

    def __post_init__(self):
        for name in ("total_steps", "num_envs", "steps_per_chunk", "updates_per_step",
                     "buffer_size", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v <= 0:
                raise ValueError(f"`{name}` must be a positive integer, got {v!r}")
        for name in ("learning_starts", "latent_dim"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                raise ValueError(f"`{name}` must be a non-negative integer, got {v!r}")
        for name in ("actor_lr", "critic_lr", "q_lr", "alpha_lr", "max_grad_norm", "alpha"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"`{name}` must be a finite positive number, got {v!r}")
        if not (isinstance(self.beta_mi, int | float) and math.isfinite(self.beta_mi)
                and self.beta_mi >= 0):
            raise ValueError(f"`beta_mi` must be finite and >= 0, got {self.beta_mi!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"`gamma` must lie in [0, 1], got {self.gamma!r}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"`tau` must lie in (0, 1], got {self.tau!r}")
        if self.target_entropy is not None and not math.isfinite(self.target_entropy):
            raise ValueError(f"`target_entropy` must be finite or None, got "
                             f"{self.target_entropy!r}")
        hidden = tuple(self.hidden)
        if not hidden or any(isinstance(h, bool) or not isinstance(h, int | np.integer)
                             or h <= 0 for h in hidden):
            raise ValueError(f"`hidden` must be a non-empty tuple of positive widths, got "
                             f"{self.hidden!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in hidden))
        if self.bootstrap not in BOOTSTRAP_MODES:
            raise ValueError(f"unknown `bootstrap` {self.bootstrap!r}; choose from "
                             f"{BOOTSTRAP_MODES}")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"`batch_size` ({self.batch_size}) must not exceed `buffer_size` "
                             f"({self.buffer_size})")

    @property
    def use_mi(self) -> bool:
        """Whether the MI regulariser is on (``beta_mi > 0``)."""
        return self.beta_mi > 0

    @property
    def steps_per_chunk_total(self) -> int:
        """Transitions per chunk: ``steps_per_chunk * num_envs``."""
        return self.steps_per_chunk * self.num_envs

    @property
    def num_chunks(self) -> int:
        """Chunks of the run: ``ceil(total_steps / (steps_per_chunk * num_envs))``."""
        return -(-self.total_steps // self.steps_per_chunk_total)

    def to_dict(self) -> dict:
        """JSON-ready fields."""
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> VM3ACConfig:
        """Inverse of :meth:`to_dict` (unknown keys raise ``ValueError``)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown VM3ACConfig fields {unknown}")
        d = dict(d)
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        return cls(**d)


def masac_config(**kwargs) -> VM3ACConfig:
    """The MASAC baseline: a :class:`VM3ACConfig` with ``beta_mi = 0`` and ``latent_dim = 0``."""
    for name in ("beta_mi", "latent_dim"):
        if kwargs.get(name, 0) != 0:
            raise ValueError(f"MASAC has `{name}` = 0, got {kwargs[name]!r}")
    return VM3ACConfig(**{**kwargs, "beta_mi": 0.0, "latent_dim": 0})


# --------------------------------------------------------------------------------------------
# Environment description
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EnvSpec:
    """What the learner needs to know of an env (hashable, JSON-ready).

    Attributes:
        agents: agent names, in order (``N`` of them).
        obs_dim: flattened observation length (equal for every agent).
        state_dim: length of the critic's global state.
        world_state: whether the state is the env's ``obs["world_state"]`` (else the
            concatenated observations).
        discrete: ``Discrete`` (``True``) or ``Box`` (``False``) actions.
        action_dim: options ``n`` or action length ``d``.
        low, high: bounds of ``Box`` actions (the tanh output ``[-1, 1]`` maps onto them).
    """

    agents: tuple[str, ...]
    obs_dim: int
    state_dim: int
    world_state: bool
    discrete: bool
    action_dim: int
    low: float = -1.0
    high: float = 1.0

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["agents"] = list(self.agents)
        return d


REQUIRED_METHODS = ("reset", "step_env", "observation_space", "action_space")


def _convert_space(space, what: str):
    """Our ``Discrete``/``Box``, from ours, JaxMARL's or gymnasium's; anything else raises."""
    if isinstance(space, Discrete | Box):
        return space
    module = type(space).__module__
    if module.startswith(("jaxmarl", "gymnax", "gymnasium")):
        name = type(space).__name__
        if name == "Discrete":
            start = int(getattr(space, "start", 0))
            if start != 0:
                raise TypeError(f"unsupported {what}: Discrete with start={start}")
            return Discrete(int(space.n))
        if name == "Box":
            shape = tuple(int(s) for s in space.shape)
            low, high = np.unique(np.asarray(space.low)), np.unique(np.asarray(space.high))
            if low.size != 1 or high.size != 1:
                raise TypeError(f"unsupported {what}: a Box with per-dimension bounds")
            return Box(float(low[0]), float(high[0]), shape)
    raise TypeError(f"unsupported {what} {type(space).__name__}; VM3-AC supports Discrete and "
                    f"Box spaces")


def env_spec(env) -> EnvSpec:
    """Check ``env`` and describe it for the learner.

    Args:
        env: a JAX env with JaxMARL's functional API (``agents``, ``reset``, ``step_env``,
            ``observation_space``, ``action_space``), or a
            :class:`~infomarl.envs.pettingzoo.PettingZooEnv`.

    Raises:
        TypeError: a required method is missing, or a space is not ``Discrete``/``Box``.
        ValueError: agents with different observation sizes or action spaces, or ``Box``
            actions with infinite bounds.
    """
    required = REQUIRED_METHODS if not isinstance(env, PettingZooEnv) else ()
    missing = [m for m in required if not callable(getattr(env, m, None))]
    if missing or not hasattr(env, "agents"):
        raise TypeError(f"`env` ({type(env).__name__}) lacks the required methods "
                        f"{missing or ['agents']} of the JaxMARL functional API")
    agents = tuple(env.agents)
    if not agents:
        raise ValueError("`env` has no agents")
    acts = [_convert_space(env.action_space(a), f"action space of {a!r}") for a in agents]
    obs_spaces = [_convert_space(env.observation_space(a), f"observation space of {a!r}")
                  for a in agents]
    if any(not isinstance(s, Box) for s in obs_spaces):
        raise TypeError("unsupported observation space: VM3-AC needs Box observations")
    sizes = {int(np.prod(s.shape)) for s in obs_spaces}
    if len(sizes) != 1:
        raise ValueError(f"every agent must have the same observation size, got {sorted(sizes)}")
    if len({(type(s).__name__, getattr(s, "n", None), tuple(s.shape),
             getattr(s, "low", None), getattr(s, "high", None)) for s in acts}) != 1:
        raise ValueError("every agent must have the same action space")
    space = acts[0]
    obs_dim = sizes.pop()
    world_state, state_dim = False, obs_dim * len(agents)
    if not isinstance(env, PettingZooEnv):
        obs_shapes = jax.eval_shape(env.reset, jax.random.key(0))[0]
        if "world_state" in obs_shapes:
            world_state = True
            state_dim = int(np.prod(obs_shapes["world_state"].shape))
    if isinstance(space, Discrete):
        if space.n < 2:
            raise ValueError(f"a Discrete action space needs n >= 2, got {space.n}")
        return EnvSpec(agents, obs_dim, state_dim, world_state, True, int(space.n))
    if len(space.shape) != 1:
        raise ValueError(f"Box actions must be vectors, got shape {space.shape}")
    if not (np.isfinite(space.low) and np.isfinite(space.high) and space.high > space.low):
        raise ValueError(f"Box actions need finite bounds low < high, got [{space.low}, "
                         f"{space.high}]")
    return EnvSpec(agents, obs_dim, state_dim, world_state, False, int(space.shape[0]),
                   float(space.low), float(space.high))


def _obs_array(spec: EnvSpec, obs: dict) -> Array:
    """Observations dict -> ``[N, obs_dim]``."""
    return jnp.stack([jnp.ravel(jnp.asarray(obs[a], jnp.float32)) for a in spec.agents])


def _global_state(spec: EnvSpec, obs: dict) -> Array:
    """Observations dict -> the critic's state ``[state_dim]``."""
    if spec.world_state:
        return jnp.ravel(jnp.asarray(obs["world_state"], jnp.float32))
    return jnp.ravel(_obs_array(spec, obs))


def _default_target_entropy(spec: EnvSpec) -> float:
    return 0.5 * math.log(spec.action_dim) if spec.discrete else -float(spec.action_dim)


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Ordered pairs ``(i, j)``, ``i != j``: two int arrays ``[N (N - 1)]``."""
    p = [(i, j) for i in range(n) for j in range(n) if i != j]
    if not p:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    i, j = zip(*p, strict=True)
    return np.asarray(i, np.int32), np.asarray(j, np.int32)


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------
class Policy(eqx.Module):
    """The decentralized actors: one :class:`Actor` per agent, stacked on a leading axis ``N``.

    Attributes:
        actors: stacked actors (each leaf has a leading axis ``N``).
        discrete: categorical (``True``) or tanh-Gaussian (``False``) actions.
        latent_dim: length of ``z``.
        low, high: env bounds of ``Box`` actions.
    """

    actors: Actor
    discrete: bool = eqx.field(static=True)
    latent_dim: int = eqx.field(static=True)
    low: float = eqx.field(static=True)
    high: float = eqx.field(static=True)

    def dist(self, obs: Array, z: Array):
        """Distribution parameters for observations ``[N, obs_dim]`` and one ``z[latent_dim]``:
        logits ``[N, n]`` or ``(mean, log_std)`` each ``[N, d]``."""
        return eqx.filter_vmap(lambda actor, o: actor(o, z))(self.actors, obs)

    def to_env(self, enc: Array, index: Array) -> Array:
        """Internal actions -> env actions: option indices ``[N]``, or ``[-1, 1]`` actions
        ``[N, d]`` mapped affinely onto ``[low, high]``."""
        if self.discrete:
            return index
        return self.low + (enc + 1.0) * 0.5 * (self.high - self.low)


class Params(eqx.Module):
    """All learned parameters.

    Attributes:
        policy: the actors.
        critics: twin critics, stacked on a leading axis 2.
        target_critics: their Polyak averages.
        qnets: variational ``q^{ij}``, stacked over the ordered pairs ``(i, j)``, ``i != j``.
        log_alpha: log temperature (scalar).
    """

    policy: Policy
    critics: Critic
    target_critics: Critic
    qnets: VariationalQ
    log_alpha: Array


def init_params(key: PRNGKey, config: VM3ACConfig, spec: EnvSpec) -> Params:
    """Fresh parameters for ``spec`` (actors per agent, twin critics, q per ordered pair)."""
    key_actor, key_critic, key_q = jax.random.split(key, 3)
    n, a = spec.num_agents, spec.action_dim
    actors = eqx.filter_vmap(lambda k: Actor(spec.obs_dim, config.latent_dim, a, spec.discrete,
                                             config.hidden, key=k))(jax.random.split(key_actor,
                                                                                     n))
    critics = eqx.filter_vmap(lambda k: Critic(spec.state_dim, n * a, config.hidden, key=k))(
        jax.random.split(key_critic, 2))
    num_pairs = max(n * (n - 1), 1)
    qnets = eqx.filter_vmap(lambda k: VariationalQ(spec.state_dim, a, spec.discrete,
                                                   config.hidden, key=k))(
        jax.random.split(key_q, num_pairs))
    policy = Policy(actors, spec.discrete, config.latent_dim, spec.low, spec.high)
    return Params(policy, critics, critics, qnets,
                  jnp.asarray(math.log(config.alpha), jnp.float32))


# --------------------------------------------------------------------------------------------
# Sampling and the pieces of the losses (one transition; vmap for batches)
# --------------------------------------------------------------------------------------------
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


def _gaussian_logpdf(x, mean, log_std):
    return jnp.sum(-0.5 * ((x - mean) / jnp.exp(log_std)) ** 2 - log_std
                   - 0.5 * math.log(2 * math.pi), axis=-1)


def _tanh_log_det(u):
    """``sum log(1 - tanh(u)^2)``, computed stably."""
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def sample_from_noise(policy: Policy, obs: Array, z: Array, noise: Array) -> Sample:
    """A joint action from explicit noise (reparameterized; differentiable for Box actions).

    Args:
        policy: the actors.
        obs: ``[N, obs_dim]``.
        z: ``[latent_dim]``.
        noise: discrete: ``[N]`` uniform ``(0, 1)`` draws (inverse-CDF sampling); continuous:
            ``[N, d]`` standard normal draws.
    """
    if policy.discrete:
        logits = policy.dist(obs, z)
        logp_all = jax.nn.log_softmax(logits)
        cdf = jnp.cumsum(jnp.exp(logp_all), axis=-1)
        index = jnp.minimum(jnp.sum(cdf < noise[:, None], axis=-1), logits.shape[-1] - 1)
        onehot = jax.nn.one_hot(index, logits.shape[-1], dtype=jnp.float32)
        logp = jnp.sum(onehot * logp_all, axis=-1)
        return Sample(index.astype(jnp.int32), onehot, onehot, logp, logp)
    mean, log_std = policy.dist(obs, z)
    u = mean + jnp.exp(log_std) * noise
    logp_u = _gaussian_logpdf(u, mean, log_std)
    logp = logp_u - _tanh_log_det(u)
    return Sample(jnp.zeros(obs.shape[0], jnp.int32), jnp.tanh(u), u, logp, logp_u)


def sample_actions(key: PRNGKey, policy: Policy, obs: Array, z: Array) -> Sample:
    """A joint action ``a ~ pi(. | o, z)`` of all agents under one shared ``z``.

    Args:
        key: PRNG key.
        policy: the actors.
        obs: ``[N, obs_dim]``.
        z: ``[latent_dim]``.
    """
    n = obs.shape[0]
    if policy.discrete:
        noise = jax.random.uniform(key, (n,))
    else:
        noise = jax.random.normal(key, (n, policy.actors.action_dim))
    return sample_from_noise(policy, obs, z, noise)


def log_q_pairs(qnets: VariationalQ, state: Array, sample: Sample, pair_i, pair_j,
                discrete: bool) -> Array:
    """``log q^{ij}(a^j | a^i, s)`` for every ordered pair: ``[P]``, ``P = N (N - 1)``.

    Args:
        qnets: the variational networks stacked over pairs (same order as ``pair_i/pair_j``).
        state: ``[state_dim]``.
        sample: the joint action.
        pair_i, pair_j: int ``[P]``: the conditioning and the predicted agent of each pair.
        discrete: categorical ``q`` over one-hot options, or Gaussian over pre-tanh actions.
    """
    cond = sample.enc[pair_i]
    out = eqx.filter_vmap(lambda q, c: q(state, c))(qnets, cond)
    if discrete:
        return jnp.sum(sample.enc[pair_j] * jax.nn.log_softmax(out), axis=-1)
    mean, log_std = out
    return _gaussian_logpdf(sample.pre[pair_j], mean, log_std)


def mi_regularizer(logp_mi: Array, log_q: Array, num_agents: int) -> Array:
    """``R_MI = sum_j -log pi^j(a^j) + 1/(N-1) sum_{i != j} log q^{ij}(a^j | a^i, s)``.

    Args:
        logp_mi: ``[..., N]`` policy log densities (in ``q``'s space).
        log_q: ``[..., P]`` variational log densities of the ordered pairs.
        num_agents: ``N``.

    Returns:
        ``[...]``: the per-transition lower-bound estimate (nats, summed over agents ``j``).
    """
    return -jnp.sum(logp_mi, axis=-1) + jnp.sum(log_q, axis=-1) / max(num_agents - 1, 1)


def soft_target(q_next: Array, logp_next: Array, r_mi_next: Array, reward: Array,
                terminated: Array, *, gamma: float, alpha, beta: float) -> Array:
    """The critic target ``y = r + gamma (1 - d) [min_k Q'_k - alpha sum_j log pi^j + beta R_MI]``.

    Args:
        q_next: ``[B, 2]`` target critics at ``(s', a')``.
        logp_next: ``[B, N]`` ``log pi^j(a'^j | o'^j, z')``.
        r_mi_next: ``[B]`` ``R_MI(s', a', z')``.
        reward: ``[B]`` team rewards.
        terminated: ``[B]`` 1.0 where the episode terminated (no bootstrap).
        gamma, alpha, beta: discount, temperature, MI weight.

    Returns:
        ``[B]`` targets.
    """
    soft_v = jnp.min(q_next, axis=-1) - alpha * jnp.sum(logp_next, axis=-1) + beta * r_mi_next
    return reward + gamma * (1.0 - terminated) * soft_v


def _q_values(critics: Critic, state: Array, enc: Array) -> Array:
    """``[2]`` twin values of one ``(s, a)``; ``enc`` is ``[N, A]``."""
    return eqx.filter_vmap(lambda c: c(state, enc))(critics)


def critic_loss(critics: Critic, state: Array, enc: Array, target: Array) -> Array:
    """``1/2 mean_{b,k} (Q_k(s_b, a_b) - y_b)^2``.

    Args:
        critics: twin critics.
        state: ``[B, state_dim]``.
        enc: ``[B, N, A]`` encoded joint actions (one-hot, or ``[-1, 1]``).
        target: ``[B]`` targets ``y`` (treated as constants).
    """
    q = jax.vmap(lambda s, a: _q_values(critics, s, a))(state, enc)
    return 0.5 * jnp.mean((q - jax.lax.stop_gradient(target)[:, None]) ** 2)


def actor_loss_continuous(policy: Policy, critics: Critic, qnets: VariationalQ, obs: Array,
                          state: Array, z: Array, noise: Array, *, alpha, beta: float,
                          use_mi: bool) -> Array:
    """Reparameterized actor loss, ``-mean_b [min_k Q_k(s, a) - alpha sum_j log pi^j +
    beta R_MI]``, all agents' actions drawn jointly under one ``z`` per transition.

    Args:
        policy: the actors (differentiated).
        critics, qnets: held fixed by the caller (only ``policy`` is differentiated).
        obs: ``[B, N, obs_dim]``; state: ``[B, state_dim]``; z: ``[B, latent_dim]``;
        noise: ``[B, N, d]`` standard normal draws.
        alpha, beta: temperature and MI weight; use_mi: include ``R_MI``.
    """
    n = obs.shape[1]
    pair_i, pair_j = _pairs(n)

    def one(o, s, zz, eps):
        smp = sample_from_noise(policy, o, zz, eps)
        q = jnp.min(_q_values(critics, s, smp.enc))
        value = q - alpha * jnp.sum(smp.logp)
        if use_mi:
            value = value + beta * mi_regularizer(
                smp.logp_mi, log_q_pairs(qnets, s, smp, pair_i, pair_j, False), n)
        return -value

    return jnp.mean(jax.vmap(one)(obs, state, z, noise))


def actor_loss_discrete(policy: Policy, critics: Critic, qnets: VariationalQ, obs: Array,
                        state: Array, z: Array, index: Array, *, alpha, beta: float,
                        use_mi: bool) -> Array:
    """Discrete actor loss with the exact expectation over each agent's own action.

    For agent ``j`` with the others' sampled options ``a^{-j}`` held fixed::

        L_j = sum_c pi^j(c) [ (alpha + beta) log pi^j(c) - min_k Q_k(s, c, a^{-j})
              - beta/(N-1) ( sum_{i != j} log q^{ij}(c | a^i, s)
                             + sum_{k != j} log q^{jk}(a^k | c, s) ) ]

    (the ``beta`` terms only where ``use_mi``); the loss is ``mean_b sum_j L_j``: the negated
    objective up to terms that do not depend on ``pi^j``.

    Args:
        obs: ``[B, N, obs_dim]``; state: ``[B, state_dim]``; z: ``[B, latent_dim]``;
        index: ``[B, N]`` sampled options of the current policies (constants).
    """
    n = obs.shape[1]
    pair_i, pair_j = _pairs(n)

    def one(o, s, zz, idx):
        logits = policy.dist(o, zz)
        k = logits.shape[-1]
        logp = jax.nn.log_softmax(logits)  # [N, K]
        base = jax.nn.one_hot(idx, k, dtype=jnp.float32)  # [N, K]
        # Joint actions with agent j playing c: [N (j), K (c), N, K].
        cand = jnp.broadcast_to(base, (n, k, n, k))
        own = jnp.eye(n, dtype=bool)[:, None, :, None]
        cand = jnp.where(own, jnp.eye(k, dtype=jnp.float32)[None, :, None, :], cand)
        q = jax.vmap(jax.vmap(lambda e: jnp.min(_q_values(critics, s, e))))(cand)  # [N, K]
        coef = alpha + (beta if use_mi else 0.0)
        per = coef * logp - q
        if use_mi:
            def lq(e):
                smp = Sample(jnp.argmax(e, -1), e, e, jnp.zeros(n), jnp.zeros(n))
                return log_q_pairs(qnets, s, smp, pair_i, pair_j, True)

            lqs = jax.vmap(jax.vmap(lq))(cand)  # [N, K, P]
            involved = ((pair_i[None, :] == np.arange(n)[:, None])
                        | (pair_j[None, :] == np.arange(n)[:, None]))  # [N, P]
            per = per - beta / max(n - 1, 1) * jnp.sum(jnp.where(involved[:, None, :], lqs,
                                                                 0.0), -1)
        return jnp.sum(jnp.exp(logp) * per)

    return jnp.mean(jax.vmap(one)(obs, state, z, index))


def variational_loss(qnets: VariationalQ, state: Array, sample: Sample, discrete: bool) -> Array:
    """``-mean_{b, (i,j)} log q^{ij}(a^j_b | a^i_b, s_b)`` on given joint samples.

    Args:
        state: ``[B, state_dim]``.
        sample: a batch of joint samples (:class:`Sample` with leading axis ``B``; treated as
            constants).
    """
    n = sample.enc.shape[1]
    pair_i, pair_j = _pairs(n)
    sample = jax.lax.stop_gradient(sample)
    lq = jax.vmap(lambda s, smp: log_q_pairs(qnets, s, smp, pair_i, pair_j, discrete))(
        state, sample)
    return -jnp.mean(lq)


def temperature_loss(log_alpha: Array, entropy: Array, target_entropy: float) -> Array:
    """SAC temperature loss ``log_alpha * (H - H_target)``: descending it raises ``alpha``
    when the mean per-agent entropy ``H`` (a constant) is below the target."""
    return log_alpha * (jax.lax.stop_gradient(jnp.mean(entropy)) - target_entropy)


# --------------------------------------------------------------------------------------------
# Decentralized execution
# --------------------------------------------------------------------------------------------
def shared_latent(key: PRNGKey, t, latent_dim: int) -> Array:
    """The shared latent ``z_t ~ N(0, I)`` drawn with ``fold_in(key, t)``.

    Every agent holding the same ``key`` computes the same ``z_t`` at step ``t`` without
    communicating.

    Returns:
        ``[latent_dim]``.
    """
    return jax.random.normal(jax.random.fold_in(key, t), (latent_dim,))


def act(params, obs, z=None, key: PRNGKey | None = None) -> Array:
    """Decentralized actions of all agents: agent ``i`` uses only ``obs^i`` and ``z``.

    Args:
        params: a :class:`Params` or a :class:`Policy`.
        obs: dict keyed by agent (in the policy's agent order) or an array ``[N, obs_dim]``.
        z: ``[latent_dim]`` shared latent; ``None`` is ``z = 0``. Use
            :func:`shared_latent` for the shared-seed mode.
        key: ``None``: the deterministic action (argmax, or ``tanh`` of the Gaussian mean);
            else a sample.

    Returns:
        env actions: int32 ``[N]`` (discrete) or float ``[N, d]`` in ``[low, high]``.
    """
    policy = params.policy if isinstance(params, Params) else params
    if not isinstance(policy, Policy):
        raise TypeError(f"`params` must be Params or Policy, got {type(params).__name__}")
    if isinstance(obs, dict):
        obs = jnp.stack([jnp.ravel(jnp.asarray(v, jnp.float32)) for k, v in obs.items()
                         if k != "world_state"])
    obs = jnp.asarray(obs, jnp.float32)
    n = jax.tree.leaves(policy.actors)[0].shape[0]
    obs_dim = policy.actors.net.layers[0].in_features - policy.latent_dim
    if obs.ndim != 2 or obs.shape != (n, obs_dim):
        raise ValueError(f"`obs` must be [{n}, {obs_dim}], got shape {obs.shape}")
    z = jnp.zeros(policy.latent_dim) if z is None else jnp.asarray(z, jnp.float32)
    if z.shape != (policy.latent_dim,):
        raise ValueError(f"`z` must be [{policy.latent_dim}], got shape {z.shape}")
    if key is not None:
        smp = sample_actions(key, policy, obs, z)
        return policy.to_env(smp.enc, smp.index)
    if policy.discrete:
        index = jnp.argmax(policy.dist(obs, z), axis=-1).astype(jnp.int32)
        return index
    mean, _ = policy.dist(obs, z)
    return policy.to_env(jnp.tanh(mean), None)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
class OptStates(NamedTuple):
    actor: Any
    critic: Any
    q: Any
    alpha: Any


class TrainState(NamedTuple):
    """The whole state of a run (a pytree; one seed).

    Attributes:
        params: :class:`Params`.
        opt: Adam states of actors, critics, q and temperature.
        buffer: the flashbax buffer state.
        env_state: batched env states ``[num_envs]`` (``None`` for a host env).
        obs: batched observation dicts.
        episode_return: ``[num_envs]`` running per-agent return of the current episodes.
        key: the run's PRNG key.
        iteration: iterations done (int32).
    """

    params: Params
    opt: OptStates
    buffer: Any
    env_state: Any
    obs: Any
    episode_return: Array
    key: Array
    iteration: Array


class Trainer(NamedTuple):
    """What :func:`make_trainer` builds.

    Attributes:
        init: ``init(key) -> TrainState`` (jittable for JAX envs).
        chunk: ``chunk(state) -> (state, metrics)``: ``steps_per_chunk`` iterations; metrics
            are scalars: ``env_steps`` (cumulative transitions), ``episodes`` and
            ``mean_return`` (mean per-agent return of the episodes completed in the chunk,
            NaN if none), ``critic_loss``, ``actor_loss``, ``q_loss``, ``alpha``, ``mi``
            (mean ``R_MI`` estimate on the batches; 0 without MI), ``entropy``.
        num_chunks: chunks in ``config.total_steps``.
        spec: the :class:`EnvSpec`.
        config: the config.
        host: whether ``chunk`` is a host loop (PettingZoo env): then neither function is
            jittable or vmap-able.
    """

    init: Any
    chunk: Any
    num_chunks: int
    spec: EnvSpec
    config: VM3ACConfig
    host: bool


def _optimizers(config: VM3ACConfig):
    def opt(lr):
        return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr))

    return opt(config.actor_lr), opt(config.critic_lr), opt(config.q_lr), optax.adam(
        config.alpha_lr)


def _item_template(spec: EnvSpec) -> dict:
    n, o = spec.num_agents, spec.obs_dim
    action = (jnp.zeros((n,), jnp.int32) if spec.discrete
              else jnp.zeros((n, spec.action_dim), jnp.float32))
    item = {"obs": jnp.zeros((n, o), jnp.float32), "action": action,
            "reward": jnp.zeros((), jnp.float32), "terminated": jnp.zeros((), jnp.float32),
            "next_obs": jnp.zeros((n, o), jnp.float32)}
    if spec.world_state:
        item["state"] = jnp.zeros((spec.state_dim,), jnp.float32)
        item["next_state"] = jnp.zeros((spec.state_dim,), jnp.float32)
    return item


def _batch_states(spec: EnvSpec, batch: dict, prefix: str) -> Array:
    if spec.world_state:
        return batch[prefix + "state"]
    return batch[prefix + "obs"].reshape(batch[prefix + "obs"].shape[0], -1)


def _encode(spec: EnvSpec, action: Array) -> Array:
    """Stored actions (``[..., N]`` ints, ``[..., N, d]`` in [-1, 1]) -> ``[..., N, A]``."""
    if spec.discrete:
        return jax.nn.one_hot(action, spec.action_dim, dtype=jnp.float32)
    return action


def _make_update(config: VM3ACConfig, spec: EnvSpec):
    """The gradient update ``update(key, params, opt, batch) -> (params, opt, losses)``."""
    opt_actor, opt_critic, opt_q, opt_alpha = _optimizers(config)
    n, use_mi, beta = spec.num_agents, config.use_mi, float(config.beta_mi)
    pair_i, pair_j = _pairs(n)
    target_entropy = (_default_target_entropy(spec) if config.target_entropy is None
                      else float(config.target_entropy))
    d = config.latent_dim

    def r_mi(qnets, states, samples):
        lq = jax.vmap(lambda s, smp: log_q_pairs(qnets, s, smp, pair_i, pair_j,
                                                 spec.discrete))(states, samples)
        return mi_regularizer(samples.logp_mi, lq, n)

    def sample_batch(key, policy, obs):
        key_z, key_a = jax.random.split(key)
        b = obs.shape[0]
        z = jax.random.normal(key_z, (b, d))
        samples = jax.vmap(lambda k, o, zz: sample_actions(k, policy, o, zz))(
            jax.random.split(key_a, b), obs, z)
        return z, samples

    def update(key, params: Params, opt: OptStates, batch: dict):
        key_next, key_actor, key_q = jax.random.split(key, 3)
        alpha = jnp.exp(params.log_alpha)
        obs, next_obs = batch["obs"], batch["next_obs"]
        states = _batch_states(spec, batch, "")
        next_states = _batch_states(spec, batch, "next_")
        b = obs.shape[0]

        # Critic.
        _, nxt = sample_batch(key_next, params.policy, next_obs)
        q_next = jax.vmap(lambda s, e: _q_values(params.target_critics, s, e))(next_states,
                                                                              nxt.enc)
        r_mi_next = r_mi(params.qnets, next_states, nxt) if use_mi else jnp.zeros(b)
        y = soft_target(q_next, nxt.logp, r_mi_next, batch["reward"], batch["terminated"],
                        gamma=config.gamma, alpha=alpha, beta=beta)
        y = jax.lax.stop_gradient(y)
        enc = _encode(spec, batch["action"])
        c_loss, c_grads = jax.value_and_grad(critic_loss)(params.critics, states, enc, y)
        c_upd, c_opt = opt_critic.update(c_grads, opt.critic, params.critics)
        critics = optax.apply_updates(params.critics, c_upd)

        # Actor, under the updated critics.
        key_z, key_noise = jax.random.split(key_actor)
        z = jax.random.normal(key_z, (b, d))
        if spec.discrete:
            cur = jax.vmap(lambda k, o, zz: sample_actions(k, params.policy, o, zz))(
                jax.random.split(key_noise, b), obs, z)
            a_loss, a_grads = jax.value_and_grad(actor_loss_discrete)(
                params.policy, critics, params.qnets, obs, states, z, cur.index,
                alpha=alpha, beta=beta, use_mi=use_mi)
            probs = jax.vmap(lambda o, zz: jax.nn.softmax(params.policy.dist(o, zz)))(obs, z)
            entropy = -jnp.sum(probs * jnp.log(jnp.clip(probs, 1e-12)), -1)  # [B, N]
        else:
            noise = jax.random.normal(key_noise, (b, n, spec.action_dim))
            a_loss, a_grads = jax.value_and_grad(actor_loss_continuous)(
                params.policy, critics, params.qnets, obs, states, z, noise,
                alpha=alpha, beta=beta, use_mi=use_mi)
            cur = jax.vmap(lambda o, zz, e: sample_from_noise(params.policy, o, zz, e))(
                obs, z, noise)
            entropy = -cur.logp
        a_upd, a_opt = opt_actor.update(a_grads, opt.actor, params.policy)
        policy = optax.apply_updates(params.policy, a_upd)

        # Variational q on joint samples of the current policies.
        if use_mi:
            _, smp = sample_batch(key_q, params.policy, obs)
            q_loss, q_grads = jax.value_and_grad(variational_loss)(params.qnets, states, smp,
                                                                   spec.discrete)
            q_upd, q_opt = opt_q.update(q_grads, opt.q, params.qnets)
            qnets = optax.apply_updates(params.qnets, q_upd)
            mi = jnp.mean(r_mi(params.qnets, states, cur))
        else:
            q_loss, q_opt, qnets, mi = jnp.zeros(()), opt.q, params.qnets, jnp.zeros(())

        # Temperature.
        if config.learn_alpha:
            t_grad = jax.grad(temperature_loss)(params.log_alpha, entropy, target_entropy)
            t_upd, t_opt = opt_alpha.update(t_grad, opt.alpha, params.log_alpha)
            log_alpha = optax.apply_updates(params.log_alpha, t_upd)
        else:
            t_opt, log_alpha = opt.alpha, params.log_alpha

        target = jax.tree.map(lambda t, c: (1 - config.tau) * t + config.tau * c,
                              params.target_critics, critics)
        new = Params(policy, critics, target, qnets, log_alpha)
        losses = {"critic_loss": c_loss, "actor_loss": a_loss, "q_loss": q_loss,
                  "alpha": jnp.exp(log_alpha), "mi": mi, "entropy": jnp.mean(entropy)}
        return new, OptStates(a_opt, c_opt, q_opt, t_opt), losses

    return update


LOSS_NAMES = ("critic_loss", "actor_loss", "q_loss", "alpha", "mi", "entropy")


def _behaviour(config: VM3ACConfig, spec: EnvSpec):
    """``behaviour(key, policy, obs [E, N, O], explore) -> (stored [E, ...], env [E, ...])``."""
    d = config.latent_dim

    def one(key, policy, obs, explore):
        key_z, key_a, key_u = jax.random.split(key, 3)
        z = jax.random.normal(key_z, (d,))
        smp = sample_actions(key_a, policy, obs, z)
        n = obs.shape[0]
        if spec.discrete:
            rnd = jax.random.randint(key_u, (n,), 0, spec.action_dim)
            index = jnp.where(explore, rnd, smp.index).astype(jnp.int32)
            return index, index
        rnd = jax.random.uniform(key_u, (n, spec.action_dim), minval=-1.0, maxval=1.0)
        enc = jnp.where(explore, rnd, smp.enc)
        return enc, policy.to_env(enc, None)

    def behaviour(key, policy, obs, explore):
        keys = jax.random.split(key, obs.shape[0])
        return jax.vmap(one, in_axes=(0, None, 0, None))(keys, policy, obs, explore)

    return behaviour


def _terminated(config: VM3ACConfig, dones, infos) -> Array:
    done = jnp.asarray(dones["__all__"], jnp.float32)
    if config.bootstrap == "truncation":
        return jnp.zeros_like(done)
    if config.bootstrap == "auto" and isinstance(infos, dict) and "truncated" in infos:
        trunc = jnp.asarray(infos["truncated"], jnp.float32)
        trunc = jnp.max(trunc.reshape(trunc.shape[0], -1), axis=-1) if trunc.ndim > 1 else trunc
        return done * (1.0 - trunc)
    return done


def _make_learn(config: VM3ACConfig, spec: EnvSpec, buffer):
    """``learn(key, params, opt, buffer_state, allowed) -> (params, opt, losses)``."""
    update = _make_update(config, spec)

    def learn(key, params, opt, buffer_state, allowed):
        def body(carry, k):
            params, opt = carry
            key_sample, key_update = jax.random.split(k)
            batch = buffer.sample(buffer_state, key_sample).experience
            params, opt, losses = update(key_update, params, opt, batch)
            return (params, opt), losses

        def run(args):
            params, opt = args
            (params, opt), losses = jax.lax.scan(body, (params, opt),
                                                 jax.random.split(key, config.updates_per_step))
            return params, opt, jax.tree.map(lambda x: jnp.mean(x).astype(jnp.float32), losses)

        def skip(args):
            params, opt = args
            zeros = {k: jnp.zeros((), jnp.float32) for k in LOSS_NAMES}
            zeros["alpha"] = jnp.exp(params.log_alpha).astype(jnp.float32)
            return params, opt, zeros

        ok = allowed & buffer.can_sample(buffer_state)
        return jax.lax.cond(ok, run, skip, (params, opt))

    return learn


def _summarize(step_metrics: dict, iteration, config: VM3ACConfig) -> dict:
    count = jnp.sum(step_metrics["episodes"])
    total = jnp.sum(step_metrics["return_sum"])
    learned = jnp.maximum(jnp.sum(step_metrics["learned"]), 1.0)
    out = {"env_steps": (iteration * config.num_envs).astype(jnp.int32),
           "episodes": count.astype(jnp.int32),
           "mean_return": jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)}
    for k in LOSS_NAMES:
        out[k] = jnp.sum(step_metrics[k] * step_metrics["learned"]) / learned
    return out


def make_trainer(config: VM3ACConfig, env) -> Trainer:
    """Build the chunked training functions for ``env``.

    Args:
        config: a :class:`VM3ACConfig`.
        env: a JAX env with the JaxMARL functional API (ours, or JaxMARL's), or a
            :class:`~infomarl.envs.pettingzoo.PettingZooEnv` (host loop; ``num_envs`` must
            be 1).

    Returns:
        a :class:`Trainer`.

    Raises:
        TypeError / ValueError: see :func:`env_spec`; a bad ``config``.
    """
    if not isinstance(config, VM3ACConfig):
        raise TypeError(f"`config` must be a VM3ACConfig, got {type(config).__name__}")
    spec = env_spec(env)
    host = isinstance(env, PettingZooEnv)
    if host and config.num_envs != 1:
        raise ValueError(f"a PettingZoo env is one host env: `num_envs` must be 1, got "
                         f"{config.num_envs}")
    buffer = fbx.make_item_buffer(max_length=config.buffer_size, min_length=config.batch_size,
                                  sample_batch_size=config.batch_size, add_sequences=False,
                                  add_batches=True)
    opt_actor, opt_critic, opt_q, opt_alpha = _optimizers(config)
    behaviour = _behaviour(config, spec)
    learn = _make_learn(config, spec, buffer)
    e = config.num_envs
    start_iters = -(-config.learning_starts // e)
    template = _item_template(spec)

    def init_learner(key):
        key_params, key_run = jax.random.split(key)
        params = init_params(key_params, config, spec)
        opt = OptStates(opt_actor.init(params.policy), opt_critic.init(params.critics),
                        opt_q.init(params.qnets), opt_alpha.init(params.log_alpha))
        return params, opt, buffer.init(_item_template(spec)), key_run

    def make_item(obs, next_obs, action, rewards, terminated):
        item = {"obs": jax.vmap(lambda o: _obs_array(spec, o))(obs), "action": action,
                "reward": jnp.mean(jnp.stack([jnp.asarray(rewards[a], jnp.float32)
                                              for a in spec.agents]), axis=0),
                "terminated": terminated,
                "next_obs": jax.vmap(lambda o: _obs_array(spec, o))(next_obs)}
        if spec.world_state:
            item["state"] = jax.vmap(lambda o: _global_state(spec, o))(obs)
            item["next_state"] = jax.vmap(lambda o: _global_state(spec, o))(next_obs)
        # The buffer's dtypes (float32 / int32), also under JAX_ENABLE_X64.
        return jax.tree.map(lambda x, t: jnp.asarray(x).astype(t.dtype), item, template)

    if host:
        return _host_trainer(config, env, spec, buffer, behaviour, learn, init_learner,
                             make_item)

    def init(key):
        params, opt, buffer_state, key_run = init_learner(key)
        key_run, key_reset = jax.random.split(key_run)
        obs, env_state = jax.vmap(env.reset)(jax.random.split(key_reset, e))
        return TrainState(params, opt, buffer_state, env_state, obs, jnp.zeros(e, jnp.float32),
                          key_run, jnp.zeros((), jnp.int32))

    def iteration(state: TrainState, _):
        key, key_act, key_step, key_reset, key_learn = jax.random.split(state.key, 5)
        obs_arr = jax.vmap(lambda o: _obs_array(spec, o))(state.obs)
        explore = state.iteration < start_iters
        stored, env_actions = behaviour(key_act, state.params.policy, obs_arr, explore)
        actions = {a: env_actions[:, i] for i, a in enumerate(spec.agents)}
        next_obs, next_env, rewards, dones, infos = jax.vmap(env.step_env)(
            jax.random.split(key_step, e), state.env_state, actions)
        reset_obs, reset_env = jax.vmap(env.reset)(jax.random.split(key_reset, e))
        done = jnp.asarray(dones["__all__"], bool)
        item = make_item(state.obs, next_obs, stored, rewards,
                         _terminated(config, dones, infos))
        buffer_state = buffer.add(state.buffer, item)

        def pick(a, b):
            return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

        env_state = jax.tree.map(pick, reset_env, next_env)
        obs = jax.tree.map(pick, reset_obs, next_obs)
        ep_ret = state.episode_return + item["reward"]
        returns_done = jnp.sum(jnp.where(done, ep_ret, 0.0))
        ep_ret = jnp.where(done, 0.0, ep_ret)

        params, opt, losses = learn(key_learn, state.params, state.opt, buffer_state,
                                    ~explore)
        learned = (~explore & buffer.can_sample(buffer_state)).astype(jnp.float32)
        new = TrainState(params, opt, buffer_state, env_state, obs, ep_ret, key,
                         state.iteration + 1)
        metrics = {"episodes": jnp.sum(done).astype(jnp.float32), "return_sum": returns_done,
                   "learned": learned, **losses}
        return new, metrics

    def chunk(state: TrainState):
        state, m = jax.lax.scan(iteration, state, None, length=config.steps_per_chunk)
        return state, _summarize(m, state.iteration, config)

    return Trainer(init, chunk, config.num_chunks, spec, config, False)


def _host_trainer(config, env, spec, buffer, behaviour, learn, init_learner, make_item):
    """The PettingZoo host loop around the same jitted action and update functions."""
    start_iters = config.learning_starts
    behaviour_jit = jax.jit(behaviour)

    @jax.jit
    def post_step(key, params, opt, buffer_state, item, allowed):
        buffer_state = buffer.add(buffer_state, item)
        params, opt, losses = learn(key, params, opt, buffer_state, allowed)
        learned = (allowed & buffer.can_sample(buffer_state)).astype(jnp.float32)
        return params, opt, buffer_state, losses, learned

    def batched(obs):
        return {a: jnp.asarray(obs[a], jnp.float32)[None] for a in spec.agents}

    def init(key):
        params, opt, buffer_state, key_run = init_learner(key)
        key_run, key_seed = jax.random.split(key_run)
        seed = int(jax.random.randint(key_seed, (), 0, 2**31 - 1))
        obs = batched(env.reset(seed=seed))
        return TrainState(params, opt, buffer_state, None, obs, jnp.zeros(1, jnp.float32),
                          key_run, jnp.zeros((), jnp.int32))

    def chunk(state: TrainState):
        params, opt, buffer_state, obs = state.params, state.opt, state.buffer, state.obs
        key, ep_ret, it = state.key, float(state.episode_return[0]), int(state.iteration)
        rows = []
        for _ in range(config.steps_per_chunk):
            key, key_act, key_learn, key_seed = jax.random.split(key, 4)
            explore = it < start_iters
            obs_arr = jax.vmap(lambda o: _obs_array(spec, o))(obs)
            stored, env_actions = behaviour_jit(key_act, params.policy, obs_arr, explore)
            env_actions = np.asarray(env_actions)[0]
            next_obs, rewards, done, truncated = env.step(
                {a: env_actions[i] for i, a in enumerate(spec.agents)})
            terminated = done and not (truncated and config.bootstrap == "auto")
            if config.bootstrap == "truncation":
                terminated = False
            item = make_item(obs, batched(next_obs), stored,
                             {a: jnp.asarray([rewards[a]], jnp.float32) for a in spec.agents},
                             jnp.asarray([float(terminated)], jnp.float32))
            params, opt, buffer_state, losses, learned = post_step(
                key_learn, params, opt, buffer_state, item, jnp.asarray(not explore))
            ep_ret += float(item["reward"][0])
            finished = 0.0
            if done:
                finished, ep_ret = ep_ret, 0.0
                next_obs = env.reset(seed=int(jax.random.randint(key_seed, (), 0, 2**31 - 1)))
            obs = batched(next_obs)
            it += 1
            rows.append({"episodes": float(done), "return_sum": finished,
                         "learned": float(learned), **{k: float(v) for k, v in losses.items()}})
        m = {k: jnp.asarray([r[k] for r in rows], jnp.float32) for k in rows[0]}
        new = TrainState(params, opt, buffer_state, None, obs,
                         jnp.asarray([ep_ret], jnp.float32), key, jnp.asarray(it, jnp.int32))
        return new, _summarize(m, new.iteration, config)

    return Trainer(init, chunk, config.num_chunks, spec, config, True)


def make_train(config: VM3ACConfig, env):
    """The whole run as one function ``train(key) -> (TrainState, metrics)``.

    For a JAX env ``train`` is pure: ``jax.jit(train)`` compiles the run once and
    ``jax.vmap(train)(keys)`` runs several seeds; metrics are arrays ``[num_chunks]`` (see
    :class:`Trainer`). For a PettingZoo env it is a host loop (neither jittable nor
    vmap-able).

    Example:
        >>> from infomarl.envs import MatrixGame
        >>> cfg = VM3ACConfig(total_steps=64, num_envs=4, steps_per_chunk=8, batch_size=8,
        ...                   buffer_size=64, learning_starts=16, hidden=(8,), latent_dim=2)
        >>> state, metrics = jax.jit(make_train(cfg, MatrixGame("climbing")))(
        ...     jax.random.key(0))
        >>> metrics["env_steps"].tolist()
        [32, 64]
    """
    trainer = make_trainer(config, env)

    if trainer.host:
        def train_host(key):
            state = trainer.init(key)
            rows = []
            for _ in range(trainer.num_chunks):
                state, m = trainer.chunk(state)
                rows.append(m)
            return state, {k: jnp.stack([r[k] for r in rows]) for k in rows[0]}

        return train_host

    def train(key):
        state = trainer.init(key)
        return jax.lax.scan(lambda s, _: trainer.chunk(s), state, None,
                            length=trainer.num_chunks)

    return train


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------
EVAL_MODES = ("zero", "shared", "sample")


def _choose(policy: Policy, mode: str, key_t, seed_key, t, obs_arr):
    """The evaluation action of one step under ``mode`` (see :func:`evaluate`)."""
    d = policy.latent_dim
    if mode == "zero":
        return act(policy, obs_arr, jnp.zeros(d))
    if mode == "shared":
        return act(policy, obs_arr, shared_latent(seed_key, t, d))
    key_z, key_a = jax.random.split(key_t)
    return act(policy, obs_arr, jax.random.normal(key_z, (d,)), key=key_a)


def evaluate(key: PRNGKey, policy: Policy, env, num_episodes: int, *, mode: str = "zero",
             max_steps: int = 10_000) -> Array:
    """Per-agent returns of ``num_episodes`` episodes under decentralized execution.

    Args:
        key: PRNG key (env randomness; in ``"shared"`` mode also the agents' common seed).
        policy: the actors.
        env: a JAX env (episodes run in parallel, until every one ended or ``max_steps``) or
            a :class:`~infomarl.envs.pettingzoo.PettingZooEnv` (host loop).
        num_episodes: episodes.
        mode: ``"zero"`` (``z = 0``, deterministic actions), ``"shared"`` (``z_t`` from the
            shared seed, deterministic given ``z_t``), ``"sample"`` (``z ~ N(0, I)`` each step
            and sampled actions: the training-time behaviour).
        max_steps: cap on the steps of an episode.

    Returns:
        float32 ``[num_episodes]``: each episode's return averaged over agents.
    """
    if mode not in EVAL_MODES:
        raise ValueError(f"unknown `mode` {mode!r}; choose from {EVAL_MODES}")
    if isinstance(num_episodes, bool) or not isinstance(num_episodes, int) or num_episodes <= 0:
        raise ValueError(f"`num_episodes` must be a positive integer, got {num_episodes!r}")
    spec = env_spec(env)

    if isinstance(env, PettingZooEnv):
        choose_jit = eqx.filter_jit(_choose)
        out = []
        for ep in range(num_episodes):
            key, key_seed, key_shared = jax.random.split(key, 3)
            obs = env.reset(seed=int(jax.random.randint(key_seed, (), 0, 2**31 - 1)))
            total, done, t = 0.0, False, 0
            while not done and t < max_steps:
                key, key_t = jax.random.split(key)
                a = np.asarray(choose_jit(policy, mode, key_t, key_shared, t,
                                          _obs_array(spec, obs)))
                obs, rewards, done, _ = env.step({ag: a[i] for i, ag in enumerate(spec.agents)})
                total += float(np.mean([rewards[ag] for ag in spec.agents]))
                t += 1
            out.append(total)
            del ep
        return jnp.asarray(out, jnp.float32)

    return _evaluate_jax(jax.random.split(key, num_episodes), policy, env, spec, mode,
                         int(max_steps))


@eqx.filter_jit
def _evaluate_jax(keys, policy: Policy, env, spec: EnvSpec, mode: str, max_steps: int):
    """Episodes of a JAX env in parallel (one compilation per env, policy shape and mode)."""

    def choose(key_t, seed_key, t, obs_arr):
        return _choose(policy, mode, key_t, seed_key, t, obs_arr)

    def episode(key):
        key_reset, key_shared, key_loop = jax.random.split(key, 3)
        obs, state = env.reset(key_reset)

        def cond(c):
            return (~c[4]) & (c[0] < max_steps)

        def body(c):
            t, obs, state, total, _, k = c
            k, key_t, key_step = jax.random.split(k, 3)
            a = choose(key_t, key_shared, t, _obs_array(spec, obs))
            obs, state, rewards, dones, _ = env.step(
                key_step, state, {ag: a[i] for i, ag in enumerate(spec.agents)})
            r = jnp.mean(jnp.stack([jnp.asarray(rewards[ag], jnp.float32)
                                    for ag in spec.agents]))
            return t + 1, obs, state, total + r, jnp.asarray(dones["__all__"], bool), k

        init = (jnp.zeros((), jnp.int32), obs, state, jnp.zeros((), jnp.float32),
                jnp.zeros((), bool), key_loop)
        return jax.lax.while_loop(cond, body, init)[3]

    return jax.vmap(episode)(keys)


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------
class CheckpointError(ValueError):
    """A checkpoint is missing, corrupted, or does not match the run it is loaded into."""


def _is_key(x) -> bool:
    return (isinstance(x, jax.Array | jax.ShapeDtypeStruct)
            and jnp.issubdtype(x.dtype, jax.dtypes.prng_key))


def _keys_to_data(tree):
    """Typed PRNG keys (arrays or ``ShapeDtypeStruct``s) -> their raw ``uint32`` data."""
    def conv(x):
        if not _is_key(x):
            return x
        if isinstance(x, jax.ShapeDtypeStruct):
            return jax.eval_shape(jax.random.key_data, x)
        return jax.random.key_data(x)

    return jax.tree.map(conv, tree)


def _data_to_keys(tree, like):
    """Inverse of :func:`_keys_to_data`, following the key leaves of ``like``."""
    def conv(x, y):
        if not _is_key(y):
            return x
        if isinstance(y, jax.ShapeDtypeStruct):  # keys of this library: the default impl
            return jax.random.wrap_key_data(x)
        return jax.random.wrap_key_data(x, impl=jax.random.key_impl(y))

    return jax.tree.map(conv, tree, like)


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(path, tree, header: dict) -> Path:
    """Write ``tree`` (any pytree of arrays, e.g. a :class:`TrainState`) and a JSON header.

    ``PATH.eqx`` holds the leaves (``equinox.tree_serialise_leaves``; PRNG keys as their raw
    data); ``PATH.json`` the header plus the format version and the SHA-256 of the leaves
    file. Both are written atomically (temporary file, then ``os.replace``), leaves first.

    Args:
        path: the checkpoint's path without suffix.
        tree: the pytree.
        header: JSON-ready description (config, env, step, spaces ...).

    Returns:
        the header's path.
    """
    path = Path(path)
    leaves_path, header_path = path.with_suffix(".eqx"), path.with_suffix(".json")
    digest = hashlib.sha256()

    def write_leaves(f):
        class Tee:
            def write(self, b):
                digest.update(b)
                return f.write(b)

        eqx.tree_serialise_leaves(Tee(), _keys_to_data(tree))

    _atomic_write(leaves_path, write_leaves)
    full = {"format": CHECKPOINT_FORMAT, **header, "sha256": digest.hexdigest(),
            "leaves": leaves_path.name}
    _atomic_write(header_path, lambda f: f.write(json.dumps(full, indent=1).encode()))
    return header_path


def read_header(path) -> dict:
    """The JSON header of the checkpoint at ``path`` (with or without suffix).

    Raises:
        CheckpointError: missing or unreadable header.
    """
    header_path = Path(path).with_suffix(".json")
    if not header_path.is_file():
        raise CheckpointError(f"no checkpoint header at {str(header_path)!r}")
    try:
        header = json.loads(header_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"checkpoint header {str(header_path)!r} is not valid JSON: "
                              f"{err}") from err
    if not isinstance(header, dict) or header.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint header {str(header_path)!r} has an unknown format "
                              f"{header.get('format') if isinstance(header, dict) else None!r}"
                              f" (expected {CHECKPOINT_FORMAT})")
    return header


def load_checkpoint(path, like, expect: dict | None = None):
    """Read a checkpoint written by :func:`save_checkpoint` into the structure of ``like``.

    Args:
        path: the checkpoint's path (with or without suffix).
        like: a pytree of the same structure, shapes and dtypes: arrays or
            ``jax.ShapeDtypeStruct``s (``jax.eval_shape`` of an ``init``: nothing is computed).
        expect: header entries that must match (e.g. ``{"algorithm": "vm3ac", ...}``).

    Returns:
        ``(tree, header)``.

    Raises:
        CheckpointError: missing files, a header that does not match ``expect``, a leaves file
            whose SHA-256 differs from the header's (corrupted), or leaves that do not fit
            ``like`` (a checkpoint of another model).
    """
    header = read_header(path)
    for k, v in (expect or {}).items():
        if header.get(k) != v:
            raise CheckpointError(f"checkpoint mismatch: {k!r} is {header.get(k)!r} in the "
                                  f"checkpoint but {v!r} here")
    leaves_path = Path(path).with_suffix(".eqx")
    if not leaves_path.is_file():
        raise CheckpointError(f"checkpoint leaves file {str(leaves_path)!r} is missing")
    data = leaves_path.read_bytes()
    if hashlib.sha256(data).hexdigest() != header.get("sha256"):
        raise CheckpointError(f"checkpoint {str(leaves_path)!r} is corrupted (its SHA-256 "
                              f"does not match the header's)")
    import io

    try:
        tree = eqx.tree_deserialise_leaves(io.BytesIO(data), _keys_to_data(like))
    except Exception as err:  # equinox/numpy raise several types on a shape mismatch
        raise CheckpointError(f"checkpoint {str(leaves_path)!r} does not fit this model: "
                              f"{err}") from err
    return _data_to_keys(tree, like), header
