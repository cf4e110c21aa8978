"""The JAX functional multi-agent environment API (the JaxMARL convention) and its spaces."""

from __future__ import annotations

import abc
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infomarl.types import Array, PRNGKey

__all__ = ["MultiAgentEnv", "Discrete", "Box", "Plan"]


class Discrete(eqx.Module):
    """Integers ``0 .. n - 1``."""

    n: int = eqx.field(static=True)

    def sample(self, key: PRNGKey) -> Array:
        """A uniform draw (int32 scalar)."""
        return jax.random.randint(key, (), 0, self.n)

    def contains(self, x) -> bool:
        """Whether concrete ``x`` is an integer in range."""
        arr = np.asarray(x)
        return bool(arr.shape == () and np.issubdtype(arr.dtype, np.integer) and 0 <= arr < self.n)

    @property
    def shape(self) -> tuple[int, ...]:
        return ()


class Box(eqx.Module):
    """A box ``[low, high]`` of float32 arrays of ``shape``."""

    low: float = eqx.field(static=True)
    high: float = eqx.field(static=True)
    shape: tuple[int, ...] = eqx.field(static=True)

    def sample(self, key: PRNGKey) -> Array:
        """A uniform draw inside the box (infinite bounds are clipped to +-1e3)."""
        lo, hi = max(self.low, -1e3), min(self.high, 1e3)
        return jax.random.uniform(key, self.shape, minval=lo, maxval=hi)

    def contains(self, x) -> bool:
        """Whether concrete ``x`` has the shape and lies inside the bounds."""
        arr = np.asarray(x)
        return bool(arr.shape == self.shape and np.all(np.isfinite(arr))
                    and np.all(arr >= self.low) and np.all(arr <= self.high))


class MultiAgentEnv(eqx.Module):
    """Abstract multi-agent environment with JaxMARL's functional API.

    ``reset(key) -> (obs, state)`` and ``step(key, state, actions) -> (obs, state, rewards,
    dones, infos)``, with ``obs``/``rewards``/``dones``/``actions`` dicts keyed by agent name
    and ``dones["__all__"]``. ``step`` resets automatically when an episode ends. Everything
    is pure and jittable; ``jax.vmap`` over keys and states runs a batch of environments.
    """

    @property
    @abc.abstractmethod
    def agents(self) -> tuple[str, ...]:
        """Agent names, in order."""

    @property
    def num_agents(self) -> int:
        """Number of agents."""
        return len(self.agents)

    @abc.abstractmethod
    def reset(self, key: PRNGKey) -> tuple[dict[str, Array], Any]:
        """Start an episode: ``(obs, state)``."""

    @abc.abstractmethod
    def step_env(self, key: PRNGKey, state, actions: dict[str, Array]):
        """One step without automatic reset: ``(obs, state, rewards, dones, infos)``."""

    @abc.abstractmethod
    def observation_space(self, agent: str):
        """The observation space of ``agent``."""

    @abc.abstractmethod
    def action_space(self, agent: str):
        """The action space of ``agent``."""

    def step(self, key: PRNGKey, state, actions: dict[str, Array]):
        """One step; when ``dones["__all__"]`` the returned obs/state are a fresh episode's.

        The rewards, dones and infos are those of the step that ended the episode.
        """
        key_step, key_reset = jax.random.split(key)
        obs_st, state_st, rewards, dones, infos = self.step_env(key_step, state, actions)
        obs_re, state_re = self.reset(key_reset)
        done = dones["__all__"]
        state = jax.tree.map(lambda a, b: jax.lax.select(done, a, b), state_re, state_st)
        obs = jax.tree.map(lambda a, b: jax.lax.select(done, a, b), obs_re, obs_st)
        return obs, state, rewards, dones, infos


def stack_actions(env: MultiAgentEnv, actions: dict[str, Array]) -> Array:
    """Stack an actions dict into one array with a leading agent axis (checks the keys)."""
    missing = [a for a in env.agents if a not in actions]
    if missing:
        raise ValueError(f"`actions` is missing agents {missing}")
    return jnp.stack([jnp.asarray(actions[a]) for a in env.agents])


class Plan(NamedTuple):
    """A team's decision for one step: what every planner returns.

    Attributes:
        actions: ``[A]`` int32 move indices (into :data:`~infomarl.envs.MOVES` for
            ``PlumeSearch``, into :func:`~infomarl.envs.source_seeking.grid_moves` for
            ``SourceSeeking``).
        targets: what the agents announce to their teammates, or ``None`` (no messages):
            ``[A, 2]`` look-ahead points (m) in ``PlumeSearch``, ``[A, d]`` int32 cells in
            ``SourceSeeking``.
    """

    actions: Array
    targets: Array | None = None
