"""Training: :func:`make_trainer` (init / chunk / finalize) and :func:`make_train` (one run).

One iteration steps ``num_envs`` envs through :func:`~infomarl.envs.spec.vectorize` (a JAX env
vmapped, or a host env behind its callback adapter: the same code either way), adds the
transitions to a flashbax item buffer, then runs ``updates_per_step`` gradient updates, each
made of small steps: :func:`critic step <_Updater.critic_step>` (every update),
actor / variational-q / temperature steps (every ``actor_every``-th update), and the Polyak
update of the target critics (``optax.incremental_update``). The MI diagnostics (the bound, the
actual MI between actions, ``I(a; z)``) are computed once per chunk on one replayed batch, not
in the updates. ``finalize`` chooses the execution latent ``z*`` with the centralized critic.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from infomarl.envs.spec import EnvSpec, vectorize
from infomarl.policies.networks import Critic, VariationalQ
from infomarl.policies.vm3ac import losses as L
from infomarl.policies.vm3ac.config import VM3ACConfig
from infomarl.policies.vm3ac.policy import (
    MASK_LOGIT,
    Policy,
    draw_latent,
    init_policy,
    mixture_latents,
    sample_actions,
    sample_from_noise,
    stack_frames,
)
from infomarl.types import Array, PRNGKey

__all__ = ["Params", "OptStates", "TrainState", "RewardStats", "Trainer", "init_params",
           "make_trainer", "make_train", "choose_latent", "sequence_batch", "LOSS_NAMES",
           "MI_NAMES", "RL_EXTRA_HINT"]

RL_EXTRA_HINT = 'pip install "infomarl[rl]"'
LOSS_NAMES = ("critic_loss", "actor_loss", "q_loss", "alpha", "entropy")
MI_NAMES = ("mi_bound", "mi_actions", "mi_latent")
NUM_LATENT_CANDIDATES = 32  # Gaussian z* candidates: z = 0 and 31 prior draws
MI_SAMPLES = 128  # joint actions of the continuous (KSG) action-MI diagnostic


def _flashbax():
    """The replay buffer library, imported where it is needed (an optional dependency)."""
    try:
        import flashbax
    except ImportError as err:
        raise ImportError(f"the VM3-AC / MASAC learner needs the flashbax replay buffer: "
                          f"{RL_EXTRA_HINT}") from err
    return flashbax


class Params(eqx.Module):
    """All learned parameters.

    Attributes:
        policy: the actors (and the chosen execution latent).
        critics: twin critics, stacked on a leading axis 2.
        target_critics: their Polyak averages.
        qnets: one-vs-rest variational ``q^j``, stacked over agents.
        log_alpha: log temperature (scalar).
        target_policy: the Polyak average of ``policy`` (MADDPG's target actors), or
            ``None`` (the soft learners have none).
    """

    policy: Policy
    critics: Critic
    target_critics: Critic
    qnets: VariationalQ
    log_alpha: Array
    target_policy: Policy | None = None


def init_params(key: PRNGKey, config: VM3ACConfig, spec: EnvSpec) -> Params:
    """Fresh parameters for ``spec`` (actors per agent, twin critics, q per agent)."""
    key_actor, key_critic, key_q = jax.random.split(key, 3)
    n, a = spec.num_agents, spec.action_dim
    policy = init_policy(key_actor, spec, config.z_size, config.latent, config.hidden,
                         config.latent_input, shared=config.share_actors,
                         history=config.obs_history)
    critics = eqx.filter_vmap(lambda k: Critic(spec.state_dim, n * a, config.hidden,
                                               action_input=config.action_input, key=k))(
        jax.random.split(key_critic, 2))
    qnets = eqx.filter_vmap(lambda k: VariationalQ(spec.state_dim, n, a, spec.discrete,
                                                   config.q_widths,
                                                   action_input=config.action_input, key=k))(
        jax.random.split(key_q, n))
    return Params(policy, critics, critics, qnets,
                  jnp.asarray(math.log(config.alpha), jnp.float32),
                  policy if config.learner == "maddpg" else None)


class OptStates(NamedTuple):
    """Optimizer states of the actors, critics, variational q and log temperature."""

    actor: Any
    critic: Any
    q: Any
    alpha: Any


class Optimizers(NamedTuple):
    """The four optax transformations (built once per trainer)."""

    actor: optax.GradientTransformation
    critic: optax.GradientTransformation
    q: optax.GradientTransformation
    alpha: optax.GradientTransformation

    @classmethod
    def build(cls, config: VM3ACConfig) -> Optimizers:
        def adam(lr):
            return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr))

        return cls(adam(config.actor_lr), adam(config.critic_lr), adam(config.q_lr),
                   optax.adam(config.alpha_lr))

    def init(self, params: Params) -> OptStates:
        return OptStates(self.actor.init(params.policy), self.critic.init(params.critics),
                         self.q.init(params.qnets), self.alpha.init(params.log_alpha))


class TrainState(NamedTuple):
    """The whole state of a run (a pytree; one seed).

    Attributes:
        params: :class:`Params`.
        opt: :class:`OptStates`.
        buffer: the flashbax buffer state.
        env_state: batched env states ``[num_envs]`` (a step counter for a host env).
        obs: ``[E, N, obs_dim]`` current observations; state_vec: ``[E, state_dim]``;
        mask: ``[E, N, n]`` available actions.
        episode_return: ``[E]`` running per-agent return of the current episodes.
        key: the run's PRNG key.
        iteration: iterations done (int32).
        frames: ``[E, N, H, O]`` each agent's last ``H = obs_history`` observations (what
            its actor reads), or ``None`` (``obs_history = 1``).
        reward_stats: :class:`RewardStats` (``normalize_reward``), or ``None``.
    """

    params: Params
    opt: OptStates
    buffer: Any
    env_state: Any
    obs: Array
    state_vec: Array
    mask: Array
    episode_return: Array
    key: Array
    iteration: Array
    frames: Any = None
    reward_stats: Any = None


class RewardStats(NamedTuple):
    """Running statistics of the discounted return, for ``normalize_reward``.

    Attributes:
        ret: ``[E]`` each env's discounted return so far in its episode (learner's units).
        count, mean, m2: Welford's count, mean and sum of squared deviations of ``ret`` over
            every step collected.
    """

    ret: Array
    count: Array
    mean: Array
    m2: Array

    @classmethod
    def init(cls, num_envs: int) -> RewardStats:
        z = jnp.zeros((), jnp.float32)
        return cls(jnp.zeros(num_envs, jnp.float32), z, z, z)

    def update(self, reward: Array, done: Array, gamma: float) -> RewardStats:
        """After one step of every env: ``reward [E]``, ``done [E]``."""
        ret = self.ret * gamma + reward
        n = jnp.asarray(ret.shape[0], jnp.float32)
        b_mean = jnp.mean(ret)
        b_m2 = jnp.sum((ret - b_mean) ** 2)
        count = self.count + n
        delta = b_mean - self.mean
        mean = self.mean + delta * n / count
        m2 = self.m2 + b_m2 + delta ** 2 * self.count * n / count
        return RewardStats(jnp.where(done, 0.0, ret), count, mean, m2)

    def scale(self) -> Array:
        """The return's standard deviation (1 until two steps were seen; floored at 1e-4)."""
        var = self.m2 / jnp.maximum(self.count - 1.0, 1.0)
        return jnp.where(self.count > 1, jnp.sqrt(jnp.maximum(var, 1e-8)), 1.0)


class Trainer(NamedTuple):
    """What :func:`make_trainer` builds.

    Attributes:
        init: ``init(key) -> TrainState``.
        chunk: ``chunk(state) -> (state, metrics)``: ``steps_per_chunk`` iterations; metrics
            are scalars: ``env_steps`` (cumulative transitions), ``episodes`` and
            ``mean_return`` (mean per-agent return of the episodes completed in the chunk,
            NaN if none), ``win_rate`` (SMAX only: the share of those episodes won),
            ``critic_loss``, ``actor_loss``, ``q_loss``, ``alpha``, ``entropy`` (mean per
            agent), and on one replayed batch at the chunk's end ``mi_bound`` (the
            configured bound, mean per agent, nats; NaN without MI), ``mi_actions`` (the
            actual MI between agents' actions given the state, mean over pairs) and
            ``mi_latent`` (``I(a^j; z | s)``, mean over agents).
        finalize: ``finalize(state) -> state`` with the execution latent ``z*`` chosen.
        num_chunks: chunks in ``config.total_steps``.
        spec: the :class:`~infomarl.envs.spec.EnvSpec`.
        config: the config.
        host: the env runs on the host (PettingZoo): the functions jit but do not vmap, and
            a run cannot resume from a checkpoint.
    """

    init: Any
    chunk: Any
    finalize: Any
    num_chunks: int
    spec: EnvSpec
    config: VM3ACConfig
    host: bool


def _default_target_entropy(spec: EnvSpec) -> float:
    return 0.2 * math.log(spec.action_dim) if spec.discrete else -float(spec.action_dim)


def sequence_batch(seq: dict, *, history: int, n_step: int, gamma: float,
                   world_state: bool) -> dict:
    """The replayed transitions of sampled sequences: frame histories and n-step targets.

    Each sequence holds ``L = history - 1 + n_step`` consecutive steps of one env; the
    transition is the one at index ``t0 = history - 1``. Its actor input is the last
    ``history`` observations up to ``t0`` that belong to its episode (zeros before the
    episode's start, oldest first); its reward the ``n_step``-step discounted sum, cut at the
    episode's end; its bootstrap point the step ``e`` where the episode ended in the window
    (else ``n_step - 1``), with ``discount = gamma^(e + 1) (1 - terminated_e)`` and the next
    input the history at ``t0 + e`` shifted by that step's true next observation.

    Args:
        seq: arrays ``[B, L, ...]``: ``obs [B, L, N, O]``, ``action``, ``reward``,
            ``terminated``, ``done`` (1.0 where the episode ended after the step),
            ``next_obs``, ``mask`` / ``next_mask`` and ``state`` / ``next_state`` where
            present.
        history, n_step, gamma: as in :class:`~infomarl.policies.vm3ac.config.VM3ACConfig`.
        world_state: ``seq`` has ``state`` / ``next_state`` (else the critic's state is the
            concatenation of the agents' current observations).

    Returns:
        a batch for the updates: ``obs`` / ``next_obs`` ``[B, N, history * O]``, ``state``,
        ``next_state``, ``action``, ``reward``, ``discount``, ``terminated`` and the masks.
    """
    done = seq["done"] > 0.5  # [B, L]
    b, length = done.shape
    t0 = history - 1
    rows = jnp.arange(b)
    # cum[:, k]: episode ends among the steps before k.
    cum = jnp.concatenate([jnp.zeros((b, 1), jnp.int32),
                           jnp.cumsum(done.astype(jnp.int32), axis=1)], axis=1)

    def frames_at(t):  # t [B]: the history up to step t, [B, N, H * O]
        idx = t[:, None] + jnp.arange(1 - history, 1)[None]  # [B, H]
        safe = jnp.clip(idx, 0, length - 1)
        same = (idx >= 0) & (cum[rows, t][:, None] - cum[rows[:, None], safe] == 0)
        frames = jnp.where(same[..., None, None], seq["obs"][rows[:, None], safe], 0.0)
        n, o = frames.shape[2], frames.shape[3]
        return jnp.transpose(frames, (0, 2, 1, 3)).reshape(b, n, history * o)

    window = done[:, t0:t0 + n_step]  # [B, n]
    ended = jnp.any(window, axis=1)
    e = jnp.where(ended, jnp.argmax(window, axis=1), n_step - 1)  # bootstrap step
    alive = jnp.arange(n_step)[None] <= e[:, None]
    powers = gamma ** jnp.arange(n_step, dtype=jnp.float32)
    reward = jnp.sum(jnp.where(alive, seq["reward"][:, t0:t0 + n_step], 0.0) * powers, axis=1)
    at = t0 + e
    terminated = seq["terminated"][rows, at]
    discount = gamma ** (e + 1.0) * (1.0 - terminated)
    t0s = jnp.full((b,), t0, jnp.int32)
    cur = frames_at(t0s)
    nxt_single = seq["next_obs"][rows, at]  # [B, N, O]
    last = frames_at(at)
    o = nxt_single.shape[-1]
    nxt = jnp.concatenate([last[..., o:], nxt_single], axis=-1)
    out = {"obs": cur, "action": seq["action"][:, t0], "reward": reward, "discount": discount,
           "terminated": terminated, "next_obs": nxt}
    if world_state:
        out["state"], out["next_state"] = seq["state"][:, t0], seq["next_state"][rows, at]
    else:
        out["state"] = seq["obs"][:, t0].reshape(b, -1)
        out["next_state"] = nxt_single.reshape(b, -1)
    if "mask" in seq:
        out["mask"], out["next_mask"] = seq["mask"][:, t0], seq["next_mask"][rows, at]
    return out


def _encode(spec: EnvSpec, action: Array) -> Array:
    """Stored actions (``[..., N]`` ints, ``[..., N, d]`` in [-1, 1]) -> ``[..., N, A]``."""
    if spec.discrete:
        return jax.nn.one_hot(action, spec.action_dim, dtype=jnp.float32)
    return action


class _Updater:
    """The gradient update and its steps, for one config and env (closures over both)."""

    def __init__(self, config: VM3ACConfig, spec: EnvSpec, opts: Optimizers):
        self.config, self.spec, self.opts = config, spec, opts
        self.target_entropy = (_default_target_entropy(spec) if config.target_entropy is None
                               else float(config.target_entropy))

    # -- latents --------------------------------------------------------------------------
    @property
    def own_first(self) -> bool:
        """The mixture's first component is each transition's own ``z`` (Gaussian latents):
        the shared latents of :meth:`latents` are the others."""
        return self.config.latent == "gaussian" and self.config.z_size > 0

    def latents(self, key: PRNGKey, b: int):
        """``z [B, Z]`` from the prior, one per transition, and the marginal's mixture
        ``(zs [M, Z], lw [M'])`` shared by the batch.

        For a Gaussian latent each transition's mixture is its own ``z`` followed by ``K =
        mixture_size`` prior draws shared by the batch (``zs`` holds the ``K`` draws, ``lw``
        the ``K + 1`` weights, :attr:`own_first`): each transition's estimate of its marginal
        policy is distributed as with draws of its own (only the estimates of different
        transitions become correlated), an update draws ``B Z + K Z`` normals instead of
        ``B (K + 1) Z``, and the mixture's heads stay one matrix product over the batch
        instead of ``B N`` small ones (at the MPE preset with 4 seeds a VM3-AC update took
        about 10 % less time on a CPU than with the mixture repeated per transition). A
        categorical latent's mixture is its every value."""
        c = self.config
        key_z, key_m = jax.random.split(key)
        z = jax.vmap(lambda k: draw_latent(k, c.latent, c.z_size))(jax.random.split(key_z, b))
        zs, lw = mixture_latents(key_m, z[0], c.latent, c.z_size, c.mixture_size)  # [M, Z]
        if self.own_first:  # row 0 is z[0]: every transition puts its own z there
            zs = zs[1:]
        return z, zs, lw

    def masks(self, batch: dict, prefix: str):
        return batch.get(prefix + "mask") if self.spec.action_masks else None

    def noise(self, key, b: int) -> Array:
        """The sampling noise of ``b`` joint actions (one draw for the batch): ``[B, N]``
        uniform (discrete, for inverse-CDF sampling) or ``[B, N, d]`` standard normal."""
        n, d = self.spec.num_agents, self.spec.action_dim
        if self.spec.discrete:
            return jax.random.uniform(key, (b, n))
        return jax.random.normal(key, (b, n, d))

    def sample_batch(self, key, policy, obs, z, mask, features=None):
        """Joint actions ``[B, ...]`` of ``obs [B, N, O]`` under latents ``z [B, Z]``;
        ``features``: ``policy.features`` of ``obs`` (``[B, N, F]``) if already computed."""
        if features is None:
            features = jax.vmap(policy.features)(obs)
        return jax.vmap(lambda o, zz, e, m, f: sample_from_noise(policy, o, zz, e, m,
                                                                  features=f))(
            obs, z, self.noise(key, obs.shape[0]), mask, features)

    def bound(self, policy, qnets, obs, states, z, zs, lw, smp, mask, features=None):
        """``[B, N]`` per-agent bound terms of joint samples ``smp`` drawn under ``z [B, Z]``,
        with the mixture ``(zs, lw)`` of :meth:`latents` (``features`` as in
        :meth:`sample_batch`)."""
        bound, discrete = self.config.mi_bound, self.spec.discrete
        if mask is None:
            mask = jnp.ones(smp.index.shape + (self.spec.action_dim,), bool)
        if features is None:
            features = jax.vmap(policy.features)(obs)

        def one(o, s, zz, sm, m, f):
            h = L.policy_entropies(policy, o, zz, zs, lw, sm, bound, m if discrete else None,
                                   features=f, own=self.own_first)
            return L.mi_bound_terms(h, L.log_q(qnets, s, sm, discrete))

        return jax.vmap(one)(obs, states, z, smp, mask, features)

    # -- the steps ------------------------------------------------------------------------
    def critic_step(self, key, params: Params, opt_state, batch: dict, beta):
        """One critic update on ``batch`` (MI weight ``beta``): ``(critics, opt_state, loss)``."""
        c = self.config
        alpha = jnp.exp(params.log_alpha)
        next_obs, next_states = batch["next_obs"], batch["next_state"]
        next_mask = self.masks(batch, "next_")
        key_z, key_a = jax.random.split(key)
        z, zs, lw = self.latents(key_z, next_obs.shape[0])
        feats = jax.vmap(params.policy.features)(next_obs)  # shared by the draw and the bound
        nxt = self.sample_batch(key_a, params.policy, next_obs, z, next_mask, feats)
        q_next = jax.vmap(lambda s, e: L.q_values(params.target_critics, s, e))(next_states,
                                                                               nxt.enc)
        if c.use_mi:
            bound_next = jnp.sum(self.bound(params.policy, params.qnets, next_obs, next_states,
                                            z, zs, lw, nxt, next_mask, feats), axis=-1)
        else:
            bound_next = jnp.zeros(next_obs.shape[0])
        y = L.soft_target(q_next, nxt.logp, bound_next, batch["reward"], batch["terminated"],
                          gamma=c.gamma, alpha=alpha, beta=beta,
                          discount=batch.get("discount"))
        loss, grads = jax.value_and_grad(L.critic_loss)(
            params.critics, batch["state"], _encode(self.spec, batch["action"]),
            jax.lax.stop_gradient(y))
        updates, opt_state = self.opts.critic.update(grads, opt_state, params.critics)
        return optax.apply_updates(params.critics, updates), opt_state, loss

    def actor_step(self, key, params: Params, opt_state, batch: dict, beta,
                   reward_weight=1.0, q_opt_state=None):
        """One actor update: ``(policy, opt_state, loss, entropy [B, N], sample, q_fit)``;
        ``reward_weight`` multiplies the critic's value in the objective (0 in the MI
        warm-up). ``sample`` is the batch of joint actions the objective drew from the
        current policies (a constant), which the variational-q step then fits.

        Discrete actions with ``q_opt_state`` (the MI bound on): the first variational-q
        step is taken here, from the same pass (:func:`~infomarl.policies.vm3ac.losses.
        actor_objective_discrete` with ``fit_q``: ``q^j`` at the drawn joint actions once,
        for the actor's score-function terms and for the q loss), and ``q_fit`` is
        ``(qnets, q_opt_state, q_loss)``; else ``q_fit`` is ``None``."""
        c, spec = self.config, self.spec
        # The warm-up has its own temperature (``mi_warmup_alpha``).
        alpha = (jnp.exp(params.log_alpha) * reward_weight
                 + c.mi_warmup_alpha * (1.0 - reward_weight))
        obs, states, mask = batch["obs"], batch["state"], self.masks(batch, "")
        b = obs.shape[0]
        key_z, key_a = jax.random.split(key)
        z, zs, lw = self.latents(key_z, b)
        kw = dict(alpha=alpha, beta=beta, bound=c.mi_bound, use_mi=c.use_mi,
                  reward_weight=reward_weight, own=self.own_first)
        q_fit = None
        if spec.discrete:
            fit_q = q_opt_state is not None
            (_, aux), (grads, q_grads) = jax.value_and_grad(
                L.actor_objective_discrete, argnums=(0, 2), has_aux=True)(
                params.policy, params.critics, params.qnets, obs, states, z, zs, lw,
                self.noise(key_a, b), mask, cross=c.mi_cross_grad, fit_q=fit_q, **kw)
            loss, ent, cur = aux.actor_loss, aux.entropy, aux.sample
            if fit_q:
                q_updates, q_opt_state = self.opts.q.update(q_grads, q_opt_state, params.qnets)
                q_fit = (optax.apply_updates(params.qnets, q_updates), q_opt_state,
                         aux.q_loss)
        else:
            noise = self.noise(key_a, b)
            (loss, cur), grads = jax.value_and_grad(L.actor_objective_continuous,
                                                    has_aux=True)(
                params.policy, params.critics, params.qnets, obs, states, z, zs, lw, noise,
                **kw)
            ent = -cur.logp
        updates, opt_state = self.opts.actor.update(grads, opt_state, params.policy)
        return (optax.apply_updates(params.policy, updates), opt_state, loss, ent,
                jax.lax.stop_gradient(cur), q_fit)

    def q_step(self, key, params: Params, opt_state, batch: dict, sample=None):
        """One variational-q update on joint samples of the current policies (``sample``, or
        fresh ones when ``None``): ``(qnets, opt_state, loss)``."""
        if sample is None:
            obs, mask = batch["obs"], self.masks(batch, "")
            key_z, key_a = jax.random.split(key)
            z, _, _ = self.latents(key_z, obs.shape[0])
            sample = self.sample_batch(key_a, params.policy, obs, z, mask)
        loss, grads = jax.value_and_grad(L.variational_loss)(params.qnets, batch["state"],
                                                             sample, self.spec.discrete)
        updates, opt_state = self.opts.q.update(grads, opt_state, params.qnets)
        return optax.apply_updates(params.qnets, updates), opt_state, loss

    def entropy_target(self, mask):
        """The per-agent entropy target: ``target_entropy_ratio x log(legal actions)`` of each
        replayed state (``[B, N]``, masks ``[B, N, n]``) where the ratio is set, else the
        constant target (a float)."""
        c = self.config
        if c.target_entropy_ratio is None or not self.spec.discrete:
            return self.target_entropy
        legal = (jnp.full(mask.shape[:-1], self.spec.action_dim, jnp.float32) if mask is None
                 else jnp.sum(mask, axis=-1).astype(jnp.float32))
        return c.target_entropy_ratio * jnp.log(jnp.maximum(legal, 1.0))

    def temperature_step(self, params: Params, opt_state, ent: Array, target=None):
        """One temperature update toward the target entropy (``target``: a float, or
        ``[B, N]`` per state and agent; ``None``: the config's constant):
        ``(log_alpha, opt_state)``."""
        target = self.target_entropy if target is None else target
        grad = jax.grad(L.temperature_loss)(params.log_alpha, ent, target)
        updates, opt_state = self.opts.alpha.update(grad, opt_state, params.log_alpha)
        return optax.apply_updates(params.log_alpha, updates), opt_state

    def beta(self, progress):
        """The MI weight at ``progress`` (0 .. 1) of the run's updates."""
        c = self.config
        if c.beta_mi_end is None:
            return float(c.beta_mi)
        frac = jnp.clip(progress, 0.0, 1.0)
        return c.beta_mi + (c.beta_mi_end - c.beta_mi) * frac

    def update(self, key, params: Params, opt: OptStates, batch: dict, do_actor, progress,
               warmup=False):
        """One gradient update at ``progress`` (0 .. 1) of the run: ``(params, opt, losses)``.

        ``warmup``: a reward-free MI warm-up update (the actor's objective leaves out the
        critic's value; see ``VM3ACConfig.mi_warmup_updates``)."""
        c = self.config
        beta = self.beta(progress)
        reward_weight = 1.0 - jnp.asarray(warmup, jnp.float32)
        # The warm-up's actor objective is the bound itself (weight 1) plus mi_warmup_alpha x
        # the entropy: without the reward only their ratio matters.
        actor_beta = reward_weight * beta + (1.0 - reward_weight) if c.mi_warmup_updates \
            else beta
        key_critic, key_actor, key_q = jax.random.split(key, 3)
        critics, c_opt, c_loss = self.critic_step(key_critic, params, opt.critic, batch, beta)
        params = eqx.tree_at(lambda p: p.critics, params, critics)

        def actor_part(args):
            params, opt = args
            fused = c.use_mi and self.spec.discrete  # the first q step in the actor's pass
            policy, a_opt, a_loss, ent, drawn, q_fit = self.actor_step(
                key_actor, params, opt.actor, batch, actor_beta, reward_weight,
                opt.q if fused else None)
            if c.use_mi:
                q_opt, qnets = opt.q, params.qnets
                # q refit faster than the actor: the first step on the joint actions the actor
                # step drew (from the same, not yet updated, policies), further ones on fresh
                # draws.
                for i, k in enumerate(jax.random.split(key_q, c.q_steps)):
                    if i == 0 and fused:
                        qnets, q_opt, q_loss = q_fit
                        continue
                    qnets, q_opt, q_loss = self.q_step(
                        k, eqx.tree_at(lambda p: p.qnets, params, qnets), q_opt, batch,
                        drawn if i == 0 else None)
            else:
                qnets, q_opt, q_loss = params.qnets, opt.q, jnp.zeros(())
            if c.learn_alpha:
                target = (None if c.target_entropy_ratio is None else
                          self.entropy_target(self.masks(batch, "")))
                log_alpha, t_opt = self.temperature_step(params, opt.alpha, ent, target)
                if c.mi_warmup_updates:  # the temperature waits for the end of the warm-up
                    log_alpha, t_opt = jax.tree.map(
                        lambda new, old: jnp.where(warmup, old, new), (log_alpha, t_opt),
                        (params.log_alpha, opt.alpha))
            else:
                log_alpha, t_opt = params.log_alpha, opt.alpha
            params = Params(policy, params.critics, params.target_critics, qnets, log_alpha)
            return params, opt._replace(actor=a_opt, q=q_opt, alpha=t_opt), a_loss, q_loss, \
                jnp.mean(ent)

        def skip(args):
            params, opt = args
            return params, opt, jnp.zeros(()), jnp.zeros(()), jnp.zeros(())

        if c.actor_every == 1:  # static: no branch to compile
            params, opt, a_loss, q_loss, ent = actor_part((params, opt))
        else:
            params, opt, a_loss, q_loss, ent = jax.lax.cond(do_actor, actor_part, skip,
                                                            (params, opt))
        target = optax.incremental_update(params.critics, params.target_critics, c.tau)
        params = eqx.tree_at(lambda p: p.target_critics, params, target)
        losses = {"critic_loss": c_loss, "actor_loss": a_loss, "q_loss": q_loss,
                  "alpha": jnp.exp(params.log_alpha), "entropy": ent,
                  "actor_updates": jnp.asarray(do_actor, jnp.float32)}
        return params, opt._replace(critic=c_opt), losses

    # -- diagnostics ----------------------------------------------------------------------
    def diagnostics(self, key, params: Params, batch: dict) -> dict:
        """``mi_bound``, ``mi_actions``, ``mi_latent`` (nats) on one replayed batch."""
        c, spec = self.config, self.spec
        policy, obs, states = params.policy, batch["obs"], batch["state"]
        mask = self.masks(batch, "")
        key_z, key_a, key_k = jax.random.split(key, 3)
        z, zs, lw = self.latents(key_z, obs.shape[0])
        smp = self.sample_batch(key_a, policy, obs, z, mask)
        if c.use_mi:
            mi_bound = jnp.mean(self.bound(policy, params.qnets, obs, states, z, zs, lw, smp,
                                           mask))
        else:
            mi_bound = jnp.full((), jnp.nan)
        if spec.discrete:
            m = mask if mask is not None else jnp.ones(smp.index.shape + (spec.action_dim,),
                                                       bool)
            if self.own_first:  # each transition's full mixture: its own z, then the others
                zs = jnp.concatenate([z[:, None], jnp.broadcast_to(zs, (z.shape[0],) + zs.shape)],
                                     axis=1)
                probs = jax.vmap(lambda o, zm, mm: L.mixture_probs(policy, o, zm, mm))(obs, zs, m)
            else:
                probs = jax.vmap(lambda o, mm: L.mixture_probs(policy, o, zs, mm))(obs, m)
            mi_actions = jnp.mean(jax.vmap(L.discrete_action_mi, in_axes=(0, None))(probs, lw))
            mi_latent = jnp.mean(jax.vmap(L.discrete_latent_mi, in_axes=(0, None))(probs, lw))
        else:
            h_marg = jax.vmap(lambda o, zz, sm: L.policy_entropies(
                policy, o, zz, zs, lw, sm, "marginal", own=self.own_first))(obs, z, smp)
            mi_latent = jnp.mean(h_marg + smp.logp_mi)
            mi_actions = self._ksg_action_mi(key_k, policy, obs[0])
        return {"mi_bound": mi_bound, "mi_actions": mi_actions, "mi_latent": mi_latent}

    def _ksg_action_mi(self, key, policy: Policy, obs: Array) -> Array:
        """KSG ``I(a^0; a^1 | s)`` of ``MI_SAMPLES`` joint actions at one state."""
        from infomarl.inference.information import action_mutual_information

        if self.spec.num_agents < 2:
            return jnp.zeros(())
        key_z, key_a = jax.random.split(key)
        z = jax.vmap(lambda k: draw_latent(k, self.config.latent, self.config.z_size))(
            jax.random.split(key_z, MI_SAMPLES))
        smp = jax.vmap(lambda k, zz: sample_actions(k, policy, obs, zz))(
            jax.random.split(key_a, MI_SAMPLES), z)
        return action_mutual_information(smp.pre[:, 0], smp.pre[:, 1], discrete=False)


def choose_latent(key: PRNGKey, params: Params, batch: dict, spec: EnvSpec,
                  config: VM3ACConfig) -> Policy:
    """The policy with ``z*``: the latent whose greedy joint action the critics rate best.

    ``score(z) = mean_b min_k Q_k(s_b, act(o_b, z))`` over the replayed states of ``batch``;
    candidates: every value of a categorical latent, or ``z = 0`` and
    ``NUM_LATENT_CANDIDATES - 1`` prior draws of a Gaussian one.
    """
    policy = params.policy
    if config.z_size == 0:
        return eqx.tree_at(lambda p: p.has_best, policy, jnp.ones((), jnp.float32))
    if config.latent == "categorical":
        cands = jnp.eye(config.z_size, dtype=jnp.float32)
    else:
        cands = jnp.concatenate([jnp.zeros((1, config.z_size)), jax.random.normal(
            key, (NUM_LATENT_CANDIDATES - 1, config.z_size))])
    obs, states = batch["obs"], batch["state"]
    mask = batch.get("mask") if spec.action_masks else None

    def greedy_enc(o, zz, m):
        out = policy.dist(o, zz, m)
        if spec.discrete:
            return jax.nn.one_hot(jnp.argmax(out, -1), spec.action_dim, dtype=jnp.float32)
        return jnp.tanh(out[0])

    def score(zz):
        if mask is None:
            enc = jax.vmap(lambda o: greedy_enc(o, zz, None))(obs)
        else:
            enc = jax.vmap(lambda o, m: greedy_enc(o, zz, m))(obs, mask)
        q = jax.vmap(lambda s, e: jnp.min(L.q_values(params.critics, s, e)))(states, enc)
        return jnp.mean(q)

    best = cands[jnp.argmax(jax.vmap(score)(cands))]
    return eqx.tree_at(lambda p: (p.best_z, p.has_best), policy,
                       (best, jnp.ones((), jnp.float32)))


def _summarize(step_metrics: dict, iteration, config: VM3ACConfig, wins: bool) -> dict:
    count = jnp.sum(step_metrics["episodes"])
    total = jnp.sum(step_metrics["return_sum"])
    learned = jnp.maximum(jnp.sum(step_metrics["learned"]), 1.0)
    actor_w = step_metrics["learned"] * step_metrics["actor_updates"]
    actor_n = jnp.maximum(jnp.sum(actor_w), 1.0)
    out = {"env_steps": (iteration * config.num_envs).astype(jnp.int32),
           "episodes": count.astype(jnp.int32),
           "mean_return": jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)}
    if wins:
        out["win_rate"] = jnp.where(count > 0, jnp.sum(step_metrics["wins"])
                                    / jnp.maximum(count, 1), jnp.nan)
    for k in ("critic_loss", "alpha"):
        out[k] = jnp.sum(step_metrics[k] * step_metrics["learned"]) / learned
    for k in ("actor_loss", "q_loss", "entropy"):
        out[k] = jnp.sum(step_metrics[k] * actor_w) / actor_n
    return out


def _check_sequence_options(config: VM3ACConfig, env, vec) -> None:
    """The options that need episodes of several steps, refused where the env has none."""
    if config.obs_history == 1 and config.n_step == 1:
        return
    from infomarl.envs.matrix_game import MatrixGame

    if isinstance(env, MatrixGame):
        raise ValueError(f"`obs_history` ({config.obs_history}) and `n_step` "
                         f"({config.n_step}) need episodes of several steps; every episode of "
                         f"a MatrixGame is one step (no earlier observation or later reward "
                         f"to use): leave both at 1")
    if vec.host:
        raise ValueError("`obs_history` > 1 and `n_step` > 1 need a JAX env (their replay "
                         "keeps sequences of one env's steps); a host PettingZoo env has "
                         "`num_envs` = 1 and no sequence replay here")
    seq_len = config.obs_history - 1 + config.n_step
    if -(-config.buffer_size // config.num_envs) <= seq_len:
        raise ValueError(f"`buffer_size` ({config.buffer_size}) must hold more than "
                         f"obs_history - 1 + n_step = {seq_len} steps of each of the "
                         f"{config.num_envs} envs")


def make_trainer(config: VM3ACConfig, env) -> Trainer:
    """Build the chunked training functions for ``env``.

    Args:
        config: a :class:`~infomarl.policies.vm3ac.config.VM3ACConfig`.
        env: a JAX env with the JaxMARL functional API (ours, JaxMARL's MPE or SMAX, ...), or
            a :class:`~infomarl.envs.pettingzoo.PettingZooEnv` (a host env; ``num_envs``
            must be 1).

    Returns:
        a :class:`Trainer`.

    Raises:
        TypeError / ValueError: see :func:`~infomarl.envs.spec.env_spec`; a bad ``config``.
        ImportError: flashbax is not installed (``pip install "infomarl[rl]"``).
    """
    if not isinstance(config, VM3ACConfig):
        raise TypeError(f"`config` must be a VM3ACConfig, got {type(config).__name__}")
    fbx = _flashbax()
    vec = vectorize(env, config.num_envs)
    spec = vec.spec
    _check_sequence_options(config, env, vec)
    e, c = config.num_envs, config
    hist, seq = config.obs_history, config.obs_history > 1 or config.n_step > 1
    if seq:  # sequences of one env's consecutive steps: frame histories and n-step returns
        seq_len = hist - 1 + config.n_step
        buffer = fbx.make_trajectory_buffer(
            add_batch_size=e, sample_batch_size=config.batch_size,
            sample_sequence_length=seq_len, period=1,
            min_length_time_axis=max(seq_len, -(-config.batch_size // e)),
            max_length_time_axis=max(-(-config.buffer_size // e), seq_len + 1))
    else:
        buffer = fbx.make_item_buffer(max_length=config.buffer_size,
                                      min_length=config.batch_size,
                                      sample_batch_size=config.batch_size, add_sequences=False,
                                      add_batches=True)
    opts = Optimizers.build(config)
    if config.learner == "maddpg":  # the same critics, replay and loop; its own steps
        from infomarl.policies.maddpg import Updater as MADDPGUpdater

        updater = MADDPGUpdater(config, spec, opts)
    else:
        updater = _Updater(config, spec, opts)
    start_iters = -(-config.learning_starts // e)
    wins = bool(vec.reports_wins)
    n, o = spec.num_agents, spec.obs_dim
    template = {"obs": jnp.zeros((n, o), jnp.float32),
                "action": (jnp.zeros((n,), jnp.int32) if spec.discrete
                           else jnp.zeros((n, spec.action_dim), jnp.float32)),
                "reward": jnp.zeros((), jnp.float32), "terminated": jnp.zeros((), jnp.float32),
                "next_obs": jnp.zeros((n, o), jnp.float32)}
    if spec.world_state:  # else the state is the concatenated observations: not stored twice
        template["state"] = jnp.zeros((spec.state_dim,), jnp.float32)
        template["next_state"] = jnp.zeros((spec.state_dim,), jnp.float32)
    if spec.action_masks:
        template["mask"] = jnp.ones((n, spec.action_dim), bool)
        template["next_mask"] = jnp.ones((n, spec.action_dim), bool)
    if seq:
        template["done"] = jnp.zeros((), jnp.float32)

    def sample(buffer_state, key, reward_stats=None):
        """A replayed batch, with the critic's states (rewards over the return's scale with
        ``normalize_reward``)."""
        batch = buffer.sample(buffer_state, key).experience
        if seq:
            batch = sequence_batch(batch, history=hist, n_step=c.n_step, gamma=c.gamma,
                                   world_state=spec.world_state)
        elif not spec.world_state:
            b = batch["obs"].shape[0]
            batch = {**batch, "state": batch["obs"].reshape(b, -1),
                     "next_state": batch["next_obs"].reshape(b, -1)}
        if reward_stats is not None:
            batch = {**batch, "reward": batch["reward"] / reward_stats.scale()}
        return batch

    def actor_input(obs, frames):
        """What the actors read: ``obs [E, N, O]`` or the frames ``[E, N, H * O]``."""
        return obs if frames is None else frames.reshape(frames.shape[:2] + (-1,))

    def behaviour(key, policy, obs, mask, explore):
        """Actions of every env: ``(stored [E, ...], env actions [E, ...])``."""

        def one(k, ob, m):
            key_z, key_a, key_u = jax.random.split(k, 3)
            z = draw_latent(key_z, c.latent, c.z_size)
            if spec.discrete:
                smp = sample_actions(key_a, policy, ob, z, m if spec.action_masks else None)
                rnd = jax.random.categorical(key_u, jnp.where(m, 0.0, MASK_LOGIT))
                index = jnp.where(explore, rnd, smp.index).astype(jnp.int32)
                return index, index
            if c.learner == "maddpg":
                from infomarl.policies.maddpg import explore as maddpg_explore

                act_enc = maddpg_explore(key_a, policy, ob, c.exploration_noise)
            else:
                act_enc = sample_actions(key_a, policy, ob, z).enc
            rnd = jax.random.uniform(key_u, (n, spec.action_dim), minval=-1.0, maxval=1.0)
            enc = jnp.where(explore, rnd, act_enc)
            return enc, policy.to_env(enc, None)

        return jax.vmap(one)(jax.random.split(key, obs.shape[0]), obs, mask)

    def learn(key, params, opt, buffer_state, allowed, iteration, reward_stats):
        def body(carry, xs):
            params, opt = carry
            k, u = xs
            key_sample, key_update = jax.random.split(k)
            batch = sample(buffer_state, key_sample, reward_stats)
            count = iteration * c.updates_per_step + u
            learned = (iteration - start_iters) * c.updates_per_step + u  # updates before it
            warm = c.mi_warmup_updates
            if warm:  # the anneal runs over the updates after the warm-up
                progress = (learned - warm) / (c.learning_updates - warm)
            else:
                progress = count / (c.num_chunks * c.steps_per_chunk * c.updates_per_step)
            params, opt, losses = updater.update(key_update, params, opt, batch,
                                                 count % c.actor_every == 0, progress,
                                                 learned < warm)
            return (params, opt), losses

        def run(args):
            (params, opt), losses = jax.lax.scan(
                body, args, (jax.random.split(key, c.updates_per_step),
                             jnp.arange(c.updates_per_step)))
            return params, opt, jax.tree.map(lambda x: jnp.mean(x).astype(jnp.float32), losses)

        def skip(args):
            params, _ = args
            zeros = {k: jnp.zeros((), jnp.float32) for k in (*LOSS_NAMES, "actor_updates")}
            if c.learner != "maddpg":
                zeros["alpha"] = jnp.exp(params.log_alpha).astype(jnp.float32)
            return (*args, zeros)

        ok = allowed & buffer.can_sample(buffer_state)
        return jax.lax.cond(ok, run, skip, (params, opt))

    def init(key):
        key_params, key_run, key_reset = jax.random.split(key, 3)
        params = init_params(key_params, config, spec)
        env_state, obs, state_vec, mask = vec.reset(key_reset)
        frames = None
        if hist > 1:
            frames = stack_frames(jnp.zeros((e, n, hist, o), jnp.float32), obs, True)
        stats = RewardStats.init(e) if c.normalize_reward else None
        return TrainState(params, opts.init(params), buffer.init(template), env_state, obs,
                          state_vec, mask, jnp.zeros(e, jnp.float32), key_run,
                          jnp.zeros((), jnp.int32), frames, stats)

    def iteration(state: TrainState, _):
        key, key_act, key_step, key_learn = jax.random.split(state.key, 4)
        explore = state.iteration < start_iters
        stored, env_actions = behaviour(key_act, state.params.policy,
                                        actor_input(state.obs, state.frames), state.mask,
                                        explore)
        st = vec.step(key_step, state.env_state, env_actions)
        if c.bootstrap == "truncation":
            terminated = jnp.zeros(e, jnp.float32)
        elif c.bootstrap == "auto":
            terminated = (st.done & ~st.truncated).astype(jnp.float32)
        else:
            terminated = st.done.astype(jnp.float32)
        item = {"obs": state.obs, "action": stored, "reward": st.reward * c.reward_scale,
                "terminated": terminated, "next_obs": st.next_obs}
        if spec.world_state:
            item["state"], item["next_state"] = state.state_vec, st.next_state_vec
        if spec.action_masks:
            item["mask"], item["next_mask"] = state.mask, st.next_mask
        if seq:
            item["done"] = st.done
        # The buffer's dtypes (float32 / int32), also under JAX_ENABLE_X64.
        item = jax.tree.map(lambda x, t: jnp.asarray(x).astype(t.dtype), item, template)
        if seq:  # one time step of every env
            buffer_state = buffer.add(state.buffer, jax.tree.map(lambda x: x[:, None], item))
        else:
            buffer_state = buffer.add(state.buffer, item)
        ep_ret = state.episode_return + st.reward
        returns_done = jnp.sum(jnp.where(st.done, ep_ret, 0.0))
        ep_ret = jnp.where(st.done, 0.0, ep_ret)
        stats = state.reward_stats
        if stats is not None:
            stats = stats.update(item["reward"], st.done, c.gamma)
        params, opt, losses = learn(key_learn, state.params, state.opt, buffer_state,
                                    ~explore, state.iteration, stats)
        learned = (~explore & buffer.can_sample(buffer_state)).astype(jnp.float32)
        frames = None if state.frames is None else stack_frames(state.frames, st.obs, st.done)
        new = TrainState(params, opt, buffer_state, st.env_state, st.obs, st.state_vec,
                         st.mask, ep_ret, key, state.iteration + 1, frames, stats)
        metrics = {"episodes": jnp.sum(st.done).astype(jnp.float32),
                   "return_sum": returns_done, "wins": jnp.sum(st.won).astype(jnp.float32),
                   "learned": learned, **losses}
        return new, metrics

    def chunk(state: TrainState):
        state, m = jax.lax.scan(iteration, state, None, length=c.steps_per_chunk)
        out = _summarize(m, state.iteration, c, wins)
        key, key_diag, key_sample = jax.random.split(state.key, 3)

        def diag(_):
            batch = sample(state.buffer, key_sample, state.reward_stats)
            return updater.diagnostics(key_diag, state.params, batch)

        def none(_):
            return {k: jnp.full((), jnp.nan) for k in MI_NAMES}

        out.update(jax.lax.cond(buffer.can_sample(state.buffer), diag, none, None))
        return state._replace(key=key), out

    def finalize(state: TrainState) -> TrainState:
        key, key_sample, key_cands = jax.random.split(state.key, 3)

        def pick(_):
            batch = sample(state.buffer, key_sample, state.reward_stats)
            return choose_latent(key_cands, state.params, batch, spec, c)

        policy = jax.lax.cond(buffer.can_sample(state.buffer), pick,
                              lambda _: state.params.policy, None)
        params = eqx.tree_at(lambda p: p.policy, state.params, policy)
        return state._replace(params=params, key=key)

    return Trainer(init, chunk, finalize, config.num_chunks, spec, config, bool(vec.host))


def make_train(config: VM3ACConfig, env):
    """The whole run as one function ``train(key) -> (TrainState, metrics)``.

    ``train`` is pure: ``jax.jit(train)`` compiles the run once and ``jax.vmap(train)(keys)``
    runs several seeds (JAX envs; a host PettingZoo env jits but does not vmap). Metrics are
    arrays ``[num_chunks]`` (see :class:`Trainer`); the returned state's policy carries the
    chosen execution latent ``z*``.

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

    def train(key):
        state = trainer.init(key)
        state, metrics = jax.lax.scan(lambda s, _: trainer.chunk(s), state, None,
                                      length=trainer.num_chunks)
        return trainer.finalize(state), metrics

    return train
