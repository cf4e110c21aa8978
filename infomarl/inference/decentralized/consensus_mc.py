"""Consensus Monte Carlo: per-agent NUTS subposteriors combined into a team posterior.

Each agent ``a`` of a team of ``A`` samples its *subposterior*

    p_a(theta) ∝ p(theta)^(1/A) p(y_a | theta, xy_a)

with NUTS on its own measurements only, and the ``A`` sets of draws are combined by the
Gaussian-product rule of consensus Monte Carlo (Scott et al. 2016) or by the product of
Gaussian fits (Neiswanger et al. 2014). Because ``prod_a p_a(theta) ∝ p(theta | all data)``,
the combination is exact when every subposterior is Gaussian; it is an approximation otherwise
(see :func:`consensus_monte_carlo` for when it fails).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from numpyro.diagnostics import effective_sample_size, split_gelman_rubin
from numpyro.infer.hmc import hmc
from numpyro.infer.hmc_util import consensus, parametric
from numpyro.infer.util import initialize_model

from infomarl._validation import as_float_array, check_finite, check_positive_int
from infomarl.inference.belief import ParticleBelief
from infomarl.inference.particle_filter import from_unconstrained, to_unconstrained
from infomarl.plumes.source import PARAM_NAMES, Scenario, SourceParams, SourcePrior
from infomarl.tree import take
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["ConsensusResult", "consensus_monte_carlo", "combine_subposteriors",
           "subposterior_model", "METHODS", "SPACES"]

#: Combination rules: Scott et al.'s consensus average, or the product of Gaussian fits.
METHODS = ("consensus", "parametric")
#: Where the Gaussian-product rule is applied (see :func:`consensus_monte_carlo`).
SPACES = ("constrained", "unconstrained")

#: Fewest draws per agent: a nonsingular 3x3 sample covariance needs 4, and so does split R-hat.
_MIN_DRAWS = 4


class ConsensusResult(NamedTuple):
    """Output of :func:`consensus_monte_carlo`.

    Attributes:
        belief: the combined team posterior, ``num_draws`` equally weighted particles.
        subposteriors: the per-agent NUTS draws, stacked: particle fields of shape
            ``[A, num_chains * num_samples]`` (``jax.vmap`` the belief methods over agents).
            Under ``space="unconstrained"`` these are draws of the prior-tempered target in
            the sampler's unconstrained coordinates (see :func:`subposterior_model`), so their
            product is the posterior in those coordinates, not in ``(x, y, log_rate)``.
        method: ``"consensus"`` or ``"parametric"``.
        space: ``"constrained"`` or ``"unconstrained"``.
        divergences: ``[A]`` number of divergent NUTS transitions per agent (post warmup).
        rhat: ``[A, 3]`` split R-hat per agent of ``(x, y, log_rate)`` (over the agent's
            chains, each chain split in halves; valid with ``num_chains=1`` too).
        ess: ``[A, 3]`` effective sample size per agent of ``(x, y, log_rate)``.
        step_size: ``[A]`` adapted NUTS step size per agent.
        outside_box: fraction of the combined draws outside the prior box (always 0 for
            ``space="unconstrained"``; > 0 flags a subposterior pressing against a wall).
    """

    belief: ParticleBelief
    subposteriors: ParticleBelief
    method: str
    space: str
    divergences: np.ndarray
    rhat: np.ndarray
    ess: np.ndarray
    step_size: np.ndarray
    outside_box: float


# -- the per-agent model -------------------------------------------------------------------------
def subposterior_model(scenario: Scenario, num_agents: int, space: str = "constrained"):
    """The numpyro model of one agent's subposterior, with the prior raised to ``1/num_agents``.

    Returns ``model(xy[T, 2], y[T], mask[T])`` with sample sites ``x``, ``y``, ``log_rate`` and
    ``obs``; measurements where ``mask`` is False contribute nothing (``numpyro.handlers.mask``;
    their ``xy``/``y`` are replaced by finite fill values first, so padding may hold anything).

    The two ways of tempering the prior are *not* equivalent for the bounded position:

    * ``space="constrained"`` (default): the prior sites are unscaled and ``numpyro.factor``
      adds ``(1/A - 1) log p(theta)``, so the tempered density is ``p(theta)^(1/A)`` in
      ``(x, y, log_rate)`` itself: the product is the full posterior of ``theta``. (Here the
      uniform box term is a constant; only the ``log_rate`` Gaussian is tempered.)
    * ``space="unconstrained"``: the prior sites sit under ``numpyro.handlers.scale(1/A)``.
      numpyro scales the log-Jacobian of the box-to-real (logit) transform with the site, so the
      tempered density is ``(p(theta) |d theta / d z|)^(1/A)`` in the sampler's unconstrained
      coordinates ``z``: the product of the ``A`` subposteriors is the full posterior *of z*.
      Combine these draws in ``z`` (what :func:`combine_subposteriors` does for this space).

    Combining draws of one tempering in the other space is off by ``(A - 1) log|d theta/d z|``.
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    num_agents = check_positive_int("num_agents", num_agents)
    _check_choice("space", space, SPACES)
    power = 1.0 / num_agents
    prior, plume, sensor = scenario.prior, scenario.plume, scenario.sensor

    def model(xy, y, mask):
        if space == "unconstrained":
            with numpyro.handlers.scale(scale=power):
                params = prior.sample_numpyro()
        else:
            params = prior.sample_numpyro()
            log_prior = sum(d.log_prob(v) for d, v in
                            zip(prior.distributions(), params, strict=True))
            numpyro.factor("prior_temper", (power - 1.0) * log_prior)
        mask = jnp.asarray(mask, bool)
        y_safe = jnp.where(mask, y, sensor.fill_value)
        xy_safe = jnp.where(mask[..., None], xy, 0.0)
        mean = plume.mean(params, xy_safe)
        # a CoarsenedSensor's weight scales the observed site as in Scenario.numpyro_model
        with numpyro.handlers.mask(mask=mask), numpyro.handlers.scale(
                scale=sensor.likelihood_weight):
            numpyro.sample("obs", sensor.distribution(mean), obs=y_safe)

    return model


# -- vmapped NUTS ----------------------------------------------------------------------------------
def _nuts_one(key, xy, y, mask, *, model, num_warmup, num_samples, target_accept_prob,
              max_tree_depth, dense_mass):
    """One NUTS chain on one agent's data (traced; ``jax.vmap`` over agents x chains)."""
    k_init, k_run = jax.random.split(key)
    args = (xy, y, mask)
    init, potential_fn_gen, postprocess_fn_gen, _ = initialize_model(
        k_init, model, model_args=args, dynamic_args=True)
    init_kernel, sample_kernel = hmc(potential_fn_gen=potential_fn_gen, algo="NUTS")
    state = init_kernel(init, num_warmup, target_accept_prob=target_accept_prob,
                        max_tree_depth=max_tree_depth, dense_mass=dense_mass, model_args=args,
                        rng_key=k_run)

    def step(s, _):
        s = sample_kernel(s, model_args=args)
        return s, (s.z, s.diverging)

    # One scan over warmup and sampling (the NUTS step is traced and compiled once; the kernel
    # adapts while ``state.i < num_warmup``); the warmup part of the trace is dropped.
    state, (z, diverging) = jax.lax.scan(step, state, length=num_warmup + num_samples)
    z = take(z, slice(num_warmup, None))
    diverging = diverging[num_warmup:]
    constrained = jax.vmap(postprocess_fn_gen(*args))(z)
    return ({n: constrained[n] for n in PARAM_NAMES}, diverging,
            state.adapt_state.step_size)


@eqx.filter_jit
def _nuts_team(keys, scenario, xy, y, mask, num_agents, space, num_warmup, num_samples,
               target_accept_prob, max_tree_depth, dense_mass):
    """All agents' chains as one compiled, vmapped program (batch ``A * num_chains``)."""
    model = subposterior_model(scenario, num_agents, space)

    def one(k, a, b, m):
        return _nuts_one(k, a, b, m, model=model, num_warmup=num_warmup,
                         num_samples=num_samples, target_accept_prob=target_accept_prob,
                         max_tree_depth=max_tree_depth, dense_mass=dense_mass)

    return jax.vmap(one)(keys, xy, y, mask)


# -- combination ---------------------------------------------------------------------------------
def combine_subposteriors(key: PRNGKey, subposteriors: ParticleBelief, prior: SourcePrior, *,
                          method: str = "consensus", diagonal: bool = False,
                          num_draws: int | None = None,
                          space: str = "constrained") -> ParticleBelief:
    """Combine stacked per-agent draws into one team posterior (Gaussian-product rule).

    Args:
        key: PRNG key (pairs draws across agents when ``num_draws`` is given, draws the
            Gaussian for ``"parametric"``).
        subposteriors: equally weighted per-agent draws, particle fields ``[A, N]``, sampled
            from the tempered subposteriors of :func:`subposterior_model` with the same
            ``space``.
        prior: the scenario's ``SourcePrior`` (its box defines the logit map).
        method: ``"consensus"``: ``numpyro.infer.hmc_util.consensus``, the precision-weighted
            average of one draw per agent (``W_a = Sigma_a^-1``, Scott et al. 2016);
            ``"parametric"``: draws from the product of the agents' Gaussian fits
            (``numpyro.infer.hmc_util.parametric``, as ``parametric_draws`` but with the
            covariance symmetrized before the Cholesky; Neiswanger et al. 2014).
        diagonal: use the per-parameter variances instead of the full covariances.
        num_draws: number of combined draws; default ``N`` (for ``"consensus"`` the ``i``-th
            draws of all agents are then averaged, no resampling).
        space: ``"constrained"``: combine ``(x, y, log_rate)`` directly;
            ``"unconstrained"``: combine ``z = (logit x, logit y, log_rate)`` and map back
            into the box.

    Returns:
        An equally weighted ``ParticleBelief`` of ``num_draws`` particles (fields ``[D]``).
    """
    if not isinstance(subposteriors, ParticleBelief):
        raise TypeError("`subposteriors` must be a ParticleBelief, "
                        f"got {type(subposteriors).__name__}")
    if not isinstance(prior, SourcePrior):
        raise TypeError(f"`prior` must be a SourcePrior, got {type(prior).__name__}")
    _check_choice("method", method, METHODS)
    _check_choice("space", space, SPACES)
    if not isinstance(diagonal, (bool, np.bool_)):
        raise TypeError(f"`diagonal` must be a bool, got {diagonal!r}")
    if jnp.ndim(subposteriors.log_weights) != 2:
        raise ValueError("`subposteriors` must be stacked with a leading agent axis "
                         f"(fields [A, N]), got shape {jnp.shape(subposteriors.log_weights)}")
    n = subposteriors.log_weights.shape[-1]
    if n < _MIN_DRAWS:
        raise ValueError(f"`subposteriors` needs at least {_MIN_DRAWS} draws per agent for a "
                         f"nonsingular covariance, got {n}")
    num_draws = n if num_draws is None else check_positive_int("num_draws", num_draws)

    params = _combine(_raw_key(key), subposteriors.particles, prior, method, bool(diagonal),
                      None if (method == "consensus" and num_draws == n) else num_draws, space)
    return ParticleBelief.from_samples(params)


@eqx.filter_jit
def _combine(key, particles, prior, method, diagonal, num_draws, space) -> SourceParams:
    """The combination proper, one compiled program per (shapes, method, space, ...)."""
    if space == "unconstrained":
        theta = to_unconstrained(particles, prior)  # [A, N, 3]
    else:
        theta = particles.stack()
    subs = [{"theta": theta[a]} for a in range(theta.shape[0])]
    if method == "consensus":
        draws = consensus(subs, num_draws=num_draws, diagonal=diagonal, rng_key=key)["theta"]
    else:
        draws = _parametric_draws(subs, num_draws, diagonal, key)
    if space == "unconstrained":
        return from_unconstrained(draws, prior)[0]
    return SourceParams.unstack(draws)


# -- the public entry point ----------------------------------------------------------------------
def consensus_monte_carlo(key: PRNGKey, scenario: Scenario, xy: ArrayLike, y: ArrayLike,
                          mask: ArrayLike | None = None, *, num_samples: int = 500,
                          num_warmup: int = 500, num_chains: int = 1,
                          method: str = "consensus", diagonal: bool = False,
                          num_draws: int | None = None, space: str = "constrained",
                          target_accept_prob: float = 0.8, max_tree_depth: int = 10,
                          dense_mass: bool = False) -> ConsensusResult:
    """Consensus Monte Carlo over a team: NUTS per agent on its own data, then combine.

    Agent ``a`` samples ``p_a(theta) ∝ p(theta)^(1/A) p(y_a | theta, xy_a)`` with NUTS
    (:func:`subposterior_model`); the ``A`` draw sets are merged by
    :func:`combine_subposteriors`. Only the per-agent draws would cross the network (``A * N *
    3`` floats), never the raw measurements.

    **How NUTS runs.** numpyro's functional NUTS (``numpyro.infer.hmc.hmc``) is ``jax.vmap``-ed
    over the ``A * num_chains`` (agent, chain) pairs inside one ``jit``: one compilation for the
    whole team (all agents share the padded shape ``[T]``), warmup and sampling as one
    ``lax.scan``. Each agent adapts its own step size and diagonal (or dense) mass matrix. A
    vmapped NUTS step lasts as long as the deepest tree in the batch, so an agent with a hard
    posterior slows the others down; the batch still spares ``A`` sequential runs, each paying
    the per-step overhead of a small model. The compilation is cached across calls with the
    same shapes, sample counts, settings and scenario structure. No progress bar.

    **Where the Gaussian-product rule is applied** (``space``). The default ``"constrained"``
    combines ``(x, y, log_rate)`` directly, with the prior tempered in ``theta``
    (:func:`subposterior_model`), so the product of the subposteriors is exactly the posterior
    of ``theta``. ``"unconstrained"`` combines ``z = (logit x, logit y, log_rate)`` (the box
    mapped onto ``R^2`` by :func:`~infomarl.inference.particle_filter.to_unconstrained`), with
    the prior tempered in ``z`` (Jacobian included), and maps the result back, so every combined
    draw lies inside the box. Both product identities are exact; the choice is about *which
    coordinates make the subposteriors Gaussian*. With a likelihood that is Gaussian in the
    position (the regime where consensus Monte Carlo is valid at all) and the source away from
    the walls, the subposteriors are Gaussian in ``theta`` and the logit map skews them, which
    biases the unconstrained combination. Hence the default. Prefer
    ``"unconstrained"`` when subposteriors press against a wall (a truncated Gaussian in
    ``theta`` is closer to Gaussian in ``z``); with ``"constrained"`` combined draws can then
    fall outside the box, which ``ConsensusResult.outside_box`` reports.

    **When it fails.** The rule is exact only for Gaussian subposteriors (Scott et al. 2016;
    Neiswanger et al. 2014); it only uses each agent's mean and covariance. It is badly wrong
    when subposteriors are strongly non-Gaussian, which for plume search is common:

    * *ring / banana subposteriors*: an agent that measured near one spot learns its range to
      the source, not the bearing: its subposterior is a ring (or a crescent downwind) whose
      mean lies near the agent, in a region of low posterior mass; the team posterior is the
      intersection of the rings but the combined mean lands near a precision-weighted average of
      the ring centres (demonstrated in the tests: many posterior sd off);
    * *multimodal subposteriors* (symmetric designs, ambiguous wind), where averaging draws from
      different modes lands between them;
    * *prior-dominated subposteriors* of agents that saw no plume: their tempered-prior
      subposterior is near uniform over the box (or over the region the non-detections leave),
      and its covariance is treated as if it were Gaussian information, pulling the combined
      mean toward the box centre and shrinking the spread.

    Check the subposteriors (``result.subposteriors``, ``rhat``, ``divergences``) and prefer
    measurement sharing or likelihood consensus when they are not near-Gaussian.

    Args:
        key: PRNG key.
        scenario: the ``Scenario`` (plume, sensor, prior).
        xy: per-agent measurement positions ``[A, T, 2]`` (m), padded to a common ``T``.
        y: per-agent measurements ``[A, T]`` (the sensor's units).
        mask: optional boolean ``[A, T]``; ``False`` marks padding or invalid entries, which
            are ignored (and may hold any value, NaN included). Default: all valid. An agent
            with no valid entry samples its tempered prior.
        num_samples: NUTS draws kept per chain (>= 4).
        num_warmup: NUTS adaptation steps per chain (>= 1).
        num_chains: chains per agent; each agent's subposterior pools its chains.
        method: ``"consensus"`` (Scott et al.'s weighted average of draws) or
            ``"parametric"`` (draws from the product of Gaussian fits).
        diagonal: combine with per-parameter variances instead of full covariances.
        num_draws: number of combined draws (default ``num_chains * num_samples``).
        space: ``"constrained"`` (default) or ``"unconstrained"``, see above.
        target_accept_prob, max_tree_depth, dense_mass: NUTS settings (numpyro's meaning).

    Returns:
        A :class:`ConsensusResult`; ``belief`` holds ``num_draws`` equally weighted particles.

    Raises:
        TypeError: ``scenario`` not a ``Scenario``, non-numeric data, non-boolean ``mask``,
            non-integer counts.
        ValueError: wrong shapes (``xy`` not ``[A, T, 2]`` with ``A, T >= 1``, ``y`` not
            ``[A, T]``, ``mask`` not ``[A, T]``), non-finite or sensor-invalid valid entries,
            non-positive counts, ``num_samples < 4``, unknown ``method`` or ``space``.
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    _check_choice("method", method, METHODS)
    _check_choice("space", space, SPACES)
    if not isinstance(diagonal, (bool, np.bool_)):
        raise TypeError(f"`diagonal` must be a bool, got {diagonal!r}")
    num_samples = check_positive_int("num_samples", num_samples)
    num_warmup = check_positive_int("num_warmup", num_warmup)
    num_chains = check_positive_int("num_chains", num_chains)
    max_tree_depth = check_positive_int("max_tree_depth", max_tree_depth)
    if num_samples < _MIN_DRAWS:
        raise ValueError(f"`num_samples` must be >= {_MIN_DRAWS} (covariance of 3 parameters, "
                         f"split R-hat), got {num_samples}")
    if num_draws is not None:
        num_draws = check_positive_int("num_draws", num_draws)
    if not (isinstance(target_accept_prob, (float, int)) and 0 < target_accept_prob < 1):
        raise ValueError(f"`target_accept_prob` must be in (0, 1), got {target_accept_prob!r}")
    xy, y, mask = _check_team_data(scenario, xy, y, mask)
    num_agents = xy.shape[0]

    k_nuts, k_combine = jax.random.split(_raw_key(key))
    keys = jax.random.split(k_nuts, num_agents * num_chains)
    rep = lambda v: jnp.repeat(v, num_chains, axis=0)  # agent-major: (a, c) -> a * C + c
    samples, diverging, step_size = _nuts_team(
        keys, scenario, rep(xy), rep(y), rep(mask), num_agents, space, num_warmup, num_samples,
        float(target_accept_prob), max_tree_depth, bool(dense_mass))

    per_agent = {n: samples[n].reshape(num_agents, num_chains, num_samples) for n in PARAM_NAMES}
    sub_params = SourceParams(*(per_agent[n].reshape(num_agents, -1) for n in PARAM_NAMES))
    for name, v in zip(PARAM_NAMES, sub_params, strict=True):
        check_finite(f"subposterior draws of {name!r}", v)
    n_sub = num_chains * num_samples
    subposteriors = ParticleBelief(
        sub_params, jnp.full((num_agents, n_sub), -np.log(n_sub), sub_params.x.dtype))

    chains = np.stack([np.asarray(per_agent[n]) for n in PARAM_NAMES], -1)  # [A, C, S, 3]
    rhat = np.stack([split_gelman_rubin(chains[a]) for a in range(num_agents)])
    ess = np.stack([effective_sample_size(chains[a]) for a in range(num_agents)])
    divergences = np.asarray(diverging).reshape(num_agents, -1).sum(-1)
    step_size = np.asarray(step_size).reshape(num_agents, num_chains).mean(-1)

    belief = combine_subposteriors(k_combine, subposteriors, scenario.prior, method=method,
                                   diagonal=diagonal, num_draws=num_draws, space=space)
    pos = np.stack([np.asarray(belief.particles.x), np.asarray(belief.particles.y)], -1)
    lo, hi = np.asarray(scenario.prior.lo), np.asarray(scenario.prior.hi)
    outside_box = float(np.mean(np.any((pos < lo) | (pos > hi), axis=-1)))
    return ConsensusResult(belief, subposteriors, method, space, divergences, rhat, ess,
                           step_size, outside_box)


# -- helpers ---------------------------------------------------------------------------------------
def _parametric_draws(subs, num_draws: int, diagonal: bool, key) -> Array:
    """``numpyro.infer.hmc_util.parametric_draws`` with a symmetrized covariance.

    numpyro's version hands ``inv(sum_a Sigma_a^-1)`` to ``MultivariateNormal``, whose argument
    validation rejects it when float32 round-off leaves it slightly asymmetric.
    """
    mean, cov = parametric(subs, diagonal=diagonal)
    eps = jax.random.normal(key, (num_draws, mean.shape[-1]), mean.dtype)
    if diagonal:
        return mean + jnp.sqrt(cov) * eps
    chol = jnp.linalg.cholesky(0.5 * (cov + cov.T))
    return mean + eps @ chol.T


def _check_choice(name: str, value, choices: tuple[str, ...]) -> None:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"`{name}` must be one of {choices}, got {value!r}")


def _raw_key(key):
    """numpyro's samplers still expect raw ``uint32[2]`` keys."""
    key = jnp.asarray(key)
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return key


def _check_team_data(scenario: Scenario, xy, y, mask) -> tuple[Array, Array, Array]:
    xy = as_float_array("xy", xy)
    y = as_float_array("y", y)
    if xy.ndim != 3 or xy.shape[-1] != 2 or xy.shape[0] < 1 or xy.shape[1] < 1:
        raise ValueError(f"`xy` must have shape [A, T, 2] with A >= 1 agents and T >= 1 "
                         f"measurements, got {xy.shape}")
    if y.shape != xy.shape[:2]:
        raise ValueError(f"`y` must have shape [A, T] = {xy.shape[:2]}, got {y.shape}")
    if mask is None:
        mask = jnp.ones(y.shape, bool)
    else:
        mask = jnp.asarray(mask)
        if mask.dtype != jnp.bool_:
            raise TypeError(f"`mask` must be boolean, got dtype {mask.dtype}")
        if mask.shape != y.shape:
            raise ValueError(f"`mask` must have shape [A, T] = {y.shape}, got {mask.shape}")
    valid = np.asarray(mask)
    check_finite("xy", np.asarray(xy)[valid])
    scenario.check_inputs(np.asarray(xy)[valid], np.asarray(y)[valid])
    return xy, y, mask
