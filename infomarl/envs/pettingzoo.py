"""PettingZoo adapters: our envs as ``ParallelEnv``s, and ``ParallelEnv``s as host-loop envs."""

from __future__ import annotations

import inspect

import equinox as eqx
import gymnasium
import jax
import numpy as np
from pettingzoo import ParallelEnv

from infomarl.envs.base import Box, Discrete, MultiAgentEnv
from infomarl.envs.spec import EnvSpec, VectorStep, convert_space, env_spec

__all__ = ["to_pettingzoo", "JaxParallelEnv", "from_pettingzoo", "PettingZooEnv"]


# One compiled reset/step per env *value*: the env is an argument (its arrays traced, its static
# fields part of the cache key), so every wrapper of an equal env shares the compilation
# instead of each wrapper jitting a fresh closure.
@eqx.filter_jit
def _reset(env, key, source=None):
    return env.reset(key) if source is None else env.reset(key, source)


@eqx.filter_jit
def _step(env, key, state, actions):
    return env.step_env(key, state, actions)


def _gym_space(space):
    if isinstance(space, Discrete):
        return gymnasium.spaces.Discrete(space.n)
    if isinstance(space, Box):
        return gymnasium.spaces.Box(space.low, space.high, space.shape, np.float32)
    raise TypeError(f"no gymnasium equivalent for {type(space).__name__}")


class JaxParallelEnv(ParallelEnv):
    """A PettingZoo ``ParallelEnv`` around a JAX :class:`MultiAgentEnv`.

    The JAX core runs jitted, compiled once per env structure (wrappers of equal envs, e.g. one
    per episode or per test, share the compiled reset and step); observations, rewards and
    infos come back as numpy. Episodes end by truncation at the env's ``max_steps``
    (``agents`` becomes empty). ``reset(seed)``
    seeds a PRNG key; every later key is split from it, so a seed fixes the whole episode.
    ``reset(seed, options={"source": SourceParams(...)})`` fixes the release as well (for envs
    whose ``reset`` takes a ``source``, e.g. ``PlumeSearch``): the evaluator's choice, which
    the agents only ever see through their measurements. Other ``options`` keys are ignored.
    """

    metadata = {"render_modes": [], "name": "infomarl_v0", "is_parallelizable": True}

    def __init__(self, env: MultiAgentEnv):
        if not isinstance(env, MultiAgentEnv):
            raise TypeError(f"`env` must be a MultiAgentEnv, got {type(env).__name__}")
        self.env = env
        self.possible_agents = list(env.agents)
        self.agents = []
        self.render_mode = None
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
        # Other keys are ignored, as the PettingZoo API (and its test suite) expects.
        source = (options or {}).get("source")
        if source is not None and "source" not in inspect.signature(self.env.reset).parameters:
            raise ValueError(f"{type(self.env).__name__}.reset takes no `source`")
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        self._key, key = jax.random.split(jax.random.key(int(seed)))
        obs, self._state = _reset(self.env, key, source)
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
        obs, self._state, rewards, dones, infos = _step(self.env, key, self._state, jax_actions)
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


class PettingZooEnv:
    """A PettingZoo ``ParallelEnv`` as an env the learners train on through a host loop.

    Not a JAX env: it holds the ``ParallelEnv``'s mutable state, so nothing of it is jitted
    or vmapped; the learner jits its own action and update functions around it. All agents
    must be present until the episode ends (an agent that leaves early keeps its last
    observation and scores 0).

    Attributes:
        parallel_env: the wrapped env.
        agents: ``possible_agents``, in order.
    """

    def __init__(self, parallel_env):
        if not isinstance(parallel_env, ParallelEnv):
            raise TypeError(f"`parallel_env` must be a pettingzoo ParallelEnv, got "
                            f"{type(parallel_env).__name__}")
        self.parallel_env = parallel_env
        self.agents = tuple(parallel_env.possible_agents)
        if not self.agents:
            raise ValueError("`parallel_env` has no possible_agents")
        self._observation_spaces = {a: convert_space(parallel_env.observation_space(a),
                                                  f"observation space of {a!r}")
                                    for a in self.agents}
        self._action_spaces = {a: convert_space(parallel_env.action_space(a),
                                             f"action space of {a!r}") for a in self.agents}
        self._gym_action_spaces = {a: parallel_env.action_space(a) for a in self.agents}
        self._last_obs = {}

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    def observation_space(self, agent: str) -> Box:
        """Our ``Box`` equivalent of the agent's observation space."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> Discrete | Box:
        """Our ``Discrete`` / ``Box`` equivalent of the agent's action space."""
        return self._action_spaces[agent]

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Start an episode; observations float32, one per agent."""
        obs, _ = self.parallel_env.reset(seed=seed)
        self._last_obs = {a: np.asarray(obs[a], np.float32) for a in self.agents}
        return dict(self._last_obs)

    def step(self, actions: dict):
        """One step: ``(obs, rewards, done, truncated)``.

        ``done``: every agent terminated or truncated (or none is left); ``truncated``: the
        episode ended by truncation only (a time limit: the learner bootstraps through it).
        Actions are cast to the space's dtype; ``Box`` actions are clipped to its bounds.
        """
        live = list(self.parallel_env.agents)
        out = {}
        for a in live:
            space = self._gym_action_spaces[a]
            if isinstance(space, gymnasium.spaces.Box):
                out[a] = np.clip(np.asarray(actions[a], space.dtype), space.low, space.high)
            else:
                out[a] = int(np.asarray(actions[a]))
        obs, rewards, terminations, truncations, _ = self.parallel_env.step(out)
        for a in self.agents:
            if a in obs:
                self._last_obs[a] = np.asarray(obs[a], np.float32)
        rew = {a: float(rewards.get(a, 0.0)) for a in self.agents}
        term = any(bool(terminations.get(a, False)) for a in live)
        trunc = any(bool(truncations.get(a, False)) for a in live)
        ended = all(bool(terminations.get(a, False)) or bool(truncations.get(a, False))
                    for a in live)
        done = ended or not self.parallel_env.agents
        return dict(self._last_obs), rew, done, bool(done and trunc and not term)


    def vectorize(self, num_envs: int = 1) -> HostVectorEnv:
        """This env behind the learners' batched interface (one env: ``num_envs`` must be 1)."""
        if num_envs != 1:
            raise ValueError(f"a PettingZoo env is one host env: `num_envs` must be 1, got "
                             f"{num_envs}")
        return HostVectorEnv(self)


def _seed(key_data) -> int:
    return int(np.asarray(key_data, np.uint64).sum() % (2**31 - 1))


class HostVectorEnv:
    """A :class:`PettingZooEnv` as a batch of one env behind the learners' interface.

    Same methods and outputs as :class:`~infomarl.envs.spec.VectorEnv` (``reset(key)``,
    ``step(key, env_state, actions)``); each call runs the ``ParallelEnv`` on the host through
    ``jax.experimental.io_callback``, so the learner's code, jitted, drives it like any env.
    The env state is a step counter threaded through the calls: the data dependence keeps the
    host calls in order. Not vmap-able over seeds (one mutable env); ``max_envs = 1``.
    """

    max_envs = 1
    host = True
    num_envs = 1
    reports_wins = False

    def __init__(self, env: PettingZooEnv):
        self.env = env
        self.spec: EnvSpec = env_spec(env)

    def _shapes(self):
        spec = self.spec
        n, o = spec.num_agents, spec.obs_dim
        f32 = jax.ShapeDtypeStruct
        return f32((1, n, o), np.float32)

    def _pack(self, obs):
        return np.asarray(np.stack([np.ravel(obs[a]) for a in self.spec.agents])[None],
                          np.float32)

    def _views(self, obs):
        n = self.spec.action_dim if self.spec.discrete else 1
        return obs, obs.reshape(1, -1), jax.numpy.ones((1, self.spec.num_agents, n), bool)

    def reset(self, key):
        from jax.experimental import io_callback

        def host(key_data):
            return self._pack(self.env.reset(seed=_seed(key_data)))

        obs = io_callback(host, self._shapes(), jax.random.key_data(key))
        return (jax.numpy.zeros((1,), np.int32), *self._views(obs))

    def step(self, key, env_state, actions):
        from jax.experimental import io_callback

        spec = self.spec
        sd = jax.ShapeDtypeStruct

        def host(key_data, count, acts):
            acts = np.asarray(acts)[0]
            obs, rewards, done, truncated = self.env.step(
                {a: acts[i] for i, a in enumerate(spec.agents)})
            nxt = self._pack(obs)
            reward = np.float32(np.mean([rewards[a] for a in spec.agents]))
            after = self._pack(self.env.reset(seed=_seed(key_data))) if done else nxt
            return (after, nxt, np.asarray([reward], np.float32), np.asarray([done]),
                    np.asarray([truncated]), np.asarray(count + 1, np.int32))

        shapes = (self._shapes(), self._shapes(), sd((1,), np.float32), sd((1,), np.bool_),
                  sd((1,), np.bool_), sd((1,), np.int32))
        after, nxt, reward, done, truncated, count = io_callback(
            host, shapes, jax.random.key_data(key), env_state, actions)
        o, s, m = self._views(after)
        no, ns, nm = self._views(nxt)
        return VectorStep(o, s, m, no, ns, nm, reward, done, truncated,
                          jax.numpy.zeros((1,), bool), count)


def from_pettingzoo(parallel_env) -> PettingZooEnv:
    """Any PettingZoo ``ParallelEnv`` (e.g. ``mpe2.simple_spread_v4.parallel_env()``) as an
    env our learners train on through a host loop (see :class:`PettingZooEnv`)."""
    return PettingZooEnv(parallel_env)
