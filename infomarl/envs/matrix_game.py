"""MatrixGame: one-step cooperative games where simultaneous coordination decides the return."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from infomarl._validation import check_positive_int
from infomarl.envs.base import Box, Discrete, MultiAgentEnv, stack_actions
from infomarl.types import Array, PRNGKey

__all__ = ["MatrixGame", "GAMES", "payoff_matrix"]

GAMES = ("climbing", "penalty", "same")
ACTION_MODES = ("discrete", "continuous")


def payoff_matrix(game: str, *, k: float = -10.0, num_options: int = 3) -> np.ndarray:
    """The common payoff ``[K, K]`` of a two-player cooperative matrix game.

    Args:
        game: ``"climbing"`` or ``"penalty"`` (Claus & Boutilier 1998), or ``"same"`` (both
            agents score 1 when they pick the same of ``num_options`` options, else 0).
        k: the penalty of the penalty game (``k <= 0``; Claus & Boutilier use -10 .. -100).
        num_options: ``K`` of the ``"same"`` game (>= 2); the other two games have ``K = 3``.

    Returns:
        float32 ``[K, K]``: ``payoff[a0, a1]``, identical for both agents.
    """
    if game == "climbing":
        return np.array([[11.0, -30.0, 0.0], [-30.0, 7.0, 6.0], [0.0, 0.0, 5.0]], np.float32)
    if game == "penalty":
        if not (np.isfinite(k) and k <= 0):
            raise ValueError(f"`k` (the penalty) must be finite and <= 0, got {k!r}")
        return np.array([[10.0, 0.0, k], [0.0, 2.0, 0.0], [k, 0.0, 10.0]], np.float32)
    if game == "same":
        n = check_positive_int("num_options", num_options)
        if n < 2:
            raise ValueError(f"`num_options` must be >= 2, got {num_options!r}")
        return np.eye(n, dtype=np.float32)
    raise ValueError(f"unknown `game` {game!r}; choose from {GAMES}")


class MatrixGame(MultiAgentEnv):
    """A one-step, two-agent cooperative matrix game (the pure coordination problem).

    Every episode is one simultaneous move: each agent picks one of ``K`` options, both receive
    ``payoff[o0, o1]``, and the episode ends (``dones`` all True; :meth:`step` resets). The
    observation is the constant ``[1.0]``, so nothing but the policies themselves can
    coordinate the agents.

    Args:
        game: ``"climbing"``, ``"penalty"`` or ``"same"`` (see :func:`payoff_matrix`).
        k: the penalty game's penalty (<= 0).
        num_options: options of the ``"same"`` game.
        action_mode: ``"discrete"`` (``Discrete(K)``: the option index) or ``"continuous"``
            (``Box(-1, 1, (1,))``: ``[-1, 1]`` is cut into ``K`` equal bins and the action's bin
            is the option, ``o = clip(floor((a + 1) / 2 * K), 0, K - 1)``).

    Infos: ``option`` (int32 ``[2]``, the options played) and ``optimal`` (bool ``[2]``: the
    joint option reached the game's maximum payoff).

    Example:
        >>> import jax
        >>> env = MatrixGame("climbing")
        >>> obs, state = env.reset(jax.random.key(0))
        >>> _, _, rewards, dones, _ = env.step(jax.random.key(1), state,
        ...                                    {"agent_0": 0, "agent_1": 0})
        >>> float(rewards["agent_0"]), bool(dones["__all__"])
        (11.0, True)
    """

    game: str = eqx.field(static=True)
    action_mode: str = eqx.field(static=True)
    num_options: int = eqx.field(static=True)
    optimal_value: float = eqx.field(static=True)
    payoff: Array

    def __init__(self, game: str = "climbing", *, k: float = -10.0, num_options: int = 3,
                 action_mode: str = "discrete"):
        if action_mode not in ACTION_MODES:
            raise ValueError(f"unknown `action_mode` {action_mode!r}; choose from {ACTION_MODES}")
        payoff = payoff_matrix(game, k=k, num_options=num_options)
        self.game, self.action_mode = game, action_mode
        self.num_options = int(payoff.shape[0])
        self.optimal_value = float(payoff.max())  # the maximum payoff of the game
        self.payoff = jnp.asarray(payoff)

    @property
    def agents(self) -> tuple[str, ...]:
        return ("agent_0", "agent_1")

    def observation_space(self, agent: str) -> Box:
        self._check_agent(agent)
        return Box(-np.inf, np.inf, (1,))

    def action_space(self, agent: str) -> Discrete | Box:
        self._check_agent(agent)
        return Discrete(self.num_options) if self.action_mode == "discrete" else Box(-1.0, 1.0,
                                                                                     (1,))

    def _check_agent(self, agent):
        if agent not in self.agents:
            raise ValueError(f"unknown `agent` {agent!r}; agents are {self.agents}")

    def options(self, actions: Array) -> Array:
        """Env actions ``[2]`` (discrete) or ``[2, 1]`` (continuous) -> options int32 ``[2]``."""
        if self.action_mode == "discrete":
            actions = jnp.asarray(actions)
            return eqx.error_if(actions, (actions < 0) | (actions >= self.num_options),
                                "MatrixGame: a discrete action is outside 0..K-1"
                                ).astype(jnp.int32)
        a = jnp.reshape(jnp.asarray(actions, jnp.float32), (2,))
        a = eqx.error_if(a, ~jnp.isfinite(a), "MatrixGame: a continuous action is not finite")
        bins = jnp.floor((jnp.clip(a, -1.0, 1.0) + 1.0) / 2.0 * self.num_options)
        return jnp.clip(bins, 0, self.num_options - 1).astype(jnp.int32)

    def reset(self, key: PRNGKey):
        """``(obs, state)``: obs ``{agent: [1.0]}``; the state is the step counter (int32)."""
        del key
        return self.get_obs(), jnp.zeros((), jnp.int32)

    def get_obs(self) -> dict[str, Array]:
        """The constant observation ``[1.0]`` of every agent."""
        return {a: jnp.ones((1,), jnp.float32) for a in self.agents}

    def step_env(self, key: PRNGKey, state, actions: dict):
        del key
        options = self.options(stack_actions(self, actions))
        r = self.payoff[options[0], options[1]]
        done = jnp.ones((), bool)
        rewards = {a: r for a in self.agents}
        dones = {a: done for a in self.agents} | {"__all__": done}
        optimal = jnp.broadcast_to(r >= self.optimal_value, (2,))
        infos = {"option": options, "optimal": optimal}
        return self.get_obs(), state + 1, rewards, dones, infos
