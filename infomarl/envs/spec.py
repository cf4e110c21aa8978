"""What a learner needs to know of an env, in one place: spaces, descriptions, batched stepping.

- :func:`convert_space`: our ``Discrete`` / ``Box`` from ours, JaxMARL's (gymnax) or gymnasium's.
- :class:`EnvSpec` / :func:`env_spec`: agents, observation and state sizes, the action space,
  whether the env provides action masks (SMAX's ``get_avail_actions``).
- :class:`VectorEnv` / :func:`vectorize`: ``num_envs`` copies of an env behind one batched,
  auto-resetting interface. A JAX env is vmapped; an env that provides its own ``vectorize``
  (the PettingZoo host adapter, :class:`~infomarl.envs.pettingzoo.PettingZooEnv`) steps
  through a host callback. The learners use only this interface, so every env takes the same
  code path.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from infomarl.envs.base import Box, Discrete
from infomarl.types import Array, PRNGKey

__all__ = ["EnvSpec", "env_spec", "convert_space", "VectorEnv", "VectorStep", "vectorize",
           "obs_array", "global_state", "REQUIRED_METHODS"]

REQUIRED_METHODS = ("reset", "step_env", "observation_space", "action_space")


def convert_space(space, what: str = "space"):
    """Our :class:`Discrete` / :class:`Box` equivalent of ``space``.

    Args:
        space: ours, JaxMARL's / gymnax's or gymnasium's ``Discrete`` (``start = 0``) or
            ``Box`` (one lower and one upper bound for every dimension).
        what: its description in error messages.

    Raises:
        TypeError: another kind of space, a shifted ``Discrete``, per-dimension bounds.
    """
    if isinstance(space, Discrete | Box):
        return space
    module = type(space).__module__
    if module.startswith(("jaxmarl", "gymnax", "gymnasium")):
        name = type(space).__name__
        if name == "Discrete":
            start = int(np.asarray(getattr(space, "start", 0)))
            if start != 0:
                raise TypeError(f"unsupported {what}: Discrete with start={start}")
            return Discrete(int(space.n))
        if name == "Box":
            shape = tuple(int(s) for s in space.shape)
            low, high = np.unique(np.asarray(space.low)), np.unique(np.asarray(space.high))
            if low.size != 1 or high.size != 1:
                raise TypeError(f"unsupported {what}: a Box with per-dimension bounds")
            return Box(float(low[0]), float(high[0]), shape)
    raise TypeError(f"unsupported {what} {type(space).__name__}; Discrete and Box spaces are "
                    f"supported")


@dataclass(frozen=True)
class EnvSpec:
    """What a learner needs to know of an env (hashable, JSON-ready).

    Attributes:
        agents: agent names, in order (``N`` of them); every array over agents follows it.
        obs_dim: flattened observation length (equal for every agent).
        state_dim: length of the critic's global state.
        world_state: whether the state is the env's ``obs["world_state"]`` (else the
            concatenated observations).
        discrete: ``Discrete`` (``True``) or ``Box`` (``False``) actions.
        action_dim: options ``n`` or action length ``d``.
        low, high: bounds of ``Box`` actions (the tanh output ``[-1, 1]`` maps onto them).
        action_masks: the env reports the available actions (``get_avail_actions(state)``,
            discrete only); the learner never picks an unavailable one.
    """

    agents: tuple[str, ...]
    obs_dim: int
    state_dim: int
    world_state: bool
    discrete: bool
    action_dim: int
    low: float = -1.0
    high: float = 1.0
    action_masks: bool = False

    @property
    def num_agents(self) -> int:
        """``N``."""
        return len(self.agents)

    def to_dict(self) -> dict:
        """JSON-ready fields."""
        d = dataclasses.asdict(self)
        d["agents"] = list(self.agents)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> EnvSpec:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        d["agents"] = tuple(d["agents"])
        return cls(**d)


def _host(env) -> bool:
    return callable(getattr(env, "vectorize", None))


def env_spec(env) -> EnvSpec:
    """Check ``env`` and describe it.

    Args:
        env: a JAX env with JaxMARL's functional API (``agents``, ``reset``, ``step_env``,
            ``observation_space``, ``action_space``; ours or JaxMARL's, SMAX included), or a
            host env with its own ``vectorize`` (:class:`~infomarl.envs.pettingzoo.PettingZooEnv`).

    Raises:
        TypeError: a required method is missing, or a space is not ``Discrete``/``Box``.
        ValueError: agents with different observation sizes or action spaces, or ``Box``
            actions with infinite bounds.
    """
    required = () if _host(env) else REQUIRED_METHODS
    missing = [m for m in required if not callable(getattr(env, m, None))]
    if missing or not hasattr(env, "agents"):
        raise TypeError(f"`env` ({type(env).__name__}) lacks the required methods "
                        f"{missing or ['agents']} of the JaxMARL functional API")
    agents = tuple(env.agents)
    if not agents:
        raise ValueError("`env` has no agents")
    acts = [convert_space(env.action_space(a), f"action space of {a!r}") for a in agents]
    obs_spaces = [convert_space(env.observation_space(a), f"observation space of {a!r}")
                  for a in agents]
    if any(not isinstance(s, Box) for s in obs_spaces):
        raise TypeError("unsupported observation space: the learner needs Box observations")
    sizes = {int(np.prod(s.shape)) for s in obs_spaces}
    if len(sizes) != 1:
        raise ValueError(f"every agent must have the same observation size, got {sorted(sizes)}")
    if len({(type(s).__name__, getattr(s, "n", None), tuple(s.shape),
             getattr(s, "low", None), getattr(s, "high", None)) for s in acts}) != 1:
        raise ValueError("every agent must have the same action space")
    space = acts[0]
    obs_dim = sizes.pop()
    world_state, state_dim = False, obs_dim * len(agents)
    masks = False
    if not _host(env):
        obs_shapes, state_shape = jax.eval_shape(env.reset, jax.random.key(0))
        if "world_state" in obs_shapes:
            world_state = True
            state_dim = int(np.prod(obs_shapes["world_state"].shape))
        masks = callable(getattr(env, "get_avail_actions", None)) and isinstance(space,
                                                                                 Discrete)
        if masks:
            avail = jax.eval_shape(env.get_avail_actions, state_shape)
            want = (int(space.n),)
            if any(tuple(avail[a].shape) != want for a in agents):
                raise ValueError(f"get_avail_actions must give [{space.n}] masks per agent")
    if isinstance(space, Discrete):
        if space.n < 2:
            raise ValueError(f"a Discrete action space needs n >= 2, got {space.n}")
        return EnvSpec(agents, obs_dim, state_dim, world_state, True, int(space.n),
                       action_masks=bool(masks))
    if len(space.shape) != 1:
        raise ValueError(f"Box actions must be vectors, got shape {space.shape}")
    if not (np.isfinite(space.low) and np.isfinite(space.high) and space.high > space.low):
        raise ValueError(f"Box actions need finite bounds low < high, got [{space.low}, "
                         f"{space.high}]")
    return EnvSpec(agents, obs_dim, state_dim, world_state, False, int(space.shape[0]),
                   float(space.low), float(space.high))


def obs_array(spec: EnvSpec, obs: dict) -> Array:
    """Observations dict -> float32 ``[N, obs_dim]``, stacked in ``spec.agents`` order.

    Raises:
        ValueError: an agent of ``spec`` is missing from ``obs``.
    """
    missing = [a for a in spec.agents if a not in obs]
    if missing:
        raise ValueError(f"`obs` is missing agents {missing}")
    return jnp.stack([jnp.ravel(jnp.asarray(obs[a], jnp.float32)) for a in spec.agents])


def global_state(spec: EnvSpec, obs: dict) -> Array:
    """Observations dict -> the critic's state float32 ``[state_dim]``."""
    if spec.world_state:
        return jnp.ravel(jnp.asarray(obs["world_state"], jnp.float32))
    return jnp.ravel(obs_array(spec, obs))


class VectorStep(NamedTuple):
    """One batched step of a :class:`VectorEnv` (leading axis ``E`` = envs).

    Attributes:
        obs: ``[E, N, obs_dim]`` the observations to act on next (a fresh episode's where one
            ended).
        state_vec: ``[E, state_dim]`` their global state.
        mask: ``[E, N, n]`` their available actions (all True without masks or for ``Box``).
        next_obs, next_state_vec: the true next observation and state of the step (before
            any reset), for the learner's targets.
        next_mask: the available actions at ``next_obs``.
        reward: ``[E]`` team reward (mean over agents).
        done: ``[E]`` bool, the episode ended.
        truncated: ``[E]`` bool, it ended by a time limit only (where the env says so).
        won: ``[E]`` bool, the episode ended in a win (SMAX; else False).
        env_state: the envs' states after the step.
    """

    obs: Array
    state_vec: Array
    mask: Array
    next_obs: Array
    next_state_vec: Array
    next_mask: Array
    reward: Array
    done: Array
    truncated: Array
    won: Array
    env_state: Any


class VectorEnv:
    """``num_envs`` copies of a JAX env, vmapped and reset automatically.

    ``reset(key) -> (env_state, obs [E, N, O], state_vec [E, S], mask [E, N, n])`` and
    ``step(key, env_state, actions [E, N] | [E, N, d]) ->`` :class:`VectorStep`; both are
    pure and jittable (vmap-able over seeds). Host envs provide their own implementation of
    the same two methods (``max_envs = 1``, not vmap-able).

    Args:
        env: a JAX env (see :func:`env_spec`).
        num_envs: ``E``.
        spec: its :class:`EnvSpec` (computed if ``None``).
    """

    max_envs: int | None = None
    host: bool = False
    reports_wins: bool = False

    def __init__(self, env, num_envs: int, spec: EnvSpec | None = None):
        self.env, self.num_envs = env, int(num_envs)
        self.spec = env_spec(env) if spec is None else spec
        # SMAX (JaxMARL): episodes end in a win or a loss (see ``won`` of VectorStep).
        self.reports_wins = hasattr(env, "num_allies") and hasattr(env, "num_enemies")

    def _views(self, obs, env_state):
        spec = self.spec
        o = jax.vmap(lambda d: obs_array(spec, d))(obs)
        s = jax.vmap(lambda d: global_state(spec, d))(obs)
        e = self.num_envs
        n = spec.action_dim if spec.discrete else 1
        if spec.action_masks:
            avail = jax.vmap(self.env.get_avail_actions)(env_state)
            mask = jnp.stack([jnp.asarray(avail[a], bool) for a in spec.agents], axis=1)
        else:
            mask = jnp.ones((e, spec.num_agents, n), bool)
        return o, s, mask

    def reset(self, key: PRNGKey):
        """Fresh episodes in every env: ``(env_state, obs, state_vec, mask)``."""
        obs, env_state = jax.vmap(self.env.reset)(jax.random.split(key, self.num_envs))
        return (env_state, *self._views(obs, env_state))

    def step(self, key: PRNGKey, env_state, actions: Array) -> VectorStep:
        """Step every env; where an episode ends, ``obs`` / ``env_state`` are a fresh one's."""
        spec, e = self.spec, self.num_envs
        key_step, key_reset = jax.random.split(key)
        acts = {a: actions[:, i] for i, a in enumerate(spec.agents)}
        next_obs, next_env, rewards, dones, infos = jax.vmap(self.env.step_env)(
            jax.random.split(key_step, e), env_state, acts)
        reset_obs, reset_env = jax.vmap(self.env.reset)(jax.random.split(key_reset, e))
        done = jnp.asarray(dones["__all__"], bool).reshape(e)
        n_o, n_s, n_m = self._views(next_obs, next_env)
        r_o, r_s, r_m = self._views(reset_obs, reset_env)

        def pick(a, b):
            return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

        reward = jnp.mean(jnp.stack([jnp.asarray(rewards[a], jnp.float32).reshape(e)
                                     for a in spec.agents]), axis=0)
        truncated = jnp.zeros(e, bool)
        if isinstance(infos, dict) and "truncated" in infos:
            t = jnp.asarray(infos["truncated"], bool).reshape(e, -1)
            truncated = done & jnp.any(t, axis=-1)
        won = self._won(next_env, done)
        return VectorStep(pick(r_o, n_o), pick(r_s, n_s), pick(r_m, n_m), n_o, n_s, n_m,
                          reward, done, truncated, won,
                          jax.tree.map(pick, reset_env, next_env))

    def _won(self, env_state, done):
        """SMAX: every enemy dead and an ally alive (JaxMARL's HeuristicEnemySMAX state)."""
        inner = getattr(env_state, "state", None)
        alive = getattr(inner, "unit_alive", None)
        allies = getattr(self.env, "num_allies", None)
        if alive is None or allies is None:
            return jnp.zeros_like(done)
        alive = jnp.asarray(alive, bool)
        won = ~jnp.any(alive[:, allies:], axis=-1) & jnp.any(alive[:, :allies], axis=-1)
        return done & won


def vectorize(env, num_envs: int, spec: EnvSpec | None = None):
    """``num_envs`` copies of ``env`` as a :class:`VectorEnv` (or the env's own adapter).

    Raises:
        ValueError: ``num_envs`` exceeds what the env allows (1 for a host env).
    """
    if _host(env):
        return env.vectorize(num_envs)
    return VectorEnv(env, num_envs, spec)
