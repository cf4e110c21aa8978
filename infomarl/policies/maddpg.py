r"""MADDPG: multi-agent deep deterministic policy gradient (Lowe et al., NeurIPS 2017).

Centralized training, decentralized execution, with the critics, replay, env loop, n-step
returns, frame histories, checkpoints and evaluation of :mod:`infomarl.policies.vm3ac`: a
MADDPG run is a :class:`~infomarl.policies.vm3ac.VM3ACConfig` with ``learner="maddpg"``
(:func:`maddpg_config`), trained by the same :func:`~infomarl.policies.vm3ac.make_train`,
which then calls this module's :class:`Updater` for its gradient steps.

- **Actors.** Deterministic ``mu^j(o^j)``: ``tanh`` of the actor's mean for ``Box`` actions;
  for discrete actions the actor's logits, relaxed by the straight-through Gumbel-softmax
  (:func:`gumbel_softmax`: a one-hot sample forward, the gradient of
  ``softmax((logits + g) / tau)`` backward, as in EPyMARL's MADDPG). Masked actions (SMAX)
  have probability 0.
- **Critics.** The shared twin centralized critics ``Q_k(s, a)`` of VM3-AC with Polyak
  targets; the target is ``y = r + gamma (1 - d) min_k Q'_k(s', mu'(o'))`` with Polyak
  target actors ``mu'`` (the minimum over the twins, as TD3 / MATD3; the published MADDPG
  has one critic per agent, here one team critic since the reward is shared).
- **Actor update.** For every agent ``j``, ``min_k Q_k(s, a^{-j}, mu^j(o^j))`` with the
  other agents' actions from the replayed transition (the published algorithm), plus
  ``policy_reg`` times the mean squared logits / pre-``tanh`` means (the published code's
  regulariser).
- **Exploration.** Discrete: a sample from ``softmax(logits)`` (the Gumbel-max sample);
  continuous: ``tanh(mean) + exploration_noise * N(0, 1)``, clipped to ``[-1, 1]``.
- **Execution.** :func:`~infomarl.policies.vm3ac.act` / ``evaluate`` with no latent: the
  argmax option, or ``tanh`` of the mean.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from infomarl.policies.vm3ac import losses as L
from infomarl.policies.vm3ac.config import PRESETS, VM3ACConfig
from infomarl.policies.vm3ac.policy import MASK_LOGIT, Policy
from infomarl.types import Array, PRNGKey

__all__ = ["maddpg_config", "preset", "MADDPG_EXTRAS", "gumbel_softmax", "actions",
           "target_actions", "actor_loss", "explore", "Updater"]

# MADDPG's additions to the env families' presets (shared with MASAC).
MADDPG_EXTRAS: dict[str, dict] = {
    "matrix": dict(gumbel_temperature=1.0),
    "mpe": dict(exploration_noise=0.1),
    "smax": dict(gumbel_temperature=1.0),
}


def maddpg_config(**kwargs) -> VM3ACConfig:
    """A MADDPG run: a :class:`~infomarl.policies.vm3ac.VM3ACConfig` with ``learner =
    "maddpg"``, no latent, no MI and no temperature.

    Everything else (critics, replay, n-step returns, frame histories, ...) is shared with
    VM3-AC and MASAC.

    Raises:
        ValueError: an MI or latent option, or a bad field value.
    """
    for name in ("beta_mi", "latent_dim", "beta_mi_end", "mi_warmup_updates"):
        if kwargs.get(name) not in (None, 0):
            raise ValueError(f"MADDPG has `{name}` = 0, got {kwargs[name]!r}")
    if kwargs.get("latent", "gaussian") != "gaussian":
        raise ValueError(f"MADDPG has no latent, got `latent` = {kwargs['latent']!r}")
    if kwargs.get("learn_alpha"):
        raise ValueError("MADDPG has no entropy temperature to learn (`learn_alpha`)")
    return VM3ACConfig(**{**kwargs, "beta_mi": 0.0, "beta_mi_end": None, "latent_dim": 0,
                          "latent": "gaussian", "learn_alpha": False, "learner": "maddpg"})


def preset(family: str, **overrides) -> VM3ACConfig:
    """MADDPG's training setup of an env family: the family's preset (the one MASAC uses)
    with :data:`MADDPG_EXTRAS`, then ``overrides``.

    Raises:
        ValueError: unknown family or a bad field value.
    """
    if family not in PRESETS:
        raise ValueError(f"unknown preset family {family!r}; choose from {tuple(PRESETS)}")
    base = {k: v for k, v in PRESETS[family].items() if k != "learn_alpha"}
    return maddpg_config(**{**base, **MADDPG_EXTRAS[family], **overrides})


def gumbel_softmax(key: PRNGKey, logits: Array, temperature: float) -> Array:
    """Straight-through Gumbel-softmax over the last axis: the one-hot of
    ``argmax(logits + g)`` (a sample of ``softmax(logits)``) in the forward pass, the gradient
    of ``softmax((logits + g) / temperature)`` in the backward pass.

    Args:
        key: PRNG key of the Gumbel noise ``g``.
        logits: ``[..., n]`` (masked entries at ``MASK_LOGIT`` are never drawn).
        temperature: the relaxation's temperature (> 0).
    """
    g = jax.random.gumbel(key, logits.shape, logits.dtype)
    soft = jax.nn.softmax((logits + g) / temperature, axis=-1)
    hard = jax.nn.one_hot(jnp.argmax(logits + g, axis=-1), logits.shape[-1], dtype=soft.dtype)
    return soft + jax.lax.stop_gradient(hard - soft)


def actions(key: PRNGKey, policy: Policy, obs: Array, mask: Array | None,
            temperature: float) -> tuple[Array, Array]:
    """The actors' actions at ``obs [N, O]``: ``(enc [N, A], raw [N, A])`` with ``enc``
    what the critic reads (straight-through Gumbel-softmax one-hots, or ``tanh(mean)``) and
    ``raw`` the logits / pre-``tanh`` means that the regulariser penalises."""
    z = jnp.zeros(0, jnp.float32)
    out = policy.dist(obs, z, mask)
    if policy.discrete:
        return gumbel_softmax(key, out, temperature), jnp.where(out > MASK_LOGIT / 2, out, 0.0)
    mean, _ = out
    return jnp.tanh(mean), mean


def target_actions(key: PRNGKey, target_policy: Policy, next_obs: Array,
                   next_mask: Array | None, temperature: float) -> Array:
    """``mu'(o')``, the target actors' joint action of a batch: ``[B, N, A]`` (a one-hot
    Gumbel-max sample of the target logits, or ``tanh`` of the target mean)."""
    keys = jax.random.split(key, next_obs.shape[0])
    if next_mask is None:
        return jax.vmap(lambda k, o: actions(k, target_policy, o, None, temperature)[0])(
            keys, next_obs)
    return jax.vmap(lambda k, o, m: actions(k, target_policy, o, m, temperature)[0])(
        keys, next_obs, next_mask)


def actor_loss(policy: Policy, critics, key: PRNGKey, obs: Array, state: Array,
               action_enc: Array, mask: Array | None, *, temperature: float,
               policy_reg: float) -> Array:
    """MADDPG's actor loss on a batch:
    ``-mean_{b, j} min_k Q_k(s_b, a_b^{-j}, mu^j(o_b^j)) + policy_reg mean(raw^2)``.

    Args:
        obs: ``[B, N, O]``; state: ``[B, state_dim]``;
        action_enc: ``[B, N, A]`` the replayed joint actions (one-hot or ``[-1, 1]``): the
            other agents' actions of each term;
        mask: ``[B, N, n]`` or ``None``.
    """
    n = obs.shape[1]
    eye = jnp.eye(n, dtype=jnp.float32)[:, :, None]  # [j, k, 1]: row j replaced

    def one(k, o, s, enc, m):
        mine, raw = actions(k, policy, o, m, temperature)
        joints = eye * mine[None] + (1.0 - eye) * enc[None]  # [N (j), N, A]
        q = jax.vmap(lambda joint: jnp.min(L.q_values(critics, s, joint)))(joints)
        return -jnp.mean(q) + policy_reg * jnp.mean(raw ** 2)

    keys = jax.random.split(key, obs.shape[0])
    if mask is None:
        return jnp.mean(jax.vmap(lambda k, o, s, e: one(k, o, s, e, None))(
            keys, obs, state, action_enc))
    return jnp.mean(jax.vmap(one)(keys, obs, state, action_enc, mask))


def explore(key: PRNGKey, policy: Policy, obs: Array, noise: float) -> Array:
    """A continuous exploration action in ``[-1, 1]``: ``tanh(mean) + noise * N(0, 1)``,
    clipped (``obs [N, O]`` -> ``[N, d]``)."""
    mean, _ = policy.dist(obs, jnp.zeros(0, jnp.float32))
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.clip(jnp.tanh(mean) + noise * eps, -1.0, 1.0)


class Updater:
    """MADDPG's gradient update for :func:`~infomarl.policies.vm3ac.make_trainer`: the same
    interface as the soft learner's (``update``, ``diagnostics``)."""

    def __init__(self, config: VM3ACConfig, spec, opts):
        self.config, self.spec, self.opts = config, spec, opts

    def _masks(self, batch: dict, prefix: str):
        return batch.get(prefix + "mask") if self.spec.action_masks else None

    def critic_step(self, key, params, opt_state, batch: dict):
        """One critic update: ``(critics, opt_state, loss)``."""
        c, spec = self.config, self.spec
        nxt = target_actions(key, params.target_policy, batch["next_obs"],
                             self._masks(batch, "next_"), c.gumbel_temperature)
        q_next = jax.vmap(lambda s, e: L.q_values(params.target_critics, s, e))(
            batch["next_state"], nxt)
        zeros = jnp.zeros(nxt.shape[:2], jnp.float32)
        y = L.soft_target(q_next, zeros, jnp.zeros(nxt.shape[0]), batch["reward"],
                          batch["terminated"], gamma=c.gamma, alpha=0.0, beta=0.0,
                          discount=batch.get("discount"))
        enc = (jax.nn.one_hot(batch["action"], spec.action_dim, dtype=jnp.float32)
               if spec.discrete else batch["action"])
        loss, grads = jax.value_and_grad(L.critic_loss)(params.critics, batch["state"], enc,
                                                        jax.lax.stop_gradient(y))
        updates, opt_state = self.opts.critic.update(grads, opt_state, params.critics)
        return optax.apply_updates(params.critics, updates), opt_state, loss

    def actor_step(self, key, params, opt_state, batch: dict):
        """One actor update: ``(policy, opt_state, loss)``."""
        c, spec = self.config, self.spec
        enc = (jax.nn.one_hot(batch["action"], spec.action_dim, dtype=jnp.float32)
               if spec.discrete else batch["action"])
        loss, grads = jax.value_and_grad(actor_loss)(
            params.policy, params.critics, key, batch["obs"], batch["state"], enc,
            self._masks(batch, ""), temperature=c.gumbel_temperature,
            policy_reg=c.policy_reg)
        updates, opt_state = self.opts.actor.update(grads, opt_state, params.policy)
        return optax.apply_updates(params.policy, updates), opt_state, loss

    def _entropy(self, policy: Policy, batch: dict) -> Array:
        """Mean entropy of the actors' softmax (discrete; 0 for continuous actions)."""
        if not self.spec.discrete:
            return jnp.zeros(())
        z = jnp.zeros(0, jnp.float32)
        mask = self._masks(batch, "")
        if mask is None:
            logits = jax.vmap(lambda o: policy.dist(o, z))(batch["obs"])
        else:
            logits = jax.vmap(lambda o, m: policy.dist(o, z, m))(batch["obs"], mask)
        return jnp.mean(L.entropy(logits))

    def update(self, key, params, opt, batch: dict, do_actor, progress, warmup=False):
        """One gradient update: ``(params, opt, losses)`` (``progress`` and ``warmup`` are
        unused: MADDPG has no schedule)."""
        del progress, warmup
        c = self.config
        key_critic, key_actor = jax.random.split(key)
        critics, c_opt, c_loss = self.critic_step(key_critic, params, opt.critic, batch)
        params = eqx.tree_at(lambda p: p.critics, params, critics)

        def actor_part(args):
            params, opt = args
            policy, a_opt, a_loss = self.actor_step(key_actor, params, opt.actor, batch)
            target = optax.incremental_update(policy, params.target_policy, c.tau)
            params = eqx.tree_at(lambda p: (p.policy, p.target_policy), params,
                                 (policy, target))
            return params, opt._replace(actor=a_opt), a_loss, self._entropy(policy, batch)

        def skip(args):
            params, opt = args
            return params, opt, jnp.zeros(()), jnp.zeros(())

        if c.actor_every == 1:
            params, opt, a_loss, ent = actor_part((params, opt))
        else:
            params, opt, a_loss, ent = jax.lax.cond(do_actor, actor_part, skip, (params, opt))
        target = optax.incremental_update(params.critics, params.target_critics, c.tau)
        params = eqx.tree_at(lambda p: p.target_critics, params, target)
        losses = {"critic_loss": c_loss, "actor_loss": a_loss, "q_loss": jnp.zeros(()),
                  "alpha": jnp.zeros(()), "entropy": ent,
                  "actor_updates": jnp.asarray(do_actor, jnp.float32)}
        return params, opt._replace(critic=c_opt), losses

    def diagnostics(self, key, params, batch: dict) -> dict:
        """MADDPG has no latent and no MI bound: NaN for every MI diagnostic."""
        del key, params, batch
        nan = jnp.full((), jnp.nan)
        return {"mi_bound": nan, "mi_actions": nan, "mi_latent": nan}
