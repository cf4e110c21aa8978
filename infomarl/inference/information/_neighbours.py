"""Nearest-neighbour and kernel-density estimators of entropy and KL on weighted samples.

Blocked (static shapes, ``_CHUNK`` query rows at a time) ``O(N^2)`` searches in coordinates
whitened by the weighted covariance; duplicates left by resampling are weighted atoms.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
from jax.scipy.special import digamma, logsumexp

from infomarl.inference.information._samples import weighted_moments
from infomarl.types import Array

__all__: list[str] = []

_LOG_2PI = math.log(2.0 * math.pi)
# Query rows per vectorised block of the O(N^2) neighbour searches: bounds the working set to
# ``_CHUNK x N`` distances (5 MB at N = 5000 in float32).
_CHUNK = 256


def _whitener(x: Array, log_w: Array) -> tuple[Array, Array, Array]:
    """``(mean, L, log|det L|)`` with ``L L^T`` the (slightly regularised) weighted covariance.

    ``z = L^-1 (x - mean)`` is an exactly invertible affine map, whatever the regulariser, so
    ``H(x) = H(z) + log|det L|`` and KL divergences are unchanged by it.
    """
    mean, cov = weighted_moments(x, log_w)
    d = x.shape[-1]
    scale = jnp.trace(cov) / d
    tiny = jnp.finfo(x.dtype).tiny ** 0.5
    reg = cov + (1e-6 * scale + tiny) * jnp.eye(d, dtype=x.dtype)
    chol = jnp.linalg.cholesky(reg)
    ok = jnp.all(jnp.isfinite(chol))
    chol = jnp.where(ok, chol, jnp.diag(jnp.sqrt(jnp.diagonal(reg))))
    return mean, chol, jnp.sum(jnp.log(jnp.diagonal(chol)))


def _whiten(x: Array, mean: Array, chol: Array) -> Array:
    return jax.scipy.linalg.solve_triangular(chol, (x - mean).T, lower=True).T


def _log_unit_ball(d: int) -> float:
    return 0.5 * d * math.log(math.pi) - math.lgamma(0.5 * d + 1.0)


def _atoms(x: Array, log_w: Array) -> tuple[Array, Array]:
    """Collapse exact duplicates (left by resampling) into weighted atoms.

    Returns ``keep [N]`` (True at the first copy of each distinct point) and the log of the
    atom weights ``[N]`` (the summed weight of its copies at the first copy, ``-inf`` at the
    others), so a resampled belief is estimated as the weighted belief it stands for.
    """
    idx = jnp.arange(x.shape[0])
    w = jnp.exp(log_w)

    def one(args):
        xi, i = args
        same = jnp.all(x == xi, axis=-1)
        return jnp.argmax(same) == i, jnp.sum(jnp.where(same, w, 0.0))

    keep, atom_w = jax.lax.map(one, (x, idx), batch_size=_CHUNK)
    return keep, jnp.where(keep, jnp.log(atom_w), -jnp.inf)


def _kth_smallest(d: Array, k: int) -> Array:
    """The ``k``-th smallest *distinct* value of ``d`` (``[..., N]``), by ``k`` masked minima.

    Far faster than ``lax.top_k`` on the CPU (which sorts) for the small ``k`` used here.
    """
    m = jnp.full(d.shape[:-1], -jnp.inf, d.dtype)
    for _ in range(k):
        m = jnp.min(jnp.where(d > m[..., None], d, jnp.inf), axis=-1)
    return m


def _knn_stats(queries: Array, points: Array, keep: Array, log_w_atoms: Array, k: int):
    """For each query: the radius of the ball holding its ``k`` nearest atoms among
    ``points[keep]``, the weight of the atoms in that closed ball, and the weight of an atom
    *coincident* with the query (distance exactly 0, excluded from the search).

    Returns three arrays of shape ``[Nq]``. (Atoms tied at the k-th distance are all inside
    the ball, so the mass is that of a ball, as the density estimate needs.)
    """
    w = jnp.exp(log_w_atoms)

    def one(q):
        d2 = jnp.sum((points - q) ** 2, axis=-1)
        tie = (d2 == 0.0) & keep
        d2 = jnp.where(tie | ~keep, jnp.inf, d2)
        r2 = _kth_smallest(d2, k)
        return (jnp.sqrt(r2), jnp.sum(jnp.where(d2 <= r2, w, 0.0)),
                jnp.sum(jnp.where(tie, w, 0.0)))

    return jax.lax.map(one, queries, batch_size=_CHUNK)


@partial(jax.jit, static_argnames=("k",))
def knn_entropy(x: Array, log_w: Array, k: int) -> Array:
    n, d = x.shape
    mean, chol, log_det = _whitener(x, log_w)
    z = _whiten(x, mean, chol)
    keep, log_atoms = _atoms(z, log_w)
    rho, mass, atom = _knn_stats(z, z, keep, log_atoms, k)
    log_density = jnp.log(mass) - jnp.log1p(-atom) - d * jnp.log(rho) - _log_unit_ball(d)
    # Weighted balloon estimate with the Kozachenko-Leonenko bias correction; with equal
    # weights and no ties this is exactly psi(N) - psi(k) + log V_d + d/N sum_i log rho_i.
    correction = (math.log(k) - digamma(jnp.asarray(k, x.dtype))
                  + digamma(jnp.asarray(n, x.dtype)) - math.log(max(n - 1, 1)))
    w = jnp.exp(log_w)
    h = -jnp.sum(jnp.where(w > 0, w * log_density, 0.0)) + correction
    return h + log_det


@jax.jit
def kde_entropy(x: Array, log_w: Array) -> Array:
    d = x.shape[-1]
    mean, chol, log_det = _whitener(x, log_w)
    z = _whiten(x, mean, chol)
    keep, log_atoms = _atoms(z, log_w)
    ess = jnp.exp(-logsumexp(2.0 * log_w))
    h = ess ** (-1.0 / (d + 4.0))  # Scott's rule, with the effective sample size

    def one(zi):
        d2 = jnp.sum((z - zi) ** 2, axis=-1)
        own = (d2 == 0.0) & keep
        lk = log_atoms - 0.5 * d2 / h**2 - d * jnp.log(h) - 0.5 * d * _LOG_2PI
        lk = jnp.where(own, -jnp.inf, lk)  # leave the query's own atom out
        return logsumexp(lk), jnp.sum(jnp.where(own, jnp.exp(log_atoms), 0.0))

    log_sum, atom = jax.lax.map(one, z, batch_size=_CHUNK)
    log_density = log_sum - jnp.log1p(-atom)  # renormalise the leave-one-out mixture
    w = jnp.exp(log_w)
    return -jnp.sum(jnp.where(w > 0, w * log_density, 0.0)) + log_det


@partial(jax.jit, static_argnames=("k",))
def knn_kl(x: Array, log_wx: Array, y: Array, log_wy: Array, k: int) -> Array:
    d = x.shape[-1]
    mean, chol, _ = _whitener(x, log_wx)  # one affine map for both sets: KL is invariant
    zx, zy = _whiten(x, mean, chol), _whiten(y, mean, chol)
    keep_x, atoms_x = _atoms(zx, log_wx)
    keep_y, atoms_y = _atoms(zy, log_wy)
    rho, mass_p, atom_p = _knn_stats(zx, zx, keep_x, atoms_x, k)
    nu, mass_q, atom_q = _knn_stats(zx, zy, keep_y, atoms_y, k)
    log_p = jnp.log(mass_p) - jnp.log1p(-atom_p) - d * jnp.log(rho)
    log_q = jnp.log(mass_q) - jnp.log1p(-atom_q) - d * jnp.log(nu)
    w = jnp.exp(log_wx)
    return jnp.sum(jnp.where(w > 0, w * (log_p - log_q), 0.0))
