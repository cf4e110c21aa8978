"""Decentralized evaluation of trained actors: returns (and SMAX win rates) of whole episodes."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from infomarl._validation import check_positive_int
from infomarl.envs.spec import vectorize
from infomarl.policies.vm3ac.policy import (
    Policy,
    _resolve_latent,
    draw_latent,
    sample_actions,
    shared_latent,
    stack_frames,
)
from infomarl.types import Array, PRNGKey

__all__ = ["evaluate", "evaluate_episodes", "EvalResult", "EVAL_MODES"]

EVAL_MODES = ("zero", "shared", "sample", "best")


class EvalResult(NamedTuple):
    """Episodes of :func:`evaluate_episodes`.

    Attributes:
        returns: float32 ``[num_episodes]`` each episode's return averaged over agents.
        won: bool ``[num_episodes]`` the episode ended in a win (SMAX; else False).
        length: int32 ``[num_episodes]`` steps (capped at ``max_steps``).
    """

    returns: Array
    won: Array
    length: Array


def _check(policy, num_episodes, mode):
    if not isinstance(policy, Policy):
        raise TypeError(f"`policy` must be a Policy, got {type(policy).__name__}")
    if mode not in EVAL_MODES:
        raise ValueError(f"unknown `mode` {mode!r}; choose from {EVAL_MODES}")
    check_positive_int("num_episodes", num_episodes)
    if mode == "best":
        _resolve_latent(policy, "best")  # a clear error without a chosen z*


_ROUNDS: dict = {}  # (id(env), envs per round, mode, max_steps, history) -> (env, round)


def _make_round(env, per_round: int, mode: str, max_steps: int, history: int = 1):
    """``(E, round(key, policy) -> (returns [E], won [E], length [E]))``, jitted once per env,
    mode and cap (the policy is an argument: every seed reuses the compilation)."""
    probe = vectorize(env, 1)
    vec = probe if per_round == 1 else vectorize(env, per_round, probe.spec)
    spec = vec.spec

    def choose(policy, key_t, seed_key, t, obs, mask):
        m = mask if spec.action_masks else None
        if mode == "sample":
            key_z, key_a = jax.random.split(key_t)
            z = draw_latent(key_z, policy.latent, policy.z_size)
            smp = sample_actions(key_a, policy, obs, z, m)
            return policy.to_env(smp.enc, smp.index)
        if mode == "shared":
            z = shared_latent(seed_key, t, policy.z_size,
                              categorical=policy.latent == "categorical")
        else:
            z = policy.best_z if mode == "best" else policy.zero_latent()
        out = policy.dist(obs, z, m)
        if spec.discrete:
            return jnp.argmax(out, axis=-1).astype(jnp.int32)
        return policy.to_env(jnp.tanh(out[0]), None)

    def frames_of(obs, frames, first):
        """The actors' input after observing ``obs [E, N, O]``: the frame history."""
        if history == 1:
            return obs
        return stack_frames(frames, obs, first)

    @jax.jit
    def one_round(key, policy):
        key_reset, key_shared, key_loop = jax.random.split(key, 3)
        e = vec.num_envs
        seeds = jax.random.split(key_shared, e)
        env_state, obs, _, mask = vec.reset(key_reset)
        if history > 1:
            obs = frames_of(obs, jnp.zeros(obs.shape[:2] + (history, obs.shape[-1])), True)
        zeros = jnp.zeros(e, jnp.float32)
        init = (jnp.zeros((), jnp.int32), env_state, obs, mask, zeros, jnp.zeros(e, bool),
                jnp.zeros(e, bool), jnp.zeros(e, jnp.int32), key_loop)

        def cond(c):
            return (~jnp.all(c[5])) & (c[0] < max_steps)

        def body(c):
            t, env_state, obs, mask, total, finished, won, length, k = c
            k, key_t, key_step = jax.random.split(k, 3)
            inputs = obs if history == 1 else obs.reshape(obs.shape[:2] + (-1,))
            acts = jax.vmap(lambda kt, sd, o, m: choose(policy, kt, sd, t, o, m))(
                jax.random.split(key_t, e), seeds, inputs, mask)
            st = vec.step(key_step, env_state, acts)
            live = ~finished
            total = total + jnp.where(live, st.reward, 0.0)
            won = won | (live & st.won)
            length = length + live.astype(jnp.int32)
            return (t + 1, st.env_state, frames_of(st.obs, obs, st.done), st.mask, total,
                    finished | st.done, won, length, k)

        out = jax.lax.while_loop(cond, body, init)
        return out[4], out[6], out[7]

    return vec.num_envs, one_round


def evaluate_episodes(key: PRNGKey, policy: Policy, env, num_episodes: int, *,
                      mode: str = "zero", max_steps: int = 10_000) -> EvalResult:
    """Run ``num_episodes`` episodes under decentralized execution.

    Args:
        key: PRNG key (env randomness; in ``"shared"`` mode also the agents' common seed).
        policy: the actors.
        env: any env the learner trains on (a JAX env runs its episodes in parallel; a host
            PettingZoo env one after another).
        num_episodes: episodes.
        mode: the execution latent: ``"zero"`` (``z = 0``), ``"best"`` (the critic-chosen
            ``z*``), ``"shared"`` (``z_t`` from the shared seed), each with deterministic
            actions; or ``"sample"`` (``z`` from its prior each step and sampled actions: the
            training-time behaviour). Action masks of the env are honoured.
        max_steps: cap on the steps of an episode.

    Raises:
        ValueError: unknown mode, ``num_episodes`` not positive, ``"best"`` without ``z*``.
    """
    _check(policy, num_episodes, mode)
    per_round = vectorize(env, 1).max_envs or num_episodes
    sig = (id(env), per_round, mode, int(max_steps), policy.history)
    if sig not in _ROUNDS:
        _ROUNDS[sig] = (env, _make_round(env, per_round, mode, int(max_steps), policy.history))
    vec_envs, one_round = _ROUNDS[sig][1]
    rounds = -(-num_episodes // vec_envs)
    parts = [one_round(k, policy) for k in jax.random.split(key, rounds)]
    cat = [jnp.concatenate([p[i] for p in parts])[:num_episodes] for i in range(3)]
    return EvalResult(*cat)


def evaluate(key: PRNGKey, policy: Policy, env, num_episodes: int, *, mode: str = "zero",
             max_steps: int = 10_000) -> Array:
    """Per-agent returns of ``num_episodes`` episodes under decentralized execution.

    See :func:`evaluate_episodes` (which also gives wins and lengths) for the arguments.

    Returns:
        float32 ``[num_episodes]``: each episode's return averaged over agents.
    """
    return evaluate_episodes(key, policy, env, num_episodes, mode=mode,
                             max_steps=max_steps).returns
