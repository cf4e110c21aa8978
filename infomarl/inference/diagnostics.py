"""ArviZ interop: beliefs and samples as arviz data, and summaries.

ArviZ 0.x returns ``InferenceData``; ArviZ 1.x returns a ``xarray.DataTree``. Both are kept
behind the few functions here so the rest of infomarl does not care which is installed.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from infomarl.inference.belief import ParticleBelief
from infomarl.plumes.source import PARAM_NAMES, SourceParams
from infomarl.tree import take
from infomarl.types import PRNGKey

__all__ = ["to_inference_data", "summary", "rhat", "ess", "ARVIZ_MAJOR"]

def _az():
    """arviz, imported where it is used (``import infomarl`` does not import it)."""
    import arviz

    return arviz


#: Major version of the installed arviz (0: InferenceData, 1: DataTree).
ARVIZ_MAJOR = int(importlib.metadata.version("arviz").split(".")[0])


def _from_posterior_dict(posterior: Mapping[str, np.ndarray], sample_stats=None):
    az = _az()
    if ARVIZ_MAJOR >= 1:
        groups = {"posterior": dict(posterior)}
        if sample_stats:
            groups["sample_stats"] = dict(sample_stats)
        return az.from_dict(groups)
    return az.from_dict(posterior=dict(posterior), sample_stats=sample_stats or None)


def to_inference_data(data, key: PRNGKey | None = None):
    """Convert a belief or samples to arviz data (``InferenceData`` or ``DataTree``).

    Args:
        data: a ``ParticleBelief`` (weighted particles are first resampled to equal weight,
            systematically: with ``key`` if given, else with the deterministic offset 1/2),
            a ``SourceParams`` or mapping of arrays shaped ``[chains, draws]`` or ``[draws]``,
            or a ``numpyro.infer.MCMC`` object (converted with ``arviz.from_numpyro``).
        key: optional PRNG key for resampling a weighted belief.

    Returns:
        arviz data with a ``posterior`` group holding ``x``, ``y``, ``log_rate``; a weighted
        belief also gets ``sample_stats.ess_weights`` (the importance ESS).
    """
    if hasattr(data, "get_samples") and hasattr(data, "run"):
        return _az().from_numpyro(data)
    stats = None
    if isinstance(data, ParticleBelief):
        w = np.asarray(data.weights())
        n = w.shape[-1]
        if not np.allclose(w, 1.0 / n, rtol=1e-4, atol=0):
            if key is not None:
                data = data.resample(key, "systematic")
            else:
                idx = np.searchsorted(np.cumsum(w), (np.arange(n) + 0.5) / n)
                idx = np.minimum(idx, n - 1)
                data = ParticleBelief(take(data.particles, idx),
                                      jnp.full((n,), -np.log(n)))
            stats = {"ess_weights": np.full((1, n), float(1.0 / np.sum(w**2)))}
        samples = {name: np.asarray(v)[None, :] for name, v in
                   zip(PARAM_NAMES, data.particles, strict=True)}
    elif isinstance(data, SourceParams):
        samples = dict(zip(PARAM_NAMES, (np.asarray(v) for v in data), strict=True))
    elif isinstance(data, Mapping):
        samples = {k: np.asarray(v) for k, v in data.items()}
    else:
        raise TypeError(
            "`data` must be a ParticleBelief, SourceParams, mapping of samples or numpyro MCMC, "
            f"got {type(data).__name__}")
    samples = {k: (v[None, :] if v.ndim == 1 else v) for k, v in samples.items()}
    return _from_posterior_dict(samples, stats)


def _as_data(data):
    az = _az()
    is_az = isinstance(data, az.InferenceData) if hasattr(az, "InferenceData") else False
    if is_az or type(data).__name__ == "DataTree":
        return data
    return to_inference_data(data)


def summary(data, **kwargs):
    """``arviz.summary`` of a belief, samples or arviz data (a pandas DataFrame)."""
    return _az().summary(_as_data(data), **kwargs)


def _per_variable(result) -> dict[str, float]:
    if hasattr(result, "children") and "posterior" in getattr(result, "children", {}):
        result = result["posterior"]
    out = {}
    for name in PARAM_NAMES:
        if name in result:
            out[name] = float(np.asarray(result[name].values if hasattr(result[name], "values")
                                         else result[name]))
    return out


def rhat(data) -> dict[str, float]:
    """Split-R-hat per source parameter (needs several chains to be meaningful)."""
    return _per_variable(_az().rhat(_as_data(data)))


def ess(data) -> dict[str, float]:
    """Bulk effective sample size per source parameter."""
    return _per_variable(_az().ess(_as_data(data)))
