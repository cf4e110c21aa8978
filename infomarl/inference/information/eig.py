"""Expected information gain of candidate measurements under a particle belief.

An exact sum over outcomes for discrete sensors, Monte Carlo over outcomes simulated from the
particles for continuous ones, in one batched jitted call over candidates.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from infomarl._validation import as_float_array, check_finite, check_positive_int, is_concrete
from infomarl.inference.belief import POISSON_TAIL_EPS, AbstractBelief, EIGResult, ParticleBelief
from infomarl.inference.information._samples import (
    check_belief,
    check_log_weights,
    check_method,
    normalize,
)
from infomarl.plumes.source import Scenario
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["EIGResult", "EIG_METHODS", "POISSON_TAIL_EPS", "expected_information_gain"]

EIG_METHODS = ("auto", "exact", "mc")


# A finite floor for log-weights: zero weights stay exactly 0 after ``exp``, with no NaN.
_LOG_WEIGHT_FLOOR = -1e30


def _per_measurement(tables: tuple, j: int) -> tuple:
    return tuple(t[j] for t in tables)


def _joint_loglik(sensor, yf, mf, num_measurements: int) -> Array:
    """``sum_j log p(y_j | mean_j)`` from the sensor's tables, the measurement axis ``j``
    leading in every table (``sensor.grid_log_likelihood`` per measurement)."""
    total = sensor.grid_log_likelihood(_per_measurement(yf, 0), _per_measurement(mf, 0))
    for j in range(1, num_measurements):
        total = total + sensor.grid_log_likelihood(_per_measurement(yf, j),
                                                   _per_measurement(mf, j))
    return total


def _log_upper_bound(sensor, yf, mf, lw: Array, num_measurements: int) -> Array | None:
    """An upper bound on ``lw_n + sum_j log p(y_j | mean_jn)`` over ``n``, broadcastable to
    ``[S, M]`` (tables as in :func:`_eig_mc`), from the sensor's ``log_likelihood_bound``
    ``log p(y | mean) <= a(mean) + b(y)``; ``None`` where the sensor has none."""
    parts = [sensor.log_likelihood_bound(_per_measurement(yf, j), _per_measurement(mf, j))
             for j in range(num_measurements)]
    if any(part is None for part in parts):
        return None
    per_mean = sum(a for a, _ in parts)  # [S, 1, N] or scalar
    per_outcome = sum(b for _, b in parts)  # [S, M, 1] or scalar
    return (jnp.max(per_mean + lw, -1, keepdims=True) + per_outcome)[..., 0]


# =============================================================================================
# Expected information gain
# =============================================================================================
def _means(belief: ParticleBelief, scenario: Scenario, sets: Array) -> Array:
    """Mean signal of every particle at every position: ``[S, J, N]``."""
    per_particle = jax.vmap(lambda p: scenario.mean(p, sets))(belief.particles)  # [N, S, J]
    return jnp.moveaxis(per_particle, 0, -1)


def _draw_indices(key: PRNGKey, log_w: Array, num: int) -> Array:
    """``num`` i.i.d. particle indices with probabilities ``exp(log_w)`` (inverse CDF).

    ``O(N + num log N)``, where ``jax.random.categorical``'s Gumbel trick draws ``num x N``
    random numbers.
    """
    w = jnp.exp(log_w)
    cdf = jnp.cumsum(w)
    u = jax.random.uniform(key, (num,), cdf.dtype) * cdf[-1]
    last = w.shape[0] - 1 - jnp.argmax(w[::-1] > 0)  # never return a trailing zero weight
    return jnp.minimum(jnp.searchsorted(cdf, u, side="right"), last)


@partial(jax.jit, static_argnames=("num_outcomes",))
def _eig_mc(key: PRNGKey, belief: ParticleBelief, scenario: Scenario, sets: Array,
            num_outcomes: int) -> EIGResult:
    sensor = scenario.sensor
    num_sets, num_meas = sets.shape[0], sets.shape[1]
    lw = normalize(belief.log_weights)
    means = _means(belief, scenario, sets)  # [S, J, N]
    key_idx, key_y = jax.random.split(key)
    idx = _draw_indices(key_idx, lw, num_outcomes)  # [M], i_m ~ w
    means_gen = means[..., idx]  # [S, J, M]
    # The same key for every set: common random numbers across candidates.
    y = jax.vmap(lambda mu: sensor.sample(key_y, mu))(means_gen)  # [S, J, M]
    yf = sensor.outcome_table(y)
    mf = sensor.noise_table(means)
    # Move the measurement axis first: features [J, S, M, 1] (outcomes), [J, S, 1, N] (means).
    yf_b = tuple(jnp.moveaxis(f, 1, 0)[..., None] for f in yf)
    mf_b = tuple(jnp.moveaxis(f, 1, 0)[..., None, :] for f in mf)
    mf_gen = tuple(jnp.moveaxis(f[..., idx], 1, 0) for f in mf)
    ll_gen = _joint_loglik(sensor, tuple(f[..., 0] for f in yf_b), mf_gen, num_meas)  # [S, M]
    # log p(y_m) = logsumexp_n(lw_n + ll[s, m, n]) in ONE pass over [S, M, N] (a max pass
    # first would double the cost), stabilised by s = the generating particle's own term c
    # (always one term of the sum, so the sum is >= exp(c - s)). Where the sensor gives an upper
    # bound U on every term, s = max(c, U - 60) makes overflow impossible; the generating term
    # can then only underflow if it lies 147 nats below the bound. Other sensors use s = c and
    # fall back to the two-pass form if the sum overflowed (c more than ~80 nats below another
    # particle's term): that ``lax.cond`` turns into a select, running both, under ``vmap``.
    c = ll_gen + lw[idx]
    bound = _log_upper_bound(sensor, yf_b, mf_b, lw, num_meas)
    stab = c if bound is None else jnp.maximum(c, bound - 60.0)

    def full_ll():
        return _joint_loglik(sensor, yf_b, mf_b, num_meas) + lw

    log_marginal = stab + jnp.log(jnp.sum(jnp.exp(full_ll() - stab[..., None]), -1))
    if bound is None:
        log_marginal = jax.lax.cond(jnp.all(jnp.isfinite(log_marginal)), lambda: log_marginal,
                                    lambda: logsumexp(full_ll(), -1))
    terms = ll_gen - log_marginal  # [S, M]
    eig = jnp.mean(terms, -1)
    stderr = jnp.std(terms, -1, ddof=1) / math.sqrt(num_outcomes) if num_outcomes > 1 else \
        jnp.full((num_sets,), jnp.inf, terms.dtype)
    return EIGResult(eig, stderr, jnp.zeros_like(eig))


@partial(jax.jit, static_argnames=("num_values",))
def _eig_exact(belief: ParticleBelief, scenario: Scenario, sets: Array,
               num_values: int) -> EIGResult:
    sensor = scenario.sensor
    num_meas = sets.shape[1]
    dtype = jnp.result_type(sets.dtype, belief.log_weights.dtype)
    lw = normalize(belief.log_weights)
    means = _means(belief, scenario, sets)  # [S, J, N]
    values = jnp.arange(num_values, dtype=dtype)  # Poisson counts 0..C, or detections {0, 1}
    grid = jnp.stack(jnp.meshgrid(*([values] * num_meas), indexing="ij"), -1).reshape(
        -1, num_meas)  # [G, J]
    yf = tuple(f.T[:, None, :, None] for f in sensor.outcome_table(grid))  # [J, 1, G, 1]
    mf = tuple(jnp.moveaxis(f, 1, 0)[..., None, :] for f in sensor.noise_table(means))

    lw_safe = jnp.maximum(lw, _LOG_WEIGHT_FLOOR)  # zero weights stay exactly 0 after exp, no NaN
    barrier = jax.lax.optimization_barrier
    # Two passes over [S, G, N], each one fused reduction over the particles. The barriers keep
    # XLA from sharing the passes' elementwise work or merging the later sums over outcomes
    # into them, either of which materialises [S, G, N] arrays.
    # Pass 1: p(y_g) = sum_n w_n p(y_g | theta_n). A pmf is <= 1 and the weights are
    # normalized, so no stabiliser is needed; outcomes whose mixture probability underflows
    # (< 1e-38 in float32) contribute nothing.
    marginal = barrier(jnp.sum(jnp.exp(_joint_loglik(sensor, yf, mf, num_meas) + lw_safe), -1))
    log_marginal = jnp.where(marginal > 0, jnp.log(jnp.where(marginal > 0, marginal, 1.0)), 0.0)
    # Pass 2: with r = log p(y_g | theta_n) - log p(y_g), the outcome's share of the EIG is
    # p(y_g) sum_n w_n exp(r) r.
    yf2, mf2, lw2, lm2 = barrier((yf, mf, lw_safe, log_marginal))
    r = _joint_loglik(sensor, yf2, mf2, num_meas) - lm2[..., None]
    per_outcome = barrier(jnp.sum(jnp.exp(r + lw2) * r, -1)) * marginal  # [S, G]
    eig = jnp.maximum(jnp.sum(per_outcome, -1), 0.0)  # >= 0 up to rounding (log-sum inequality)
    tail = jnp.clip(1.0 - jnp.sum(marginal, -1), 0.0, 1.0)
    return EIGResult(eig, jnp.zeros_like(eig), tail)


@jax.jit
def _max_mean(belief: ParticleBelief, scenario: Scenario, sets: Array) -> Array:
    """The largest mean signal over the candidates and the particles of positive weight."""
    means = _means(belief, scenario, sets)
    return jnp.max(jnp.where(belief.log_weights > -jnp.inf, means, -jnp.inf))


def _candidate_sets(candidates, joint: bool) -> tuple[Array, tuple[int, ...]]:
    """Candidate positions as sets ``[S, J, 2]`` and the output shape."""
    c = as_float_array("candidates", candidates)
    shape = jnp.shape(c)
    if joint:
        if len(shape) not in (2, 3) or shape[-1] != 2:
            raise ValueError("`candidates` must be [K, 2] (one joint set) or [B, K, 2] (B joint "
                             f"sets) with joint=True, got shape {shape}")
    elif len(shape) != 2 or shape[-1] != 2:
        raise ValueError(f"`candidates` must be positions [K, 2] (m), got shape {shape}")
    if 0 in shape:
        raise ValueError(f"`candidates` must not be empty, got shape {shape}")
    check_finite("candidates", c)
    if not joint:
        return c[:, None, :], shape[:1]
    if len(shape) == 2:
        return c[None], ()
    return c, shape[:1]


def expected_information_gain(
    key: PRNGKey,
    belief,
    scenario: Scenario,
    candidates: ArrayLike,
    num_outcomes: int = 64,
    *,
    joint: bool = False,
    method: str = "auto",
    max_count: int | None = None,
    tail_eps: float = POISSON_TAIL_EPS,
    max_outcomes: int = 4096,
) -> EIGResult:
    """Expected information gain (nats) of one more measurement at each candidate position.

    ``EIG(c) = I(theta; y_c) = E_{theta ~ belief, y ~ p(y | theta, c)}[log p(y | theta, c) -
    log p(y | c)]`` with ``p(y | c) = sum_i w_i p(y | theta_i, c)``: the mutual information
    between the source and the measurement under the particle belief (the expected
    ``D_KL(posterior || belief)`` of the update). All candidates are evaluated in one jitted,
    batched call; shapes are static.

    * Discrete sensors (``sensor.discrete``), ``method="exact"`` (the default ``"auto"``
      choice for them, e.g. ``PoissonSensor`` and ``ThresholdSensor``): an exact sum over
      outcomes, ``sum_y sum_i w_i p(y | theta_i) [log p(y | theta_i) - log p(y)]``,
      non-negative up to rounding (tiny negatives are clipped to 0) and 0 for a point-mass
      belief. The outcomes ``0..V-1`` come from the sensor's ``outcome_support``: a bounded
      support is used whole (a detector's ``V = 2``, or ``max_count + 1`` if smaller); an
      unbounded one (Poisson counts) is cut at ``V = max_count + 1`` or, when ``max_count``
      is ``None``, at the sensor's ``outcome_support(max_mean, tail_eps)`` for the largest
      mean signal ``max_mean`` over the candidates and the particles of positive weight (for
      the Poisson sensor, the smallest ``C`` with ``P(Y > C | lambda_max) <= tail_eps``; the
      tail grows with the rate, so every particle's tail is below ``tail_eps``), rounded up
      to a multiple of 8 to share compilations. The left-out mass is returned as
      ``tail_mass``. Choosing the cut from the data needs concrete inputs: under ``jit`` pass
      ``max_count``.
    * Continuous sensors (and ``method="mc"``): Monte Carlo over ``M = num_outcomes``
      simulated outcomes ``y_m ~ p(y | theta_{i_m})``, ``i_m ~ w``, with the marginal
      likelihood evaluated exactly under the particle mixture (``O(M N)`` per candidate):
      ``EIG ~ 1/M sum_m [log p(y_m | theta_{i_m}) - log sum_i w_i p(y_m | theta_i)]``. This is
      unbiased for the mutual information of the particle belief; ``stderr`` is the sample
      standard deviation of the terms over ``sqrt(M)``. The same particle indices and noise
      draws are used for every candidate (common random numbers), so differences between
      candidates are estimated more precisely than the ``stderr`` of each. Estimates may be
      slightly negative where the EIG is ~0.

    Cost: the Monte Carlo path makes one fused pass over ``K x M x N`` likelihoods (plus the
    ``K x N`` plume means); the exact path two passes over ``K x V x N``. The sensor's
    ``noise_table`` (per candidate and particle) and ``outcome_table`` (per outcome) are
    computed once, and its ``grid_log_likelihood`` combines them in the inner loop; its
    ``log_likelihood_bound`` stabilises the Monte Carlo log-sum-exp in that one pass (a sensor
    whose bound is ``None`` gets a rarely taken two-pass fallback, which ``vmap`` evaluates
    anyway). ``tail_mass`` is accurate to float rounding (~1e-7 in float32). The kernels are
    cached jitted functions (compiled once per shape and sensor type); calling this under
    your own ``jit`` is fine too.

    Other beliefs: any :class:`~infomarl.inference.belief.AbstractBelief`. One that sums the
    EIG exactly itself answers first (``belief.exact_information_gain``: a ``GridBelief`` for
    its ``HitModel`` and for discrete sensors of a ``Scenario``; not with ``method="mc"``);
    otherwise the estimators above run on ``belief.to_particles()``.

    Args:
        key: PRNG key (used by the Monte Carlo path only).
        belief: the current belief: a ``ParticleBelief`` (``N`` particles) or another
            ``AbstractBelief`` (see above).
        scenario: the ``Scenario`` (plume, sensor, prior; the prior is not used), or a model
            the belief answers for itself (a ``HitModel`` for a ``GridBelief``).
        candidates: positions (m). ``[K, 2]``: ``K`` separate candidates, one EIG each.
            With ``joint=True``: ``[K, 2]`` is *one* set of ``K`` measurements taken together
            (e.g. by ``K`` agents at once) and the result is the EIG of the joint outcome, not
            the sum of single gains; ``[B, K, 2]`` gives ``B`` such sets.
        num_outcomes: ``M``, simulated outcomes per candidate (Monte Carlo path).
        joint: treat ``candidates`` as joint measurement sets (see above).
        method: ``"auto"``, ``"exact"`` (discrete sensors only) or ``"mc"``.
        max_count: the largest outcome an exact sum runs over (static, e.g. Poisson counts
            ``0..max_count``); ``None`` lets the sensor choose from ``tail_eps``.
        tail_eps: tail probability left out of an unbounded support (default
            :data:`POISSON_TAIL_EPS`).
        max_outcomes: the most outcome combinations an exact sum may enumerate (``V^K`` for a
            joint set of ``K`` measurements: ``(C+1)^K`` Poisson, ``2^K`` detectors); beyond it
            ``"auto"`` uses Monte Carlo and ``"exact"`` raises.

    Returns:
        An :class:`EIGResult` ``(eig, stderr, tail_mass)``, each of shape ``[K]`` (single),
        ``[]`` (one joint set) or ``[B]`` (joint sets).

    Example:
        >>> import jax
        >>> from infomarl.plumes import GaussianPlume, GaussianSensor, Scenario, SourcePrior
        >>> sc = Scenario(GaussianPlume(wind_speed=3.0, stability="C"),
        ...               GaussianSensor(sigma=1e-3, relative=0.1), SourcePrior())
        >>> b = ParticleBelief.from_prior(jax.random.key(0), sc, 256)
        >>> res = expected_information_gain(jax.random.key(1), b, sc,
        ...                                 jax.numpy.array([[50.0, 50.0], [90.0, 50.0]]))
        >>> res.eig.shape, bool(res.eig[1] > 0)
        ((2,), True)
    """
    method = check_method(method, EIG_METHODS)
    if not isinstance(belief, AbstractBelief):
        raise TypeError("`belief` must be a belief (an AbstractBelief such as ParticleBelief or "
                        f"GridBelief), got {type(belief).__name__}")
    if method != "mc":
        own = belief.exact_information_gain(scenario, candidates, joint=joint,
                                            max_count=max_count, tail_eps=tail_eps)
        if own is not None:
            return own
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    belief = belief.to_particles()
    check_belief("belief", belief)
    num_outcomes = check_positive_int("num_outcomes", num_outcomes)
    max_outcomes = check_positive_int("max_outcomes", max_outcomes)
    if not isinstance(joint, bool):
        raise TypeError(f"`joint` must be a bool, got {joint!r}")
    sets, out_shape = _candidate_sets(candidates, joint)
    log_w = check_log_weights("belief", belief.log_weights)
    belief = ParticleBelief(belief.particles, log_w)
    num_meas = sets.shape[1]
    sensor = scenario.sensor

    num_values = None
    if sensor.discrete and method != "mc":
        bounded = sensor.outcome_support(None, tail_eps)  # a support whatever the mean, if any
        if max_count is not None:
            if isinstance(max_count, bool) or not isinstance(max_count, int | np.integer) or \
                    max_count < 0:
                raise ValueError(f"`max_count` must be a non-negative int, got {max_count!r}")
            num_values = int(max_count) + 1 if bounded is None else min(int(max_count) + 1,
                                                                        bounded)
        elif bounded is not None:
            num_values = bounded
        else:
            if not (0.0 < float(tail_eps) < 1.0):
                raise ValueError(f"`tail_eps` must be in (0, 1), got {tail_eps!r}")
            if not is_concrete(belief, scenario, sets):
                raise ValueError(f"`max_count` must be given for a {type(sensor).__name__} when "
                                 "the belief, scenario or candidates are traced (e.g. under jit)")
            max_mean = float(_max_mean(belief, scenario, sets))
            num_values = sensor.outcome_support(max_mean, float(tail_eps))
            num_values = -(-num_values // 8) * 8
    if method == "exact" and num_values is None:
        raise ValueError(f"`method`='exact' needs a discrete sensor (one with an outcome "
                         f"support), got {type(sensor).__name__}")
    use_exact = method != "mc" and num_values is not None
    if use_exact and num_values**num_meas > max_outcomes:
        if method == "exact":
            raise ValueError(f"the exact sum needs {num_values}^{num_meas} outcomes, more than "
                             f"`max_outcomes` = {max_outcomes}; raise it or use method='mc'")
        use_exact = False
    if use_exact:
        res = _eig_exact(belief, scenario, sets, num_values)
    else:
        res = _eig_mc(key, belief, scenario, sets, num_outcomes)
    return EIGResult(*(r.reshape(out_shape) for r in res))
