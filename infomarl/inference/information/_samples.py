"""Sample-set inputs of the information measures: beliefs, arrays, weighted pairs, covariances.

Sample-set inputs may be a :class:`~infomarl.inference.belief.ParticleBelief`, an array
``[N, d]`` of equally weighted samples, or a pair ``(samples [N, d], log_weights [N])``; every
estimator turns them into ``(x [N, d], normalized log_w [N])`` here, with the eager checks of
the public boundary (``equinox.error_if`` under ``jit``).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from infomarl._validation import as_float_array, check_finite, check_positive_int, is_concrete
from infomarl.inference.belief import ParticleBelief
from infomarl.types import Array

__all__: list[str] = []


def check_log_weights(name: str, log_w: Array) -> Array:
    """Refuse NaN, +inf or all ``-inf`` log-weights (eagerly, or with ``error_if`` in jit)."""
    if is_concrete(log_w):
        lw = np.asarray(log_w)
        if np.any(np.isnan(lw)) or np.any(lw == np.inf) or not np.any(np.isfinite(lw)):
            raise ValueError(
                f"`{name}` must have log-weights that are finite or -inf with at least one "
                "finite entry (got NaN, +inf, or all -inf)")
        return log_w
    bad = jnp.any(jnp.isnan(log_w)) | jnp.any(log_w == jnp.inf) | ~jnp.any(jnp.isfinite(log_w))
    return eqx.error_if(log_w, bad, f"`{name}` has NaN, +inf or all -inf log-weights")


def normalize(log_w: Array) -> Array:
    return log_w - logsumexp(log_w)


def check_belief(name: str, belief) -> ParticleBelief:
    if not isinstance(belief, ParticleBelief):
        raise TypeError(f"`{name}` must be a ParticleBelief, got {type(belief).__name__}")
    if jnp.ndim(belief.log_weights) != 1:
        raise ValueError(
            f"`{name}` must be a single belief with log_weights [N], got shape "
            f"{jnp.shape(belief.log_weights)} (vmap over stacked beliefs)")
    if belief.num_particles == 0:
        raise ValueError(f"`{name}` must hold at least one particle")
    return belief


def as_samples(name: str, obj) -> tuple[Array, Array, tuple]:
    """``(x [N, d], normalized log_w [N], identity leaves)`` of a sample-set input."""
    if isinstance(obj, ParticleBelief):
        check_belief(name, obj)
        x = obj.array()
        log_w = check_log_weights(name, obj.log_weights)
        leaves = tuple(obj.particles)
    else:
        if isinstance(obj, tuple) and len(obj) == 2:
            samples, log_w = obj
        else:
            samples, log_w = obj, None
        x = as_float_array(name, samples)
        if jnp.ndim(x) == 1:
            x = x[:, None]
        if jnp.ndim(x) != 2:
            raise ValueError(
                f"`{name}` must be samples [N, d] (or a ParticleBelief), got shape {jnp.shape(x)}")
        if x.shape[0] == 0:
            raise ValueError(f"`{name}` must hold at least one sample")
        check_finite(name, x)
        if log_w is None:
            log_w = jnp.zeros(x.shape[0], x.dtype)
        else:
            log_w = as_float_array(f"{name} log_weights", log_w)
            if jnp.shape(log_w) != x.shape[:1]:
                raise ValueError(f"`{name}` log_weights must have shape {x.shape[:1]}, got "
                                 f"{jnp.shape(log_w)}")
            log_w = check_log_weights(name, log_w)
        leaves = (x,)
    return x, normalize(log_w), leaves


def same_support(leaves_p: tuple, leaves_q: tuple) -> bool | None:
    """True/False when decidable (identical objects or concrete values), None when traced."""
    if len(leaves_p) != len(leaves_q):
        return False
    if any(jnp.shape(a) != jnp.shape(b) for a, b in zip(leaves_p, leaves_q, strict=True)):
        return False
    if all(a is b for a, b in zip(leaves_p, leaves_q, strict=True)):
        return True
    if is_concrete(leaves_p, leaves_q):
        return all(np.array_equal(np.asarray(a), np.asarray(b))
                   for a, b in zip(leaves_p, leaves_q, strict=True))
    return None


def check_k(k, n: int, name: str = "k", what: str = "samples") -> int:
    k = check_positive_int(name, k)
    if k >= n:
        raise ValueError(f"`{name}` = {k} must be smaller than the number of {what} ({n})")
    return k


def check_method(method, allowed: tuple[str, ...]) -> str:
    if method not in allowed:
        raise ValueError(f"`method` must be one of {allowed}, got {method!r}")
    return method


def weighted_moments(x: Array, log_w: Array) -> tuple[Array, Array]:
    w = jnp.exp(log_w)
    mean = w @ x
    c = x - mean
    return mean, jnp.einsum("n,nd,ne->de", w, c, c)


def regularized(cov: Array) -> Array:
    """``cov + (1e-6 mean variance + tiny) I``: a sample set degenerate along a direction (a
    fixed ``log_rate``, one repeated particle) still has a finite Gaussian summary."""
    d = cov.shape[-1]
    tiny = jnp.finfo(cov.dtype).tiny ** 0.5
    return cov + (1e-6 * jnp.trace(cov) / d + tiny) * jnp.eye(d, dtype=cov.dtype)


def check_cov(name: str, cov) -> Array:
    cov = as_float_array(name, cov)
    if jnp.ndim(cov) < 2 or cov.shape[-1] != cov.shape[-2] or cov.shape[-1] == 0:
        raise ValueError(f"`{name}` must be a square matrix [..., d, d], got shape "
                         f"{jnp.shape(cov)}")
    if is_concrete(cov):
        check_finite(name, cov)
        cholesky_or_raise(name, cov)
    return cov


def cholesky_or_raise(name: str, cov) -> None:
    try:
        np.linalg.cholesky(np.asarray(cov, np.float64))
    except np.linalg.LinAlgError as err:
        raise ValueError(f"`{name}` must be symmetric positive definite") from err
