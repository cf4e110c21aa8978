"""NUTS on a scenario's numpyro model: the reference posterior for the particle filter."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from numpyro.infer import MCMC, NUTS

from infomarl._validation import check_positive_int
from infomarl.inference.belief import ParticleBelief
from infomarl.inference.diagnostics import to_inference_data
from infomarl.plumes.source import PARAM_NAMES, Scenario
from infomarl.types import ArrayLike, PRNGKey

__all__ = ["nuts"]


def nuts(key: PRNGKey, scenario: Scenario, xy: ArrayLike, y: ArrayLike, num_samples: int = 1000,
         num_warmup: int = 500, num_chains: int = 1, *, target_accept_prob: float = 0.8,
         chain_method: str = "vectorized", progress_bar: bool = False, **nuts_kwargs):
    """Sample the posterior of the source given measurements with numpyro's NUTS.

    Args:
        key: PRNG key.
        scenario: the ``Scenario``; its ``numpyro_model(xy, y)`` is sampled.
        xy: measurement positions ``[M, 2]`` (m).
        y: measurements ``[M]``.
        num_samples: draws kept per chain.
        num_warmup: adaptation steps per chain.
        num_chains: number of chains (``chain_method`` ``"vectorized"`` runs them in one
            program on one device; ``"parallel"`` across devices).
        target_accept_prob: NUTS step-size adaptation target.
        progress_bar: show numpyro's progress bar.
        **nuts_kwargs: passed to ``numpyro.infer.NUTS``.

    Returns:
        ``(belief, idata)``: an equally weighted ``ParticleBelief`` of all
        ``num_chains * num_samples`` draws, and the arviz data (with sampler statistics).
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    xy, y = scenario.check_inputs(xy, y)
    num_samples = check_positive_int("num_samples", num_samples)
    num_warmup = check_positive_int("num_warmup", num_warmup)
    num_chains = check_positive_int("num_chains", num_chains)
    kernel = NUTS(scenario.numpyro_model, target_accept_prob=target_accept_prob, **nuts_kwargs)
    mcmc = MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                chain_method=chain_method, progress_bar=progress_bar)
    if jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)  # numpyro still expects raw uint32 keys
    mcmc.run(key, xy, y)
    samples = mcmc.get_samples()
    belief = ParticleBelief.from_samples({n: samples[n] for n in PARAM_NAMES})
    return belief, to_inference_data(mcmc)
