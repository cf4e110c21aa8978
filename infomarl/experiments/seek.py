"""Source seeking: arrival-time statistics of the seeking heuristics, batched over episodes."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from infomarl._validation import check_out_dir, check_positive_int
from infomarl.envs.source_seeking import SeekingState, SourceSeeking
from infomarl.experiments._common import binomial_se, bootstrap_se, mean_and_se, plan_and_step
from infomarl.plumes.otto import HitModel
from infomarl.policies.seeking import (
    SEEKING_POLICIES,
    SeekingHeuristic,
    announcement_messages,
    make_seeking_policy,
)
from infomarl.tree import take
from infomarl.types import Array, PRNGKey

__all__ = ["SeekConfig", "EpisodeResults", "make_advance", "run_episodes", "summarize",
           "run_seek"]


class EpisodeResults(NamedTuple):
    """Per-episode outcomes (NumPy, one entry per episode).

    Attributes:
        arrival: moves made when the episode ended (the arrival time if found).
        found: whether an agent reached the source within the step cap.
        messages: hits received from teammates over the episode, summed over agents.
        initial_hit: the initial hit.
        agent_steps: agent-moves of the episodes (``sum(arrival) * A``).
        wall_s: seconds spent (compilation included when ``warmup=False``).
    """

    arrival: np.ndarray
    found: np.ndarray
    messages: np.ndarray
    initial_hit: np.ndarray
    agent_steps: int
    wall_s: float


class _Carry(NamedTuple):
    state: SeekingState  # [B] slots
    episode: Array  # [B] episode each slot runs (num_episodes: idle)
    next_episode: Array  # the next episode to hand out
    arrival: Array  # [E] results by episode
    found: Array
    messages: Array
    initial_hit: Array
    finished: Array  # episodes finished


def _episode_key(key: PRNGKey, episode: Array) -> PRNGKey:
    return jax.random.fold_in(key, episode)


def make_advance(env: SourceSeeking, policy: SeekingHeuristic, chunk: int):
    """A jitted ``advance(key, carry) -> carry`` running ``chunk`` steps of every slot.

    ``B`` slots (a ``vmap`` axis) run episodes back to back: a slot whose episode ends writes
    the episode's outcome at its index and starts the next episode not yet handed out, so no
    slot idles while episodes remain (a batch of fixed episodes would wait for its slowest).
    Episode ``e`` resets with ``fold_in(fold_in(key, e), 0)`` and takes step ``t`` with
    ``fold_in(fold_in(key, e), t + 1)``: outcomes do not depend on the number of slots, the
    chunking or the order in which episodes finish.
    """
    chunk = check_positive_int("chunk", chunk)

    def step_slot(key, episode, state: SeekingState):
        k = jax.random.fold_in(_episode_key(key, episode), state.step + 1)
        # The env counts the announced cells itself (announcement_messages).
        _, new, _, dones, info = plan_and_step(env, policy, k, state, announce=False)
        return new, dones["__all__"], info

    def reset_slot(key, episode):
        return env.reset(jax.random.fold_in(_episode_key(key, episode), 0))[1]

    def one_step(key, c: _Carry) -> _Carry:
        num = c.arrival.shape[0]
        active = c.episode < num
        new, done, info = jax.vmap(step_slot, in_axes=(None, 0, 0))(key, c.episode, c.state)
        ended = done & active
        where = jnp.where(ended, c.episode, num)  # out of range: dropped
        arrival = c.arrival.at[where].set(info["arrival"], mode="drop")
        found = c.found.at[where].set(info["found"], mode="drop")
        messages = c.messages.at[where].set(jnp.sum(info["messages"], -1), mode="drop")
        initial = c.initial_hit.at[where].set(c.state.initial_hit, mode="drop")
        rank = jnp.cumsum(ended) - 1
        episode = jnp.where(ended, jnp.minimum(c.next_episode + rank, num), c.episode)
        fresh = jax.vmap(reset_slot, in_axes=(None, 0))(key, episode)
        state = jax.tree.map(
            lambda r, n: jnp.where(jnp.reshape(ended, (-1,) + (1,) * (n.ndim - 1)), r, n),
            fresh, new)
        return _Carry(state, episode, c.next_episode + jnp.sum(ended), arrival, found,
                      messages, initial, c.finished + jnp.sum(ended))

    def advance(key, carry: _Carry) -> _Carry:
        def body(c, _):
            return one_step(key, c), None

        return jax.lax.scan(body, carry, None, length=chunk)[0]

    return jax.jit(advance)


def _init(key: PRNGKey, env: SourceSeeking, num_slots: int, num_episodes: int) -> _Carry:
    episode = jnp.arange(num_slots)
    state = jax.vmap(lambda e: env.reset(jax.random.fold_in(_episode_key(key, e), 0))[1])(
        episode)
    zeros = jnp.zeros((num_episodes,), jnp.int32)
    return _Carry(state, episode, jnp.asarray(num_slots, jnp.int32), zeros,
                  jnp.zeros((num_episodes,), bool), zeros, zeros, jnp.zeros((), jnp.int32))


def _compact(carry: _Carry, num_episodes: int, factor: int = 8) -> _Carry:
    """Once every episode is handed out and at most ``1/factor`` of the slots still run, move
    those to ``factor`` times fewer slots (the straggling episodes then cost that much less;
    ``advance`` compiles once per slot count). Outcomes are unchanged: each episode's keys
    depend only on its index."""
    slots = carry.episode.shape[0]
    if slots < factor or int(carry.next_episode) < num_episodes:
        return carry
    live = np.flatnonzero(np.asarray(carry.episode) < num_episodes)
    small = slots // factor
    if live.size > small:
        return carry
    idx = np.concatenate([live, np.full(small - live.size, live[0] if live.size else 0)])
    idle = jnp.arange(small) >= live.size
    state = take(carry.state, idx)
    episode = jnp.where(idle, num_episodes, carry.episode[idx])
    return carry._replace(state=state, episode=episode)


def run_episodes(key: PRNGKey, env: SourceSeeking, policy: SeekingHeuristic,
                 num_episodes: int, *, batch: int = 256, chunk: int = 8,
                 progress: bool = False, advance=None, compact: bool = True) -> EpisodeResults:
    """Run ``num_episodes`` episodes to their ends on ``batch`` parallel slots (``vmap``).

    Slots run episodes back to back (see :func:`make_advance`), in jitted chunks of ``chunk``
    steps, until every episode has found the source or reached ``env.max_steps``; the last,
    straggling episodes move to 8x (then 64x) fewer slots. Episode
    ``e``'s randomness comes from ``fold_in(key, e)``, so results do not depend on ``batch``
    or ``chunk``.

    Args:
        key: PRNG key.
        env: the ``SourceSeeking`` env.
        policy: a :class:`~infomarl.policies.seeking.SeekingHeuristic`.
        num_episodes: episodes to run.
        batch: parallel slots (at most ``num_episodes``).
        chunk: steps per jitted call.
        progress: show a progress bar over episodes.
        advance: a prebuilt :func:`make_advance` for this env, policy and chunk (optional).
        compact: move the stragglers to fewer slots (each smaller slot count compiles
            ``advance`` once more: worth it for long runs, not for a few hundred episodes).

    Returns:
        :class:`EpisodeResults`.
    """
    num_episodes = check_positive_int("num_episodes", num_episodes)
    batch = min(check_positive_int("batch", batch), num_episodes)
    advance = make_advance(env, policy, chunk) if advance is None else advance
    bar = tqdm(total=num_episodes, desc=policy.name, disable=not progress, leave=False)
    start = time.perf_counter()
    carry = _init(key, env, batch, num_episodes)
    done = 0
    while done < num_episodes:
        carry = advance(key, carry)
        now = int(carry.finished)
        bar.update(now - done)
        done = now
        if compact:
            carry = _compact(carry, num_episodes)
    wall = time.perf_counter() - start
    bar.close()
    arrival = np.asarray(carry.arrival)
    return EpisodeResults(arrival, np.asarray(carry.found), np.asarray(carry.messages),
                          np.asarray(carry.initial_hit), int(arrival.sum()) * env.num_agents,
                          wall)


def summarize(results: EpisodeResults, max_steps: int) -> dict:
    """Arrival-time statistics with standard errors.

    ``mean`` / ``median`` / ``p95`` are over the episodes that found the source (moves);
    the mean's standard error is ``std / sqrt(n)``, the median's and 95th percentile's are
    bootstrap estimates (400 resamples); with a single arrival they are ``inf`` (no spread
    to estimate them from). ``failure_rate`` (not found within ``max_steps``) has the
    binomial ``sqrt(f (1 - f) / n)``.
    """
    t = results.arrival[results.found].astype(np.float64)
    n_all = results.arrival.size
    fail = 1.0 - t.size / n_all
    out = {"episodes": int(n_all), "found": int(t.size), "max_steps": int(max_steps),
           "failure_rate": fail, "failure_rate_se": binomial_se(fail, n_all)}
    if t.size:
        spread = t.size > 1
        mean, mean_se = mean_and_se(t)
        out.update(
            mean=mean,
            mean_se=mean_se if spread else float("inf"),
            std=float(t.std(ddof=1)) if spread else float("nan"),
            median=float(np.median(t)),
            median_se=bootstrap_se(t, np.median) if spread else float("inf"),
            p95=float(np.percentile(t, 95)),
            p95_se=bootstrap_se(t, lambda v: np.percentile(v, 95)) if spread
            else float("inf"))
    out["messages_per_episode"] = float(results.messages.mean())
    return out


@dataclass(frozen=True)
class SeekConfig:
    """Settings of ``infomarl seek``.

    Attributes:
        dims: space dimensions (1-3).
        lambda_over_dx: plume length scale in cells (>= 1).
        r_dt: source rate times the time step (> 0).
        policies: heuristics to run: names of ``SEEKING_POLICIES`` (a tuple, or one string
            of comma-separated names, or ``"all"``; stored as the tuple of names).
        episodes: episodes per policy.
        num_agents: agents in the team (sharing hits over a complete graph).
        max_steps: step cap (episodes not found by then count as failures).
        batch: episodes per vectorised batch.
        chunk: steps per jitted call.
        seed: seed of the episodes (the same episodes for every policy).
        out: output folder (``seek.json``, ``seek.png``).
        progress: show progress bars.
    """

    dims: int = 2
    lambda_over_dx: float = 3.0
    r_dt: float = 2.0
    policies: tuple[str, ...] = SEEKING_POLICIES
    episodes: int = 1000
    num_agents: int = 1
    max_steps: int = 1000
    batch: int = 256
    chunk: int = 16
    seed: int = 0
    out: str = "results"
    progress: bool = True

    def __post_init__(self):
        policies = self.policies
        if isinstance(policies, str):
            policies = (SEEKING_POLICIES if policies == "all"
                        else tuple(p.strip() for p in policies.split(",")))
        policies = tuple(policies)
        for p in policies:
            if p not in SEEKING_POLICIES:
                raise ValueError(f"`policies`: unknown policy {p!r}; choose from "
                                 f"{SEEKING_POLICIES} or 'all'")
        if not policies:
            raise ValueError("`policies` must name at least one policy")
        object.__setattr__(self, "policies", policies)
        for name in ("episodes", "num_agents", "max_steps", "batch", "chunk"):
            check_positive_int(name, getattr(self, name))
        check_out_dir("out", self.out)


def run_seek(config: SeekConfig) -> dict:
    """Run every policy of ``config`` on the same episodes; write ``seek.json``/``seek.png``.

    Returns:
        The summary dict written to ``seek.json``: the model (grid, ``H``), and per policy the
        :func:`summarize` statistics plus throughput (agent-steps per second, compilation
        included).
    """
    model = HitModel.otto(config.dims, config.lambda_over_dx, config.r_dt)
    env = SourceSeeking(model, config.num_agents, config.max_steps)
    key = jax.random.key(config.seed)
    summary = {"config": asdict(config), "grid_size": model.grid_size,
               "num_hits": model.num_hits, "policies": {}}
    arrivals = {}
    for name in config.policies:
        res = run_episodes(key, env, make_seeking_policy(name), config.episodes,
                           batch=config.batch, chunk=config.chunk, progress=config.progress)
        stats = summarize(res, config.max_steps)
        stats["agent_steps_per_s"] = res.agent_steps / res.wall_s
        stats["announcements_per_step"] = announcement_messages(env.adjacency)
        summary["policies"][name] = stats
        arrivals[name] = res.arrival[res.found]
    out = check_out_dir("out", config.out, create=True)
    (out / "seek.json").write_text(json.dumps(summary, indent=2))
    _figure(arrivals, summary, out / "seek.png")
    return summary


def _figure(arrivals: dict, summary: dict, path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.add_subplot()
    top = max([int(np.percentile(a, 99)) for a in arrivals.values() if a.size] + [1])
    bins = np.arange(0, top + 2) - 0.5 if top < 120 else 60
    for name, a in arrivals.items():
        if a.size:
            s = summary["policies"][name]
            ax.hist(a, bins=bins, histtype="step", density=True,
                    label=f"{name}: {s['mean']:.1f} ± {s['mean_se']:.1f} "
                          f"(fail {100 * s['failure_rate']:.0f}%)")
    ax.set_xlabel("arrival time (steps)")
    ax.set_ylabel("fraction of episodes")
    c = summary["config"]
    ax.set_title(f"{c['dims']}-D, lambda/dx = {c['lambda_over_dx']}, R dt = {c['r_dt']}, "
                 f"grid {summary['grid_size']}, {c['num_agents']} agent(s)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
