"""ArviZ interop: beliefs and samples as arviz data, and summaries; the calibration of a
coarsened likelihood (:func:`coarsening_weight`).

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

__all__ = ["to_inference_data", "summary", "rhat", "ess", "coarsening_weight", "ARVIZ_MAJOR"]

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


def coarsening_weight(errors, covariances, *, current: float = 1.0,
                      statistic: str = "median") -> float:
    """The likelihood power that makes posteriors calibrated on releases with a known source.

    On ``R`` calibration releases (tracer trials, or simulations of the site) the posterior
    of each has mean ``m_r`` and covariance ``S_r`` over ``d`` coordinates, and
    ``e_r = m_r - truth_r``. For a calibrated Gaussian posterior the squared Mahalanobis
    errors ``z_r^2 = e_r^T S_r^-1 e_r`` follow a chi-square with ``d`` degrees of freedom; a
    posterior whose likelihood overcounts the data (correlated readings, a plume model that
    is wrong) has ``z^2`` far larger. Raising the likelihood to a power ``w`` scales the
    posterior covariance by about ``1 / w``, so the calibrated power is::

        w = current * q_d / stat(z^2)      (clipped to (0, 1])

    with ``stat`` the median (``q_d`` the chi-square median; robust to a release whose
    posterior is far off, the default) or the mean (``q_d = d``). ``current`` is the power
    the posteriors were computed with, so the estimate can be iterated: run at the returned
    ``w`` and call again with ``current=w``. On data from the model itself ``z^2`` is
    chi-square and the weight comes out near 1 (clipped at 1: the power never sharpens).
    Use it with :class:`~infomarl.plumes.CoarsenedSensor`.

    Args:
        errors: ``[R, d]`` posterior means less the true values (any units, the
            covariances' square roots).
        covariances: ``[R, d, d]`` posterior covariances (positive definite).
        current: the likelihood power of these posteriors, in ``(0, 1]``.
        statistic: ``"median"`` (default) or ``"mean"``.

    Returns:
        The weight, a float in ``(0, 1]``.

    Raises:
        ValueError: shapes that do not match, fewer than 2 releases, non-finite values, a
            covariance that is not positive definite, ``current`` outside ``(0, 1]`` or an
            unknown ``statistic``.
    """
    from scipy import stats

    e = np.asarray(errors, np.float64)
    cov = np.asarray(covariances, np.float64)
    if e.ndim != 2 or cov.shape != (e.shape[0], e.shape[1], e.shape[1]):
        raise ValueError(f"`errors` must be [R, d] and `covariances` [R, d, d], got "
                         f"{e.shape} and {cov.shape}")
    if e.shape[0] < 2:
        raise ValueError(f"`errors` needs at least 2 releases, got {e.shape[0]}")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(cov))):
        raise ValueError("`errors` and `covariances` must be finite")
    if not (isinstance(current, int | float) and 0 < current <= 1):
        raise ValueError(f"`current` must be in (0, 1], got {current!r}")
    if statistic not in ("median", "mean"):
        raise ValueError(f"unknown `statistic` {statistic!r}; choose from ('median', 'mean')")
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ValueError("`covariances` must be positive definite") from None
    white = np.linalg.solve(chol, e[..., None])[..., 0]
    z2 = np.sum(white**2, axis=-1)
    d = e.shape[1]
    if statistic == "median":
        ratio = stats.chi2.median(d) / max(float(np.median(z2)), 1e-300)
    else:
        ratio = d / max(float(np.mean(z2)), 1e-300)
    return float(min(1.0, current * ratio))
