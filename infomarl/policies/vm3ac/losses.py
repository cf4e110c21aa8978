r"""The losses of VM3-AC / MASAC and the MI bounds, as pure functions of one batch.

Symbols: ``N`` agents, ``a^j`` agent ``j``'s action, ``s`` the global state, ``z`` the shared
latent, ``q^j(a^j | a^{-j}, s)`` the one-vs-rest variational distribution of agent ``j``.

**The MI bounds.** For every agent ``j`` and any ``q^j``,
``I(a^j; a^{-j} | s) = H(a^j | s) - H(a^j | a^{-j}, s) >= H(a^j | s) + E log q^j(a^j | a^{-j}, s)``,
with equality when ``q^j`` is the exact conditional. The bound of a transition is the sum over
agents of ``H_j + log q^j(a^j | a^{-j}, s)`` where ``H_j`` is

- ``"marginal"`` (default): the entropy of the marginal policy ``E_z pi^j(. | o^j, z)``,
  estimated with a mixture over latents that includes the sample's own ``z``
  (:func:`~infomarl.policies.vm3ac.policy.mixture_latents`): exact for discrete actions, the
  log-mean-exp of the pre-tanh Gaussians at the sampled ``u^j`` for continuous ones. A valid
  lower bound on the actions' MI.
- ``"paper"``: the conditional entropy ``H(pi^j(. | o^j, z))`` of the published objective.
  Because the actions are independent given ``z`` this equals
  ``I(a^j; a^{-j} | s) - I(a^j; z | s) - KL`` and is never positive: ascending it alone
  pushes the policies to ignore ``z``. Kept for the reproduction.

Discrete entropies are exact; continuous ones are single-sample estimates in the pre-tanh
space (``tanh`` is a bijection, so the MI is the same in either space).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from infomarl.policies.networks import Critic, VariationalQ
from infomarl.policies.vm3ac.policy import (
    Policy,
    Sample,
    gaussian_logpdf,
    sample_from_logits,
    sample_from_noise,
)
from infomarl.types import Array

__all__ = ["rest_inputs", "log_q", "policy_entropies", "mi_bound_terms", "soft_target",
           "critic_loss", "actor_loss_discrete", "actor_objective_discrete", "DiscreteActorAux",
           "cross_log_q_advantages", "actor_loss_continuous",
           "actor_objective_continuous", "variational_loss",
           "temperature_loss", "q_values", "mixture_probs", "discrete_action_mi",
           "discrete_latent_mi", "entropy"]


def _xlogx(p: Array) -> Array:
    """``p log p`` with 0 at ``p = 0`` and finite gradients there."""
    return p * jnp.log(jnp.clip(p, 1e-30))


def entropy(logits: Array) -> Array:
    """Categorical entropy over the last axis (nats); exact zeros of masked actions."""
    logp = jax.nn.log_softmax(logits)
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def rest_inputs(enc: Array) -> Array:
    """``[N, A]`` joint encoding -> ``[N, N * A]``: row ``j`` with agent ``j``'s slot zeroed."""
    n = enc.shape[0]
    keep = 1.0 - jnp.eye(n, dtype=enc.dtype)[:, :, None]
    return (keep * enc[None]).reshape(n, -1)


def _q_out(qnets: VariationalQ, state: Array, enc: Array):
    return jax.vmap(lambda q, r: q(state, r))(qnets, rest_inputs(enc))


def log_q(qnets: VariationalQ, state: Array, sample: Sample, discrete: bool) -> Array:
    """``log q^j(a^j | a^{-j}, s)`` of every agent: ``[N]``.

    Args:
        qnets: the variational networks, stacked over agents.
        state: ``[state_dim]``.
        sample: the joint action (one-hot options or pre-tanh draws ``u`` are predicted).
        discrete: categorical ``q`` over options, or Gaussian over pre-tanh actions.
    """
    out = _q_out(qnets, state, sample.enc)
    if discrete:
        return jnp.sum(sample.enc * jax.nn.log_softmax(out), axis=-1)
    mean, log_std = out
    return gaussian_logpdf(sample.pre, mean, log_std)


def mixture_probs(policy: Policy, obs: Array, zs: Array, mask: Array | None, *,
                  features: Array | None = None) -> Array:
    """``pi^j(. | o^j, z_m)`` at every mixture latent: ``[M, N, n]``.

    Args:
        obs: ``[N, obs_dim]``; zs: ``[M, z_size]``; mask: ``[N, n]`` or ``None``;
        features: ``policy.features(obs) [N, F]`` if already computed. Either way the
            latent-free part of the actors runs once for all ``M`` latents.
    """
    feats = policy.features(obs) if features is None else features
    return jax.nn.softmax(policy.dists_from_features(feats, zs, mask))


def _marginal_probs(policy: Policy, feats: Array, own_probs: Array | None, zs: Array,
                    log_w: Array, mask: Array | None) -> Array:
    """``sum_m w_m pi^j(. | o^j, z_m)``: ``[N, n]``; with ``own_probs`` (the policies at the
    sample's own latent, ``[N, n]``) as the mixture's first component (``log_w`` then has one
    entry more than ``zs``)."""
    w = jnp.exp(log_w)
    probs = mixture_probs(policy, None, zs, mask, features=feats)  # [M, N, n]
    if own_probs is None:
        return jnp.einsum("m,mnk->nk", w, probs)
    return w[0] * own_probs + jnp.einsum("m,mnk->nk", w[1:], probs)


def _in_axes(zs: Array, log_w: Array) -> tuple[int | None, int | None]:
    """vmap axes of a batch's mixture: per transition (``[B, M, Z]``, ``[B, M]``) or shared."""
    return (0 if zs.ndim == 3 else None), (0 if log_w.ndim == 2 else None)


def policy_entropies(policy: Policy, obs: Array, z: Array, zs: Array, log_w: Array,
                     sample: Sample, bound: str, mask: Array | None = None, *,
                     features: Array | None = None, own: bool = False) -> Array:
    """``H_j`` of the bound, per agent ``[N]`` (see the module docstring).

    Args:
        obs: ``[N, obs_dim]``; z: the sample's own latent ``[z_size]``;
        zs, log_w: mixture latents ``[M, z_size]`` and log weights ``[M]``;
        sample: the joint action drawn under ``z`` (continuous estimates use its ``u``);
        bound: ``"paper"`` or ``"marginal"``;
        features: ``policy.features(obs) [N, F]`` if already computed (shared with the
            sample's own draw), else ``None``;
        own: the mixture's first component is ``z`` itself and ``zs`` holds the others
            (``log_w`` is then ``[M + 1]``): ``zs`` can be shared by a batch whose
            transitions have latents of their own, which keeps the mixture's heads one
            matrix product once batched (the own component's density is the sample's
            ``logp_mi``, already computed).
    """
    if not policy.discrete and bound == "paper":
        return -sample.logp_mi
    feats = policy.features(obs) if features is None else features
    if policy.discrete:
        if bound == "paper":
            return entropy(policy.dist_from_features(feats, z, mask))
        own_probs = (jax.nn.softmax(policy.dist_from_features(feats, z, mask)) if own
                     else None)
        return -jnp.sum(_xlogx(_marginal_probs(policy, feats, own_probs, zs, log_w, mask)),
                        axis=-1)
    mean, log_std = policy.dists_from_features(feats, zs)  # [M, N, d]
    lp = gaussian_logpdf(sample.pre[None], mean, log_std)  # [M, N]
    if own:
        lp = jnp.concatenate([sample.logp_mi[None], lp])
    return -jax.scipy.special.logsumexp(lp + log_w[:, None], axis=0)


def mi_bound_terms(entropies: Array, log_qs: Array) -> Array:
    """Per-agent bound terms ``H_j + log q^j(a^j | a^{-j}, s)``: ``[..., N]`` (nats)."""
    return entropies + log_qs


def q_values(critics: Critic, state: Array, enc: Array) -> Array:
    """``[2]`` twin values of one ``(s, a)``; ``enc`` is ``[N, A]``."""
    return jax.vmap(lambda c: c(state, enc))(critics)


def soft_target(q_next: Array, logp_next: Array, bound_next: Array, reward: Array,
                terminated: Array, *, gamma: float, alpha, beta: float,
                discount: Array | None = None) -> Array:
    """The critic target ``y = r + gamma (1 - d) [min_k Q'_k - alpha sum_j log pi^j +
    beta B]`` with ``B`` the MI bound of the next transition summed over agents (``discount``
    given: ``y = r + discount [...]``, the n-step form where ``r`` is the discounted sum of
    the rewards and ``discount = gamma^k (1 - d)`` at the bootstrap state ``k`` steps on).

    Args:
        q_next: ``[B, 2]`` target critics at ``(s', a')``.
        logp_next: ``[B, N]`` ``log pi^j(a'^j | o'^j, z')``.
        bound_next: ``[B]`` the bound at ``(s', a', z')`` (0 without MI).
        reward: ``[B]`` team rewards.
        terminated: ``[B]`` 1.0 where the episode terminated (no bootstrap).
        gamma, alpha, beta: discount, temperature, MI weight.
        discount: ``[B]`` or ``None`` (then ``gamma (1 - terminated)``).

    Returns:
        ``[B]`` targets.
    """
    soft_v = jnp.min(q_next, axis=-1) - alpha * jnp.sum(logp_next, axis=-1) + beta * bound_next
    if discount is not None:
        return reward + discount * soft_v
    return reward + gamma * (1.0 - terminated) * soft_v


def critic_loss(critics: Critic, state: Array, enc: Array, target: Array) -> Array:
    """``1/2 mean_{b,k} (Q_k(s_b, a_b) - y_b)^2`` (``target`` treated as a constant).

    Args:
        critics: twin critics.
        state: ``[B, state_dim]``.
        enc: ``[B, N, A]`` encoded joint actions (one-hot, or ``[-1, 1]``).
        target: ``[B]`` targets ``y``.
    """
    q = jax.vmap(lambda s, a: q_values(critics, s, a))(state, enc)
    return 0.5 * jnp.mean((q - jax.lax.stop_gradient(target)[:, None]) ** 2)


def _log_q_at_own_options(qnets: VariationalQ, state: Array, onehot: Array,
                          index: Array) -> Array:
    """``sum_k log q^k(a^k | a^{-k}, s)`` at every joint action with agent ``j`` playing
    option ``c`` and the others their options in ``onehot [N, n]`` (``index [N]``):
    ``[N (j), n (c)]``. For ``k = j`` the input of ``q^k`` does not change (its own slot is
    zeroed) and the term is ``log q^j(c | a^{-j}, s)``; for ``k != j`` agent ``j``'s option
    is in the input (:meth:`VariationalQ.at_slot_options`, one first-layer pass per ``k``)."""
    n, k = onehot.shape
    rest = rest_inputs(onehot).reshape(n, n, k)  # [k, N, n]: agent k's input, own slot zeroed

    def per_agent(q, r, i, me):
        varied = jax.nn.log_softmax(q.at_slot_options(state, r))[..., i]  # [N (j), n (c)]
        own = jax.nn.log_softmax(q(state, r))  # [n]: agent k playing c
        return jnp.where((jnp.arange(n) == me)[:, None], own[None, :], varied)

    return jnp.sum(jax.vmap(per_agent)(qnets, rest, index, jnp.arange(n)), axis=0)


def _own_log_q(qnets: VariationalQ, state: Array, onehot: Array) -> Array:
    """``log q^j(c | a^{-j}, s)`` at every agent's every option: ``[N (j), n (c)]`` (agent
    ``j``'s own slot is zeroed in its input, so one pass of each ``q^j`` gives every ``c``)."""
    return jax.nn.log_softmax(_q_out(qnets, state, onehot))


def cross_log_q_advantages(qnets: VariationalQ, state: Array, index: Array,
                           num_options: int, *, own_log_q: Array | None = None) -> Array:
    """The score-function weights of ``mi_cross_grad="score"``: ``[B, N]``.

    ``f_j = sum_{k != j} log q^k(a^k | a^{-k}, s)`` at each transition's sampled joint action
    (the terms of the other agents' ``q`` that depend on agent ``j``'s action), less the
    leave-one-out mean of ``f_j`` over the batch's other transitions (a baseline that does
    not depend on the transition's own actions, so the estimate stays unbiased; 0 for a
    batch of one).

    Args:
        state: ``[B, state_dim]``; index: ``[B, N]`` sampled options; num_options: ``n``;
        own_log_q: ``log q^j(c | a^{-j}, s)`` ``[B, N, n]`` at these joint actions if
            already computed, else ``None``.
    """
    if own_log_q is None:
        onehot = jax.nn.one_hot(index, num_options, dtype=jnp.float32)
        own_log_q = jax.vmap(lambda s, e: _own_log_q(qnets, s, e))(state, onehot)
    lq = jnp.take_along_axis(own_log_q, index[..., None], axis=-1)[..., 0]  # [B, N]
    f = jnp.sum(lq, axis=-1, keepdims=True) - lq
    b = f.shape[0]
    baseline = (jnp.sum(f, axis=0, keepdims=True) - f) / max(b - 1, 1) if b > 1 else 0.0
    return jax.lax.stop_gradient(f - baseline)


class DiscreteActorAux(NamedTuple):
    """What :func:`actor_objective_discrete` computes besides its loss (constants).

    Attributes:
        actor_loss: the actor's loss (:func:`actor_loss_discrete` at the drawn options).
        q_loss: the variational loss at the drawn joint actions (:func:`variational_loss`;
            0 unless ``fit_q``).
        sample: the joint actions drawn from the current policies, leading axis ``B``.
        entropy: ``[B, N]`` each agent's exact policy entropy at its transition's ``z``.
    """

    actor_loss: Array
    q_loss: Array
    sample: Sample
    entropy: Array


def _discrete_actor_value(policy: Policy, critics: Critic, qnets: VariationalQ, feats: Array,
                          logits: Array, state: Array, zs: Array, log_w: Array, index: Array,
                          mask: Array, own_lq: Array, adv: Array, *, alpha, beta: float,
                          bound: str, use_mi: bool, reward_weight, own: bool,
                          score: bool) -> Array:
    """The batch mean of :func:`actor_loss_discrete` from the actors' features ``[B, N, F]``
    and logits ``[B, N, n]`` at each transition's ``z`` (the one pass both are taken from),
    with ``own_lq`` and ``adv`` the score-function inputs (``[B, N, n]``, ``[B, N]``; unused
    unless ``score``)."""
    def one(f, logits, s, zm, lw, idx, m, adv, own_lq):
        k = logits.shape[-1]
        logp = jax.nn.log_softmax(logits)  # [N, K]
        base = jax.nn.one_hot(idx, k, dtype=jnp.float32)  # [N, K]
        # min_k Q_k at the joint actions with agent j playing c: [N (j), K (c)].
        q = jnp.min(jax.vmap(lambda c: c.at_own_options(s, base))(critics), axis=0)
        value = reward_weight * q - alpha * logp
        extra = 0.0
        if use_mi:
            if score:
                value = value + beta * own_lq
                extra = -beta * jnp.sum(adv * jnp.sum(base * logp, axis=-1))
            else:
                value = value + beta * _log_q_at_own_options(qnets, s, base, idx)
            if bound == "paper":
                value = value - beta * logp
            else:
                p = _marginal_probs(policy, f, jnp.exp(logp) if own else None, zm, lw, m)
                extra = extra - beta * jnp.sum(-_xlogx(p))
        return -jnp.sum(jnp.exp(logp) * value) + extra

    zs_axis, lw_axis = _in_axes(zs, log_w)
    return jnp.mean(jax.vmap(one, in_axes=(0, 0, 0, zs_axis, lw_axis, 0, 0, 0, 0))(
        feats, logits, state, zs, log_w, index, mask, adv, own_lq))


def _check_cross(cross: str) -> None:
    if cross not in ("exact", "score"):
        raise ValueError(f"unknown `cross` {cross!r}; choose from ('exact', 'score')")


def _features_and_logits(policy: Policy, obs: Array, z: Array, mask: Array):
    """``policy.features`` ``[B, N, F]`` and the logits at each transition's ``z``."""
    feats = jax.vmap(policy.features)(obs)
    logits = jax.vmap(policy.dist_from_features)(feats, z, mask)
    return feats, logits


def actor_loss_discrete(policy: Policy, critics: Critic, qnets: VariationalQ, obs: Array,
                        state: Array, z: Array, zs: Array, log_w: Array, index: Array,
                        mask: Array | None, *, alpha, beta: float, bound: str,
                        use_mi: bool, reward_weight=1.0, own: bool = False,
                        cross: str = "exact") -> Array:
    """Discrete actor loss with the exact expectation over each agent's own action.

    For agent ``j`` with the others' sampled options ``a^{-j}`` held fixed, and ``c`` its own
    option::

        J_j(c) = min_k Q_k(s, c, a^{-j}) - alpha log pi^j(c)
                 + beta [ log q^j(c | a^{-j}) + sum_{k != j} log q^k(a^k | a^{-k}|_{a^j = c}) ]
                 (- beta log pi^j(c) for the "paper" bound)
        loss = mean_b [ - sum_j sum_c pi^j(c) J_j(c) - beta sum_j H(pi^j_marginal) ]

    (the last term for the ``"marginal"`` bound, differentiated through every mixture
    latent; the ``beta`` terms only where ``use_mi``). ``reward_weight`` multiplies the
    critic's ``min_k Q_k``: 0 during the reward-free MI warm-up, else 1. With ``cross =
    "score"`` the other agents' terms ``sum_{k != j} log q^k`` leave ``J_j(c)`` and enter as
    the score-function term ``- beta sum_j A_j log pi^j(a^j)`` at the sampled options, with
    ``A_j`` from :func:`cross_log_q_advantages`: the same gradient in expectation over the
    sampled actions, without evaluating every ``q^k`` at every ``(j, c)`` (the loss's value
    differs). The learner calls :func:`actor_objective_discrete` (the same loss, with the
    options drawn from the logits it differentiates).

    Args:
        obs: ``[B, N, obs_dim]``; state: ``[B, state_dim]``; z: ``[B, z_size]``;
        zs, log_w: mixture latents ``[B, M, z_size]`` and log weights ``[B, M]``, or
            ``[M, z_size]`` and ``[M]`` shared by the batch;
        index: ``[B, N]`` sampled options of the current policies (constants);
        mask: ``[B, N, n]`` available actions or ``None``;
        own: each transition's ``z`` is the mixture's first component and ``zs`` holds the
            others (see :func:`policy_entropies`);
        cross: ``"exact"`` or ``"score"`` (see above).

    Raises:
        ValueError: an unknown ``cross``.
    """
    _check_cross(cross)
    score = use_mi and cross == "score"
    if mask is None:
        mask = jnp.ones(index.shape + (policy.actors.action_dim,), bool)
    if score:  # q^j at the sampled joint actions, once: the own term and the weights
        onehot = jax.nn.one_hot(index, mask.shape[-1], dtype=jnp.float32)
        own_lq = jax.vmap(lambda s, e: _own_log_q(qnets, s, e))(state, onehot)  # [B, N, n]
        adv = cross_log_q_advantages(qnets, state, index, mask.shape[-1], own_log_q=own_lq)
    else:
        own_lq = adv = jnp.zeros(index.shape, jnp.float32)
    feats, logits = _features_and_logits(policy, obs, z, mask)
    return _discrete_actor_value(policy, critics, qnets, feats, logits, state, zs, log_w,
                                 index, mask, own_lq, adv, alpha=alpha, beta=beta, bound=bound,
                                 use_mi=use_mi, reward_weight=reward_weight, own=own,
                                 score=score)


def actor_objective_discrete(policy: Policy, critics: Critic, qnets: VariationalQ, obs: Array,
                             state: Array, z: Array, zs: Array, log_w: Array, noise: Array,
                             mask: Array | None, *, alpha, beta: float, bound: str,
                             use_mi: bool, reward_weight=1.0, own: bool = False,
                             cross: str = "exact",
                             fit_q: bool = False) -> tuple[Array, DiscreteActorAux]:
    """:func:`actor_loss_discrete` at joint options drawn in the same pass, and optionally
    the variational loss on them: ``(loss, aux)`` for ``jax.value_and_grad(...,
    has_aux=True)``.

    The actors' features and logits at each transition's ``z`` are computed once: the joint
    options are drawn from them (:func:`~infomarl.policies.vm3ac.policy.sample_from_logits`
    with ``noise``, as :func:`~infomarl.policies.vm3ac.policy.sample_from_noise` draws
    them; the draw is a constant), the loss differentiates them, and ``aux.entropy`` is read
    off them. With ``fit_q`` the loss is the actor's plus :func:`variational_loss` at the
    drawn joint actions, and ``q^j``'s log-probabilities there are computed once for both:
    the actor's terms see them as constants (no gradient reaches ``qnets`` from the actor's
    part; ``fit_q`` needs ``use_mi``) and the variational loss differentiates them, so the
    gradient of the sum with respect to ``(policy, qnets)`` is the pair of the two losses'
    gradients (nothing else depends on the options, which are integers).

    Args:
        noise: ``[B, N]`` uniform ``(0, 1)`` draws; fit_q: add the variational loss;
        the others as in :func:`actor_loss_discrete`.

    Returns:
        ``(actor loss + q loss, DiscreteActorAux)``.

    Raises:
        ValueError: an unknown ``cross``, or ``fit_q`` without ``use_mi``.
    """
    _check_cross(cross)
    if fit_q and not use_mi:
        raise ValueError("`fit_q` fits the variational q of the MI bound: it needs `use_mi`")
    score = use_mi and cross == "score"
    if mask is None:
        mask = jnp.ones(noise.shape + (policy.actors.action_dim,), bool)
    feats, logits = _features_and_logits(policy, obs, z, mask)
    smp = jax.lax.stop_gradient(sample_from_logits(jax.lax.stop_gradient(logits), noise))
    index, n = smp.index, mask.shape[-1]
    q_loss = jnp.zeros(())
    own_lq = adv = jnp.zeros(index.shape, jnp.float32)
    if score or fit_q:
        lq_all = jax.vmap(lambda s, e: _own_log_q(qnets, s, e))(state, smp.enc)  # [B, N, n]
        if fit_q:
            q_loss = -jnp.mean(jnp.sum(smp.enc * lq_all, axis=-1))
        if score:
            own_lq = jax.lax.stop_gradient(lq_all)
            adv = cross_log_q_advantages(qnets, state, index, n, own_log_q=own_lq)
    actor = _discrete_actor_value(policy, critics, jax.lax.stop_gradient(qnets), feats, logits,
                                  state, zs, log_w, index, mask, own_lq, adv, alpha=alpha,
                                  beta=beta, bound=bound, use_mi=use_mi,
                                  reward_weight=reward_weight, own=own, score=score)
    ent = jax.lax.stop_gradient(entropy(logits))
    return actor + q_loss, DiscreteActorAux(actor, q_loss, smp, ent)


def actor_loss_continuous(policy: Policy, critics: Critic, qnets: VariationalQ, obs: Array,
                          state: Array, z: Array, zs: Array, log_w: Array, noise: Array, *,
                          alpha, beta: float, bound: str, use_mi: bool,
                          reward_weight=1.0, own: bool = False) -> Array:
    """Reparameterized actor loss ``-mean_b [w min_k Q_k(s, a) - alpha sum_j log pi^j +
    beta sum_j (H_j + log q^j(u^j | a^{-j}, s))]``, all agents' actions drawn jointly under
    one ``z`` per transition; ``w = reward_weight`` (0 during the reward-free MI warm-up).

    Args:
        obs: ``[B, N, obs_dim]``; state: ``[B, state_dim]``; z: ``[B, z_size]``;
        zs, log_w: mixture latents ``[B, M, z_size]`` and log weights ``[B, M]``, or
            ``[M, z_size]`` and ``[M]`` shared by the batch;
        noise: ``[B, N, d]`` standard normal draws;
        own: each transition's ``z`` is the mixture's first component and ``zs`` holds the
            others (see :func:`policy_entropies`).
    """
    return actor_objective_continuous(policy, critics, qnets, obs, state, z, zs, log_w, noise,
                                      alpha=alpha, beta=beta, bound=bound, use_mi=use_mi,
                                      reward_weight=reward_weight, own=own)[0]


def actor_objective_continuous(policy: Policy, critics: Critic, qnets: VariationalQ,
                               obs: Array, state: Array, z: Array, zs: Array, log_w: Array,
                               noise: Array, *, alpha, beta: float, bound: str, use_mi: bool,
                               reward_weight=1.0, own: bool = False) -> tuple[Array, Sample]:
    """:func:`actor_loss_continuous` and the joint actions it drew: ``(loss, sample)`` with
    ``sample`` a :class:`~infomarl.policies.vm3ac.policy.Sample` of leading axis ``B`` (for
    ``jax.value_and_grad(..., has_aux=True)``: the learner reads the entropy estimate
    ``-sample.logp`` and fits the variational ``q`` to ``sample`` without drawing again)."""
    def one(o, s, zz, zm, lw, eps):
        feats = policy.features(o)  # once, for the sample's latent and every mixture latent
        smp = sample_from_noise(policy, o, zz, eps, features=feats)
        value = (reward_weight * jnp.min(q_values(critics, s, smp.enc))
                 - alpha * jnp.sum(smp.logp))
        if use_mi:
            h = policy_entropies(policy, o, zz, zm, lw, smp, bound, features=feats, own=own)
            value = value + beta * jnp.sum(mi_bound_terms(h, log_q(qnets, s, smp, False)))
        return -value, smp

    zs_axis, lw_axis = _in_axes(zs, log_w)
    values, samples = jax.vmap(one, in_axes=(0, 0, 0, zs_axis, lw_axis, 0))(
        obs, state, z, zs, log_w, noise)
    return jnp.mean(values), samples


def variational_loss(qnets: VariationalQ, state: Array, sample: Sample, discrete: bool) -> Array:
    """``-mean_{b, j} log q^j(a^j_b | a^{-j}_b, s_b)`` on given joint samples (constants).

    Args:
        state: ``[B, state_dim]``.
        sample: a batch of joint samples (:class:`Sample` with leading axis ``B``).
    """
    sample = jax.lax.stop_gradient(sample)
    lq = jax.vmap(lambda s, smp: log_q(qnets, s, smp, discrete))(state, sample)
    return -jnp.mean(lq)


def temperature_loss(log_alpha: Array, entropy_: Array, target_entropy) -> Array:
    """SAC temperature loss ``log_alpha * (H - H_target)``: descending it raises ``alpha``
    when the mean per-agent entropy ``H`` (a constant) is below the target.

    ``target_entropy`` is a float, or an array broadcastable to ``entropy_`` (a target per
    state and agent, e.g. from its legal actions): then ``H - H_target`` is their mean
    difference."""
    if isinstance(target_entropy, int | float):
        return log_alpha * (jax.lax.stop_gradient(jnp.mean(entropy_)) - target_entropy)
    return log_alpha * jax.lax.stop_gradient(jnp.mean(entropy_ - target_entropy))


def discrete_action_mi(probs: Array, log_w: Array) -> Array:
    """Exact MI between the actions of agent pairs under the latent mixture, mean over pairs.

    ``p(a^i, a^j | s) = sum_m w_m pi^i(a^i | z_m) pi^j(a^j | z_m)``; the MI of that joint.

    Args:
        probs: ``[M, N, n]`` per-latent policies; log_w: ``[M]`` mixture log weights.

    Returns:
        nats (scalar; 0 for one agent).
    """
    n = probs.shape[1]
    if n < 2:
        return jnp.zeros(())
    w = jnp.exp(log_w)
    joint = jnp.einsum("m,mia,mjb->ijab", w, probs, probs)  # [N, N, n, n]
    marg = jnp.einsum("m,mia->ia", w, probs)
    outer = marg[:, None, :, None] * marg[None, :, None, :]
    terms = jax.scipy.special.xlogy(joint, joint) - jax.scipy.special.xlogy(joint, outer)
    mi = jnp.sum(terms, axis=(-1, -2))
    off = 1.0 - jnp.eye(n)
    return jnp.sum(mi * off) / (n * (n - 1))


def discrete_latent_mi(probs: Array, log_w: Array) -> Array:
    """``I(a^j; z | s) = H(sum_m w_m pi^j_m) - sum_m w_m H(pi^j_m)``, mean over agents."""
    w = jnp.exp(log_w)
    marg = jnp.einsum("m,mia->ia", w, probs)
    h_marg = -jnp.sum(_xlogx(marg), -1)
    h_cond = -jnp.einsum("m,mi->i", w, jnp.sum(_xlogx(probs), -1))
    return jnp.mean(h_marg - h_cond)
