"""NUTS on a scenario's numpyro model: the reference posterior for the particle filter."""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from numpyro.diagnostics import effective_sample_size, split_gelman_rubin
from numpyro.infer import MCMC, NUTS

from infomarl._validation import check_positive_int
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes.source import PARAM_NAMES, Scenario
from infomarl.types import ArrayLike, PRNGKey

__all__ = ["nuts", "NutsResult", "NutsDiagnostics", "NutsDiagnosticsWarning",
           "MAX_DIVERGENT_FRACTION", "MAX_RHAT", "NUTS_INITS", "FILTER_INIT_PARTICLES"]

#: A run with more divergent transitions than this fraction is flagged (and warned about).
MAX_DIVERGENT_FRACTION = 0.01
#: A run with a split-R-hat above this (any parameter) is flagged (and warned about).
MAX_RHAT = 1.01
#: Named ways :func:`nuts` starts its chains (``init=``), besides a ``ParticleBelief``.
NUTS_INITS = ("filter", "prior")
#: Particles of the filter run that ``init="filter"`` starts the chains from.
FILTER_INIT_PARTICLES = 4000


class NutsDiagnosticsWarning(RuntimeWarning):
    """A NUTS run whose diagnostics failed (divergences or R-hat beyond the thresholds)."""


class NutsDiagnostics(NamedTuple):
    """Convergence diagnostics of one :func:`nuts` run.

    Attributes:
        num_divergent: divergent transitions among the kept draws (all chains).
        divergent_fraction: ``num_divergent / (num_chains * num_samples)``.
        rhat: split-R-hat per parameter (``x``, ``y``, ``log_rate``); with one chain it is
            computed over the chain's two halves.
        ess: bulk effective sample size per parameter (all chains together).
        ok: ``divergent_fraction <= MAX_DIVERGENT_FRACTION`` and every R-hat ``<= MAX_RHAT``.
        message: what failed (empty when ``ok``).
    """

    num_divergent: int
    divergent_fraction: float
    rhat: dict
    ess: dict
    ok: bool
    message: str


class NutsResult(tuple):
    """``(belief, idata)``, as before, plus ``.diagnostics`` (a :class:`NutsDiagnostics`).

    Unpacks as ``belief, idata = nuts(...)``; ``result.belief``, ``result.idata`` and
    ``result.diagnostics`` name the parts.
    """

    def __new__(cls, belief: ParticleBelief, idata, diagnostics: NutsDiagnostics):
        self = super().__new__(cls, (belief, idata))
        self.diagnostics = diagnostics
        return self

    @property
    def belief(self) -> ParticleBelief:
        return self[0]

    @property
    def idata(self):
        return self[1]


def _diagnose(samples: dict, diverging: np.ndarray) -> NutsDiagnostics:
    """Diagnostics from grouped samples ``{name: [chains, draws]}`` and ``diverging``."""
    num_div = int(np.sum(diverging))
    frac = num_div / max(diverging.size, 1)
    rhat, ess = {}, {}
    for name in PARAM_NAMES:
        v = np.asarray(samples[name], np.float64)
        if v.shape[0] == 1:  # one chain: compare its halves
            half = v.shape[1] // 2
            v = np.stack([v[0, :half], v[0, half:2 * half]])
        rhat[name] = float(split_gelman_rubin(v))
        ess[name] = float(effective_sample_size(np.asarray(samples[name], np.float64)))
    problems = []
    if frac > MAX_DIVERGENT_FRACTION:
        problems.append(f"{num_div} divergent transitions ({100 * frac:.1f} % > "
                        f"{100 * MAX_DIVERGENT_FRACTION:.0f} %)")
    bad = {k: round(v, 3) for k, v in rhat.items() if not v <= MAX_RHAT}
    if bad:
        problems.append(f"split-R-hat {bad} > {MAX_RHAT}")
    return NutsDiagnostics(num_div, frac, rhat, ess, not problems, "; ".join(problems))


def _unconstrained_inits(scenario: Scenario, belief: ParticleBelief, key, num_chains: int):
    """``num_chains`` draws of ``belief`` as numpyro's unconstrained initial parameters."""
    draws = belief.resample(key, "multinomial", num_chains).particles
    out = {}
    for name, d, v in zip(PARAM_NAMES, scenario.prior.distributions(), draws, strict=True):
        v = jnp.asarray(v)
        if name in ("x", "y"):  # keep strictly inside the box (logit finite)
            lo, hi = d.low, d.high
            eps = 1e-4 * (hi - lo)
            v = jnp.clip(v, lo + eps, hi - eps)
        out[name] = dist.biject_to(d.support).inv(v)
    if num_chains == 1:
        out = {k: v[0] for k, v in out.items()}
    return out


def nuts(key: PRNGKey, scenario: Scenario, xy: ArrayLike, y: ArrayLike, num_samples: int = 1000,
         num_warmup: int = 500, num_chains: int = 4, *, target_accept_prob: float = 0.99,
         dense_mass: bool = True, init: ParticleBelief | str = "filter",
         chain_method: str = "vectorized", progress_bar: bool = False,
         warn: bool = True, **nuts_kwargs) -> NutsResult:
    """Sample the posterior of the source given measurements with numpyro's NUTS.

    Defaults chosen for a reference posterior of a plume (whose likelihood has a sharp edge
    where a sensor crosses from upwind to downwind of the source, and plateaus where no plume
    reaches any sensor): a dense mass matrix (the position and rate are strongly correlated),
    ``target_accept_prob=0.99`` (small steps near the edge), four chains (a chain that got
    stuck shows in the split-R-hat, which one chain cannot reveal), and chains started inside
    the posterior: at draws of a particle filter run on the same data (``init="filter"``,
    :data:`FILTER_INIT_PARTICLES` particles; or pass a belief you already have). From the
    prior (``init="prior"``, numpyro's uniform initialization) a chain may start on a plateau
    and never find the mode.

    Why these defaults: on a sharp-edged release the former one-chain, 0.9 settings diverged
    often and left ``log_rate`` too narrow, and chains started from the prior could stay on a
    plateau; the measurements against an exact grid posterior are on the benchmarks page
    (``docs/benchmarks.md``, "Particle filter": ``mcmc.nuts``).

    Args:
        key: PRNG key.
        scenario: the ``Scenario``; its ``numpyro_model(xy, y)`` is sampled.
        xy: measurement positions ``[M, 2]`` (m).
        y: measurements ``[M]``.
        num_samples: draws kept per chain.
        num_warmup: adaptation steps per chain.
        num_chains: number of chains (``chain_method`` ``"vectorized"`` runs them in one
            program on one device; ``"parallel"`` across devices).
        target_accept_prob: NUTS step-size adaptation target (0.99; numpyro's own default
            0.8 is for smooth targets).
        dense_mass: adapt a dense (rather than diagonal) mass matrix.
        init: where the chains start: ``"filter"`` (default; a :func:`particle_filter.run
            <infomarl.inference.particle_filter.run>` of :data:`FILTER_INIT_PARTICLES`
            particles over ``xy, y``, one compilation more), ``"prior"`` (numpyro's uniform
            initialization in the unconstrained space) or a ``ParticleBelief``; each chain
            starts at one of the belief's draws.
        progress_bar: show numpyro's progress bar.
        warn: warn (``NutsDiagnosticsWarning``) when the diagnostics fail.
        **nuts_kwargs: passed to ``numpyro.infer.NUTS``.

    Returns:
        A :class:`NutsResult` that unpacks as ``(belief, idata)``: an equally weighted
        ``ParticleBelief`` of all ``num_chains * num_samples`` draws and the arviz data (with
        sampler statistics), plus ``.diagnostics`` — divergences, split-R-hat and ESS, and
        whether they pass ``MAX_DIVERGENT_FRACTION`` / ``MAX_RHAT``. A failing run is returned
        with the failure stated in ``diagnostics.message`` (and warned about), never silently.

    Raises:
        ValueError/TypeError: bad measurements, counts or ``init``.
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    xy, y = scenario.check_inputs(xy, y)
    num_samples = check_positive_int("num_samples", num_samples)
    num_warmup = check_positive_int("num_warmup", num_warmup)
    num_chains = check_positive_int("num_chains", num_chains)
    if not 0.0 < float(target_accept_prob) < 1.0:
        raise ValueError(f"`target_accept_prob` must be in (0, 1), got {target_accept_prob!r}")
    if isinstance(init, str):
        if init not in NUTS_INITS:
            raise ValueError(f"`init` must be a ParticleBelief or one of {NUTS_INITS}, got "
                             f"{init!r}")
    elif not isinstance(init, ParticleBelief):
        raise TypeError(f"`init` must be a ParticleBelief or one of {NUTS_INITS}, got "
                        f"{type(init).__name__}")
    kernel = NUTS(scenario.numpyro_model, target_accept_prob=target_accept_prob,
                  dense_mass=dense_mass, **nuts_kwargs)
    mcmc = MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                chain_method=chain_method, progress_bar=progress_bar)
    if not jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(jnp.asarray(key, jnp.uint32))
    key_init, key_run = jax.random.split(key)
    key_run = jax.random.key_data(key_run)  # numpyro still expects raw uint32 keys
    if isinstance(init, str) and init == "filter":
        from infomarl.inference import particle_filter

        key_init, key_filter_init, key_filter_run = jax.random.split(key_init, 3)
        state = particle_filter.init(key_filter_init, scenario, FILTER_INIT_PARTICLES,
                                     capacity=int(y.shape[0]))
        state, _ = particle_filter.run(key_filter_run, state, scenario, xy, y)
        init = state.belief
    init_params = None if isinstance(init, str) else _unconstrained_inits(
        scenario, init, key_init, num_chains)
    mcmc.run(key_run, xy, y, init_params=init_params, extra_fields=("diverging",))
    samples = mcmc.get_samples()
    grouped = mcmc.get_samples(group_by_chain=True)
    diverging = np.asarray(mcmc.get_extra_fields(group_by_chain=True)["diverging"])
    diagnostics = _diagnose({n: grouped[n] for n in PARAM_NAMES}, diverging)
    if warn and not diagnostics.ok:
        warnings.warn(f"NUTS diagnostics failed: {diagnostics.message}", NutsDiagnosticsWarning,
                      stacklevel=2)
    belief = ParticleBelief.from_samples({n: samples[n] for n in PARAM_NAMES})
    from infomarl.inference.diagnostics import to_inference_data

    return NutsResult(belief, to_inference_data(mcmc), diagnostics)
