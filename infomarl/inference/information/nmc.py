"""Nested Monte Carlo EIG for any numpyro model, and the linear-Gaussian closed form."""

from __future__ import annotations

import math
from contextlib import nullcontext
from functools import partial
from types import MethodType

import equinox as eqx
import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import logsumexp
from numpyro import handlers
from numpyro.distributions import constraints

from infomarl._validation import as_float_array, check_finite, check_positive_int
from infomarl.inference.information._samples import check_cov
from infomarl.inference.information.eig import EIGResult
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["nmc_eig", "linear_gaussian_eig"]

# Likelihoods per vectorised block of nmc_eig (outer samples x the inner pool).
_BLOCK = 2**18
# Observation sites with at most this many elements are summed by separate slices.
_UNROLL = 16


def _latent_sites(model, design, observation_site: str) -> list[str]:
    tr = handlers.trace(handlers.seed(model, rng_seed=0)).get_trace(design)
    if observation_site not in tr or tr[observation_site]["type"] != "sample":
        sites = [n for n, s in tr.items() if s["type"] == "sample"]
        raise ValueError(f"`observation_site` {observation_site!r} is not a sample site of the "
                         f"model (sample sites: {sites})")
    if tr[observation_site]["is_observed"]:
        raise ValueError(f"`observation_site` {observation_site!r} is observed when the model is "
                         "called as model(design): it must be sampled (y=None)")
    return [n for n, s in tr.items()
            if s["type"] == "sample" and not s["is_observed"] and n != observation_site]


def _sum_small(x: Array) -> Array:
    """The sum of all elements of ``x``, as ``x[0] + x[1] + ...`` when there are few.

    Under the batching of :func:`_nmc` a sum over a short event axis becomes a reduction over
    a minor axis of length ``K``, which XLA's CPU backend does not vectorise; separate slices
    keep the inner loop running along the batch.
    """
    flat = jnp.reshape(x, (-1,))
    if flat.shape[0] > _UNROLL:
        return jnp.sum(flat)
    total = flat[0]
    for i in range(1, flat.shape[0]):
        total = total + flat[i]
    return total


def _obs_log_prob(model, design, latents: dict, y: Array, observation_site: str) -> Array:
    """``log p(y | latents, design)`` of the observation site (summed over its elements).

    ``y`` must be a draw of the model's observation site: its elementwise support check is
    skipped where the support is parameter-free (it holds for every draw), which saves a
    select on every likelihood of the ``N x M`` table.
    """
    conditioned = handlers.condition(handlers.substitute(model, data=latents),
                                     data={observation_site: y})
    tr = handlers.trace(handlers.seed(conditioned, rng_seed=0)).get_trace(design)
    site = tr[observation_site]
    fn = site["fn"]
    while isinstance(fn, dist.Independent):  # its event sum is taken by _sum_small
        fn = fn.base_dist
    check_support = not isinstance(fn.support, constraints.ParameterFreeConstraint)
    with numpyro.validation_enabled(check_support) if not check_support else nullcontext():
        lp = _sum_small(fn.log_prob(site["value"]))
    return lp if site.get("scale") is None else site["scale"] * lp


def _chunk_size(num_outer: int, num_inner: int) -> int:
    """Outer samples per block: a working set of about ``_BLOCK`` likelihoods (1 MB)."""
    return max(1, min(num_outer, _BLOCK // num_inner))


@partial(jax.jit, static_argnames=("func", "num_outer", "num_inner", "observation_site"))
def _nmc(key, owner, design, func, num_outer, num_inner, observation_site):
    model = owner if func is None else func if owner is None else partial(func, owner)
    latents = _latent_sites(model, design, observation_site)  # at trace time: static
    key_outer, key_inner = jax.random.split(key)
    outer = numpyro.infer.Predictive(model, num_samples=num_outer,
                                     return_sites=[*latents, observation_site],
                                     parallel=True)(key_outer, design)
    # One pool of M prior draws for every outer sample (see nmc_eig).
    inner = numpyro.infer.Predictive(model, num_samples=num_inner, return_sites=latents,
                                     parallel=True)(key_inner, design)
    log_prob = partial(_obs_log_prob, model, design, observation_site=observation_site)
    y = outer[observation_site]
    ll_outer = jax.vmap(log_prob)({n: outer[n] for n in latents}, y)  # [N]

    def log_marginal(y_n):
        # vmap over the pool with y_n fixed: whatever depends on theta only (the model's mean
        # signal, noise scale, ...) is batched over M alone, and the outer map over y reuses
        # it, so the N x M table costs about the likelihood's arithmetic.
        return logsumexp(jax.vmap(lambda t: log_prob(t, y_n))(inner)) - math.log(num_inner)

    terms = ll_outer - jax.lax.map(log_marginal, y,
                                   batch_size=_chunk_size(num_outer, num_inner))
    eig = jnp.mean(terms)
    stderr = jnp.std(terms, ddof=1) / math.sqrt(num_outer) if num_outer > 1 else jnp.inf
    return EIGResult(eig, jnp.asarray(stderr, eig.dtype), jnp.zeros_like(eig))


def nmc_eig(key: PRNGKey, model, design, num_outer: int, num_inner: int,
            observation_site: str = "obs") -> EIGResult:
    """Nested Monte Carlo EIG (nats) of a design, for any numpyro model.

    ``EIG ~ 1/N sum_n [log p(y_n | theta_n, d) - log (1/M) sum_m p(y_n | theta'_m, d)]`` with
    ``(theta_n, y_n)`` drawn from the prior predictive and ``theta'_m`` ``M`` further prior
    draws (Rainforth et al. 2018, "On nesting Monte Carlo estimators"). Sampling uses
    ``numpyro.infer.Predictive``; the likelihood of the observation site is read from the model
    with ``numpyro.handlers`` (``substitute`` the latents, ``condition`` the observation,
    ``trace``), so masks and scales in the model apply.

    One pool of inner draws serves every outer sample (as in pyro's ``nmc_eig``, which reuses
    its ``M`` inner draws for all ``N`` outer ones): ``N + M`` prior draws instead of
    ``N (M + 1)``, and the ``N x M`` likelihood table is one batched computation in which
    whatever depends on ``theta'_m`` alone is computed once per draw. The pool makes the outer
    terms dependent, but its first-order effect on their average vanishes
    (``E_y[p(y | theta') / p(y)] = 1`` for every ``theta'``), leaving ``O(1/(N M))`` on top of
    the outer variance: ``stderr``, the sample standard deviation of the terms over
    ``sqrt(N)``, stays the standard error (on the linear-Gaussian case of the tests, the spread
    of 40 estimates at ``N = 6500``, ``M = 1995`` was 0.0152 against a mean ``stderr`` of
    0.0147, and of 100 at ``N = 1000``, ``M = 200`` 0.042 against 0.039).

    Bias: the inner log-mean is biased low by Jensen's inequality, so the estimate is biased
    *high*, by ``E_y[Var_theta p(y | theta) / (2 M p(y)^2)] + O(1/M^2)``, i.e. ``O(1/M)``; the
    returned ``stderr`` (of the outer average, ``O(1/sqrt(N))``) does not include it. Balance
    the two with ``M`` of order ``sqrt(N)`` or more; for an unbiased estimate of a particle
    belief's EIG use :func:`expected_information_gain`.

    Cost: ``N M`` likelihood evaluations in blocks of about ``2^18``, one cached jitted
    function (compiled once per model, sizes and design shape; the model's sites are read at
    compile time); it may be called under the user's own ``jit``.

    Args:
        key: PRNG key.
        model: a numpyro model function called as ``model(design)``: it samples the latent
            sites from their prior and the observation site (``y=None`` by default), e.g.
            ``scenario.numpyro_model`` with ``design = xy [K, 2]``. A module-level function,
            a ``functools.partial`` of hashable arguments, or a method of an equinox Module;
            each distinct one is compiled once.
        design: the design, passed to ``model`` as its first argument (array or pytree).
        num_outer: ``N``, outer prior-predictive samples (> 0).
        num_inner: ``M``, inner prior samples, shared by the outer samples (> 0).
        observation_site: name of the observed sample site.

    Returns:
        An :class:`EIGResult` of scalars ``(eig, stderr, 0)``.
    """
    num_outer = check_positive_int("num_outer", num_outer)
    num_inner = check_positive_int("num_inner", num_inner)
    if not callable(model):
        raise TypeError(f"`model` must be a numpyro model function, got {type(model).__name__}")
    if not isinstance(observation_site, str):
        raise TypeError(f"`observation_site` must be a site name, got {observation_site!r}")
    # An equinox Module (including a bound method such as ``scenario.numpyro_model``) is traced
    # as a pytree, its static structure keying the compilation cache; a method of one is split
    # into the module and its plain function; anything else must be hashable (static).
    if isinstance(model, eqx.Module):
        owner, func = model, None
    elif isinstance(model, MethodType) and isinstance(model.__self__, eqx.Module):
        owner, func = model.__self__, model.__func__
    else:
        owner, func = None, model
        try:
            hash(func)
        except TypeError as err:
            raise TypeError("`model` must be hashable: a function, a functools.partial of "
                            "hashable arguments, or an equinox Module or method of one") from err
    return _nmc(key, owner, design, func, num_outer, num_inner, observation_site)


def linear_gaussian_eig(prior_cov: ArrayLike, design: ArrayLike, noise_cov: ArrayLike) -> Array:
    """EIG (nats) of ``y = D theta + eps``, ``theta ~ N(., prior_cov)``, ``eps ~ N(0, noise_cov)``.

    ``0.5 log det(I + noise_cov^-1 D prior_cov D^T)``, computed as the difference of the
    entropies of ``y`` and of the noise, ``H[N(0, noise_cov + D prior_cov D^T)] -
    H[N(0, noise_cov)]`` (numpyro's ``MultivariateNormal``, in a cached jitted function).

    Args:
        prior_cov: prior covariance ``[P, P]``.
        design: design matrix ``[K, P]`` (a single row ``[P]`` is ``[1, P]``); leading batch
            axes ``[..., K, P]`` give a batch of EIGs.
        noise_cov: noise covariance: a scalar variance (``sigma^2 I``), variances ``[K]``, or a
            matrix ``[K, K]``.

    Returns:
        The EIG, shape ``design.shape[:-2]``.

    Example:
        >>> import jax.numpy as jnp
        >>> round(float(linear_gaussian_eig(jnp.eye(1), jnp.ones((1, 1)), 1.0)), 6)  # 0.5 log 2
        0.346574
    """
    prior_cov = check_cov("prior_cov", prior_cov)
    design = as_float_array("design", design)
    if jnp.ndim(design) == 1:
        design = design[None, :]
    if jnp.ndim(design) < 2 or design.shape[-1] != prior_cov.shape[-1] or design.shape[-2] == 0:
        raise ValueError(f"`design` must be [K, {prior_cov.shape[-1]}] (rows matching "
                         f"`prior_cov`), got shape {jnp.shape(design)}")
    check_finite("design", design)
    num_rows = design.shape[-2]
    noise = as_float_array("noise_cov", noise_cov)
    if jnp.ndim(noise) == 0:
        noise = noise * jnp.eye(num_rows, dtype=noise.dtype)
    elif jnp.ndim(noise) == 1:
        if noise.shape[0] != num_rows:
            raise ValueError(f"`noise_cov` variances must have shape [{num_rows}], got "
                             f"{noise.shape}")
        noise = jnp.diag(noise)
    if noise.shape[-2:] != (num_rows, num_rows):
        raise ValueError(f"`noise_cov` must be a scalar, [{num_rows}] or [{num_rows}, "
                         f"{num_rows}], got shape {jnp.shape(noise_cov)}")
    noise = check_cov("noise_cov", noise)
    return _linear_gaussian_eig(prior_cov, design, noise)


@jax.jit
def _linear_gaussian_eig(prior_cov: Array, design: Array, noise: Array) -> Array:
    marginal = noise + design @ prior_cov @ jnp.swapaxes(design, -1, -2)
    return (dist.MultivariateNormal(covariance_matrix=marginal).entropy()
            - dist.MultivariateNormal(covariance_matrix=noise).entropy())
