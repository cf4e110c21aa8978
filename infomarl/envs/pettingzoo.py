"""PettingZoo adapters: any infomarl env as a ``ParallelEnv`` (numpy at the edge)."""

from __future__ import annotations

import gymnasium
import jax
import numpy as np
from pettingzoo import ParallelEnv

from infomarl.envs.base import Box, Discrete, MultiAgentEnv

__all__ = ["to_pettingzoo", "JaxParallelEnv"]


def _gym_space(space):
    if isinstance(space, Discrete):
        return gymnasium.spaces.Discrete(space.n)
    if isinstance(space, Box):
        return gymnasium.spaces.Box(space.low, space.high, space.shape, np.float32)
    raise TypeError(f"no gymnasium equivalent for {type(space).__name__}")


class JaxParallelEnv(ParallelEnv):
    """A PettingZoo ``ParallelEnv`` around a JAX :class:`MultiAgentEnv`.

    The JAX core runs jitted; observations, rewards and infos come back as numpy. Episodes
    end by truncation at the env's ``max_steps`` (``agents`` becomes empty). ``reset(seed)``
    seeds a PRNG key; every later key is split from it, so a seed fixes the whole episode.
    """

    metadata = {"render_modes": [], "name": "infomarl_v0", "is_parallelizable": True}

    def __init__(self, env: MultiAgentEnv):
        if not isinstance(env, MultiAgentEnv):
            raise TypeError(f"`env` must be a MultiAgentEnv, got {type(env).__name__}")
        self.env = env
        self.possible_agents = list(env.agents)
        self.agents = []
        self.render_mode = None
        self._reset = jax.jit(lambda key: env.reset(key))
        self._step = jax.jit(lambda key, state, actions: env.step_env(key, state, actions))
        self._state = None
        self._key = None
        # One space object per agent, returned on every call (as PettingZoo expects).
        self._observation_spaces = {a: _gym_space(env.observation_space(a))
                                    for a in self.possible_agents}
        self._action_spaces = {a: _gym_space(env.action_space(a)) for a in self.possible_agents}

    def observation_space(self, agent):
        return self._observation_spaces[agent]

    def action_space(self, agent):
        return self._action_spaces[agent]

    def reset(self, seed=None, options=None):
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        self._key, key = jax.random.split(jax.random.key(int(seed)))
        obs, self._state = self._reset(key)
        self.agents = list(self.possible_agents)
        return ({a: np.asarray(obs[a]) for a in self.agents},
                {a: {} for a in self.agents})

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"`actions` is missing agents {missing}")
        for agent in self.agents:
            if not self.action_space(agent).contains(np.asarray(actions[agent]).astype(
                    self.action_space(agent).dtype)):
                raise ValueError(f"action {actions[agent]!r} of {agent!r} is outside its "
                                 f"action space {self.action_space(agent)}")
        jax_actions = {a: np.asarray(actions[a]).astype(self.action_space(a).dtype)
                       for a in self.agents}
        self._key, key = jax.random.split(self._key)
        obs, self._state, rewards, dones, infos = self._step(key, self._state, jax_actions)
        done = bool(dones["__all__"])
        agents = list(self.agents)
        obs = {a: np.asarray(obs[a]) for a in agents}
        rewards = {a: float(rewards[a]) for a in agents}
        terminations = {a: False for a in agents}
        truncations = {a: done for a in agents}
        infos = {a: {k: np.asarray(v)[i].item() for k, v in infos.items()}
                 for i, a in enumerate(agents)}
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self):
        """The JAX environment state (a pytree)."""
        return self._state

    def render(self):
        return None

    def close(self):
        pass


def to_pettingzoo(env: MultiAgentEnv) -> JaxParallelEnv:
    """Wrap a JAX :class:`MultiAgentEnv` (e.g. ``PlumeSearch``) as a PettingZoo ``ParallelEnv``."""
    return JaxParallelEnv(env)
