"""Information measures on beliefs: entropy, KL divergence, expected information gain, MI.

Everything is in nats and runs under ``jit``/``vmap``. The estimators, by input:

* two weightings of the *same* particles (the usual case after one reweighting step):
  :func:`kl_divergence` is exact, a finite sum over the particles;
* Gaussians, or beliefs summarised by their first two moments: closed forms
  (:func:`gaussian_entropy`, :func:`gaussian_kl`, :func:`linear_gaussian_eig`);
* sample sets of different support (after resample-move, two agents' beliefs, NUTS draws):
  k-nearest-neighbour estimators (Kozachenko & Leonenko 1987; Wang, Kulkarni & Verdu 2009)
  and a Gaussian kernel-density estimator;
* the expected information gain of a candidate measurement (:func:`expected_information_gain`):
  an exact sum over outcomes for discrete sensors, Monte Carlo over outcomes simulated from the
  particles for continuous ones, in one batched jitted call over candidates; and nested Monte
  Carlo (:func:`nmc_eig`) for any numpyro model;
* the mutual information of two agents' sampled actions (:func:`action_mutual_information`):
  plug-in (discrete) or Kraskov-Stoegbauer-Grassberger (continuous).

Sample-set inputs (``p``, ``q``, ``belief`` of :func:`entropy`) may be a
:class:`~infomarl.inference.belief.ParticleBelief`, an array ``[N, d]`` of equally weighted
samples, or a pair ``(samples [N, d], log_weights [N])``.
"""

from __future__ import annotations

import math
from functools import partial
from types import MethodType
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from jax.scipy.special import digamma, gammaln, logsumexp, xlogy
from numpyro import handlers

from infomarl._validation import (
    as_float_array,
    check_finite,
    check_positive_int,
    is_concrete,
)
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes.sensors import GaussianSensor, LogNormalSensor, PoissonSensor, ThresholdSensor
from infomarl.plumes.source import Scenario
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = [
    "EIGResult",
    "POISSON_TAIL_EPS",
    "ENTROPY_METHODS",
    "KL_METHODS",
    "EIG_METHODS",
    "entropy",
    "gaussian_entropy",
    "kl_divergence",
    "gaussian_kl",
    "information_gain",
    "expected_information_gain",
    "nmc_eig",
    "linear_gaussian_eig",
    "action_mutual_information",
]

#: Default truncation of the Poisson outcome sum: counts are summed up to the smallest ``C``
#: with ``P(Y > C | lambda_max) <= POISSON_TAIL_EPS`` (see :func:`expected_information_gain`).
POISSON_TAIL_EPS = 1e-6
ENTROPY_METHODS = ("knn", "kde", "gaussian")
KL_METHODS = ("auto", "exact", "gaussian", "knn")
EIG_METHODS = ("auto", "exact", "mc")

_LOG_2PI = math.log(2.0 * math.pi)
# Query rows per vectorised block of the O(N^2) neighbour searches: bounds the working set to
# ``_CHUNK x N`` distances (5 MB at N = 5000 in float32).
_CHUNK = 256
# Outer samples per vectorised block of nmc_eig.
_NMC_CHUNK = 64


class EIGResult(NamedTuple):
    """An expected-information-gain estimate.

    Attributes:
        eig: the EIG (nats); shape ``[K]`` for ``K`` single candidates, ``[]`` for one joint
            set, ``[B]`` for ``B`` joint sets.
        stderr: its Monte Carlo standard error (nats), same shape; ``0`` for exact sums.
        tail_mass: for exact sums over truncated outcomes (Poisson), the probability under the
            particle mixture of the outcomes left out; ``0`` otherwise. The truncated sum
            under-estimates the EIG by at most ``tail_mass * max_i log(1 / w_i)``.
    """

    eig: Array
    stderr: Array
    tail_mass: Array


# =============================================================================================
# Inputs
# =============================================================================================
def _check_log_weights(name: str, log_w: Array) -> Array:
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


def _normalize(log_w: Array) -> Array:
    return log_w - logsumexp(log_w)


def _check_belief(name: str, belief) -> ParticleBelief:
    if not isinstance(belief, ParticleBelief):
        raise TypeError(f"`{name}` must be a ParticleBelief, got {type(belief).__name__}")
    if jnp.ndim(belief.log_weights) != 1:
        raise ValueError(
            f"`{name}` must be a single belief with log_weights [N], got shape "
            f"{jnp.shape(belief.log_weights)} (vmap over stacked beliefs)")
    if belief.num_particles == 0:
        raise ValueError(f"`{name}` must hold at least one particle")
    return belief


def _as_samples(name: str, obj) -> tuple[Array, Array, tuple]:
    """``(x [N, d], normalized log_w [N], identity leaves)`` of a sample-set input."""
    if isinstance(obj, ParticleBelief):
        _check_belief(name, obj)
        x = obj.array()
        log_w = _check_log_weights(name, obj.log_weights)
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
            log_w = _check_log_weights(name, log_w)
        leaves = (x,)
    return x, _normalize(log_w), leaves


def _same_support(leaves_p: tuple, leaves_q: tuple) -> bool | None:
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


def _check_k(k, n: int, name: str = "k", what: str = "samples") -> int:
    k = check_positive_int(name, k)
    if k >= n:
        raise ValueError(f"`{name}` = {k} must be smaller than the number of {what} ({n})")
    return k


def _check_method(method, allowed: tuple[str, ...]) -> str:
    if method not in allowed:
        raise ValueError(f"`method` must be one of {allowed}, got {method!r}")
    return method


def _weighted_moments(x: Array, log_w: Array) -> tuple[Array, Array]:
    w = jnp.exp(log_w)
    mean = w @ x
    c = x - mean
    return mean, jnp.einsum("n,nd,ne->de", w, c, c)


def _whitener(x: Array, log_w: Array) -> tuple[Array, Array, Array]:
    """``(mean, L, log|det L|)`` with ``L L^T`` the (slightly regularised) weighted covariance.

    ``z = L^-1 (x - mean)`` is an exactly invertible affine map, whatever the regulariser, so
    ``H(x) = H(z) + log|det L|`` and KL divergences are unchanged by it.
    """
    mean, cov = _weighted_moments(x, log_w)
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


# =============================================================================================
# Neighbour searches (blocked; static shapes)
# =============================================================================================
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
def _knn_entropy(x: Array, log_w: Array, k: int) -> Array:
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
def _kde_entropy(x: Array, log_w: Array) -> Array:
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
def _knn_kl(x: Array, log_wx: Array, y: Array, log_wy: Array, k: int) -> Array:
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


# =============================================================================================
# Entropy and KL
# =============================================================================================
def gaussian_entropy(cov: ArrayLike) -> Array:
    """Differential entropy of a Gaussian, ``0.5 * log det(2 pi e cov)`` (nats).

    Args:
        cov: covariance ``[..., d, d]`` (symmetric positive definite).

    Returns:
        Entropy of shape ``cov.shape[:-2]``.

    Example:
        >>> import jax.numpy as jnp
        >>> float(gaussian_entropy(jnp.eye(2)))  # doctest: +ELLIPSIS
        2.837...
    """
    return _gaussian_entropy(_check_cov("cov", cov))


def _gaussian_entropy(cov: Array) -> Array:
    d = cov.shape[-1]
    chol = jnp.linalg.cholesky(cov)
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1)
    return 0.5 * (d * (1.0 + _LOG_2PI) + log_det)


def _regularized(cov: Array) -> Array:
    """``cov + (1e-6 mean variance + tiny) I``: a sample set degenerate along a direction (a
    fixed ``log_rate``, one repeated particle) still has a finite Gaussian summary."""
    d = cov.shape[-1]
    tiny = jnp.finfo(cov.dtype).tiny ** 0.5
    return cov + (1e-6 * jnp.trace(cov) / d + tiny) * jnp.eye(d, dtype=cov.dtype)


def _check_cov(name: str, cov) -> Array:
    cov = as_float_array(name, cov)
    if jnp.ndim(cov) < 2 or cov.shape[-1] != cov.shape[-2] or cov.shape[-1] == 0:
        raise ValueError(f"`{name}` must be a square matrix [..., d, d], got shape "
                         f"{jnp.shape(cov)}")
    if is_concrete(cov):
        check_finite(name, cov)
        _cholesky_or_raise(name, cov)
    return cov


def _cholesky_or_raise(name: str, cov) -> None:
    try:
        np.linalg.cholesky(np.asarray(cov, np.float64))
    except np.linalg.LinAlgError as err:
        raise ValueError(f"`{name}` must be symmetric positive definite") from err


def gaussian_kl(mean_p: ArrayLike, cov_p: ArrayLike, mean_q: ArrayLike,
                cov_q: ArrayLike) -> Array:
    """``D_KL(N(mean_p, cov_p) || N(mean_q, cov_q))`` in closed form (nats).

    ``0.5 [tr(Sq^-1 Sp) + (mq - mp)^T Sq^-1 (mq - mp) - d + log det Sq - log det Sp]``,
    computed with Cholesky solves and clipped at 0 against rounding.

    Args:
        mean_p, mean_q: means ``[..., d]``.
        cov_p, cov_q: covariances ``[..., d, d]`` (symmetric positive definite).

    Returns:
        The divergence, shape of the broadcast batch dimensions.
    """
    mean_p, mean_q = as_float_array("mean_p", mean_p), as_float_array("mean_q", mean_q)
    cov_p, cov_q = _check_cov("cov_p", cov_p), _check_cov("cov_q", cov_q)
    d = cov_p.shape[-1]
    for name, m, c in (("mean_p", mean_p, cov_p), ("mean_q", mean_q, cov_q)):
        if jnp.ndim(m) < 1 or m.shape[-1] != d or c.shape[-1] != d:
            raise ValueError(f"`{name}` must have a trailing axis of size {d} (the covariances' "
                             f"size), got shape {jnp.shape(m)}")
        check_finite(name, m)
    return _gaussian_kl(mean_p, cov_p, mean_q, cov_q)


def _gaussian_kl(mean_p: Array, cov_p: Array, mean_q: Array, cov_q: Array) -> Array:
    d = cov_p.shape[-1]
    chol_p = jnp.linalg.cholesky(cov_p)
    chol_q = jnp.linalg.cholesky(cov_q)
    chol_q_b, chol_p_b = jnp.broadcast_arrays(chol_q, chol_p)
    a = jax.scipy.linalg.solve_triangular(chol_q_b, chol_p_b, lower=True)
    trace = jnp.sum(a**2, axis=(-2, -1))
    diff = jnp.broadcast_to(mean_q - mean_p, chol_q_b.shape[:-1])
    b = jax.scipy.linalg.solve_triangular(chol_q_b, diff[..., None], lower=True)[..., 0]
    maha = jnp.sum(b**2, -1)
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol_q_b, axis1=-2, axis2=-1))
                            - jnp.log(jnp.diagonal(chol_p_b, axis1=-2, axis2=-1)), -1)
    return jnp.maximum(0.5 * (trace + maha - d + log_det), 0.0)


def entropy(belief, method: str = "knn", *, k: int = 3) -> Array:
    """Differential entropy of a belief or sample set (nats).

    Args:
        belief: a ``ParticleBelief`` (``d = 3``: x m, y m, log_rate), samples ``[N, d]``, or
            ``(samples [N, d], log_weights [N])``. Units enter the value: the entropy of
            positions in metres is ``log 1000`` per axis larger than in kilometres.
        method:
            * ``"knn"`` (default): Kozachenko-Leonenko k-nearest-neighbour estimator,
              ``psi(N) - psi(k) + log V_d + d/N sum_i log rho_i`` for equal weights. Weights
              are handled with a *weighted balloon* density at each particle, the mass of its
              ``k`` nearest neighbours over the volume of the ball that holds them, averaged
              under the weights: ``H = -sum_i w_i log p_hat(x_i) + [log k - psi(k)]``
              (the Kozachenko-Leonenko correction); with equal weights this reduces exactly to
              the estimator above. Particles at distance 0 from ``x_i`` (duplicates left by
              resampling) count as one atom: they are excluded from its neighbours and their
              mass from the normalisation. Accuracy falls with the effective sample size.
            * ``"kde"``: leave-one-out resubstitution with a weighted Gaussian kernel density,
              bandwidth by Scott's rule ``ESS^(-1/(d+4))`` in whitened coordinates.
            * ``"gaussian"``: the closed form of a Gaussian with the belief's weighted
              covariance (an upper bound on the entropy of any density of that covariance;
              regularised by ``1e-6`` of the mean variance, so a degenerate belief gives a
              large negative value rather than ``-inf``).

            The non-parametric estimators work in coordinates whitened by the weighted
            covariance (an exact affine change of variables, corrected by its log-determinant),
            so axes of different units and correlated posteriors are handled alike.
        k: neighbours for ``"knn"`` (``1 <= k < N``).

    Returns:
        A scalar (nats).
    """
    method = _check_method(method, ENTROPY_METHODS)
    x, log_w, _ = _as_samples("belief", belief)
    if method == "gaussian":
        _, cov = _weighted_moments(x, log_w)
        return _gaussian_entropy(_regularized(cov))
    if method == "kde":
        if x.shape[0] < 2:
            raise ValueError("`belief` must hold at least 2 samples for a kernel density")
        return _kde_entropy(x, log_w)
    k = _check_k(k, x.shape[0], what="samples in `belief`")
    return _knn_entropy(x, log_w, k)


def kl_divergence(p, q, method: str = "auto", *, k: int = 3) -> Array:
    """``D_KL(p || q)`` of two beliefs or sample sets (nats).

    Args:
        p, q: each a ``ParticleBelief``, samples ``[N, d]``, or
            ``(samples [N, d], log_weights [N])``, with the same dimension ``d``.
        method:
            * ``"exact"``: ``p`` and ``q`` are two weightings of the *same* particles (e.g. a
              belief before and after reweighting); ``sum_i w_i (log w_i - log v_i)``, exact
              for the two discrete distributions, ``+inf`` where ``p`` puts mass on a particle
              ``q`` gives none. Raises if the supports differ. Under ``jit`` the supports are
              only compared when their arrays are the same objects; otherwise they are
              trusted.
            * ``"gaussian"``: :func:`gaussian_kl` of the weighted moments (covariances
              regularised by ``1e-6`` of their mean variance, so a direction along which both
              sets are degenerate contributes ~0).
            * ``"knn"``: the k-nearest-neighbour estimator of Wang, Kulkarni & Verdu (2009)
              (also Perez-Cruz 2008), ``d/n sum_i log(nu_i / rho_i) + log(m / (n - 1))`` for
              equal weights, where ``rho_i`` (``nu_i``) is the distance from ``x_i`` to its
              ``k``-th nearest neighbour among ``p``'s other samples (among ``q``'s samples).
              With weights, ``k/(n-1)`` and ``k/m`` become the weight of those ``k``
              neighbours (weighted balloon densities; duplicates handled as in
              :func:`entropy`). Computed in coordinates whitened by ``p``'s covariance (KL is
              invariant to that map). Not clipped: an estimate may be slightly negative.
            * ``"auto"`` (default): ``"exact"`` when the supports are identical, else ``"knn"``.
        k: neighbours for ``"knn"`` (``k`` smaller than both sample counts).

    Returns:
        A scalar (nats), ``>= 0`` for the exact and Gaussian paths.
    """
    method = _check_method(method, KL_METHODS)
    xp, lwp, leaves_p = _as_samples("p", p)
    xq, lwq, leaves_q = _as_samples("q", q)
    if xp.shape[-1] != xq.shape[-1]:
        raise ValueError(f"`q` must have the dimension of `p` ({xp.shape[-1]}), got "
                         f"{xq.shape[-1]}")
    if method in ("auto", "exact"):
        same = _same_support(leaves_p, leaves_q)
        if method == "exact" and same is False:
            raise ValueError("`q` must be a weighting of the same particles as `p` for "
                             "method='exact' (the particle arrays differ); use 'knn' or "
                             "'gaussian' for different supports")
        if method == "exact" or same:
            return _exact_kl(lwp, lwq)
        method = "knn"
    if method == "gaussian":
        mp, cp = _weighted_moments(xp, lwp)
        mq, cq = _weighted_moments(xq, lwq)
        return _gaussian_kl(mp, _regularized(cp), mq, _regularized(cq))
    k = _check_k(k, min(xp.shape[0], xq.shape[0]), what="samples in `p` and `q`")
    return _knn_kl(xp, lwp, xq, lwq, k)


@jax.jit
def _exact_kl(lwp: Array, lwq: Array) -> Array:
    w = jnp.exp(lwp)
    terms = jnp.where(w > 0, w * (lwp - lwq), 0.0)
    return jnp.maximum(jnp.sum(terms), 0.0)


def information_gain(posterior, prior, method: str = "auto", *, k: int = 3) -> Array:
    """Information gained by one update: ``D_KL(posterior || prior)`` (nats).

    For a reweighting step (same particles) this is exact and equals the filter's
    ``UpdateInfo.information_gain``; after resample-move, ``"auto"`` uses the kNN estimator.
    See :func:`kl_divergence` for the arguments.
    """
    return kl_divergence(posterior, prior, method, k=k)


# =============================================================================================
# Sensor log-likelihood tables: ll(y, mean) = f(outcome features, mean features)
# =============================================================================================
# The EIG estimators evaluate K x M x N likelihoods. Per sensor, the factors that depend only
# on the mean (log of the noise scale, log rate, ...) are computed once per particle and
# candidate, and those that depend only on the outcome (log-factorial, ...) once per outcome,
# so the inner loop is a few multiply-adds. The inner loops are also free of ``where``
# selects, which stop XLA's CPU backend from vectorising them (4x slower): log-probabilities
# of impossible outcomes are the finite ``_IMPOSSIBLE`` (``exp`` of it is exactly 0) instead of
# ``-inf``, so ``0 * log p`` stays 0. Any other sensor uses its own ``log_likelihood``.
_IMPOSSIBLE = -1e30


def _safe_log(p: Array) -> Array:
    return jnp.maximum(jnp.log(jnp.maximum(p, 0.0)), _IMPOSSIBLE)


def _mean_features(sensor, mean: Array) -> tuple[Array, ...]:
    if isinstance(sensor, GaussianSensor):
        std = sensor.std(mean)
        return mean, 1.0 / std, -jnp.log(std) - 0.5 * _LOG_2PI
    if isinstance(sensor, PoissonSensor):
        rate = sensor.rate(mean)
        return _safe_log(rate), rate
    if isinstance(sensor, ThresholdSensor):
        p = sensor.detection_probability(mean)
        return _safe_log(p), _safe_log(1.0 - p)
    if isinstance(sensor, LogNormalSensor):
        return (jnp.log(jnp.maximum(mean, 0.0) + sensor.floor),)
    return (mean,)


def _outcome_features(sensor, y: Array) -> tuple[Array, ...]:
    if isinstance(sensor, PoissonSensor):
        return y, gammaln(y + 1.0)
    if isinstance(sensor, LogNormalSensor):
        return (jnp.log(y),)
    return (y,)


def _loglik(sensor, yf: tuple[Array, ...], mf: tuple[Array, ...]) -> Array:
    """Elementwise ``log p(y | mean)`` from broadcastable feature tuples.

    Equals ``sensor.log_likelihood(y, mean)``, except that impossible outcomes of the Poisson
    and threshold sensors score ``<= _IMPOSSIBLE`` rather than ``-inf``.
    """
    if isinstance(sensor, GaussianSensor):
        mean, inv_std, const = mf
        z = (yf[0] - mean) * inv_std
        return const - 0.5 * z * z
    if isinstance(sensor, PoissonSensor):
        y, log_fact = yf
        log_rate, rate = mf
        return y * log_rate - rate - log_fact  # y = 0 gives -rate exactly
    if isinstance(sensor, ThresholdSensor):
        y = yf[0]
        return y * mf[0] + (1.0 - y) * mf[1]
    if isinstance(sensor, LogNormalSensor):
        (log_y,), (loc,) = yf, mf
        z = (log_y - loc) / sensor.sigma
        return -0.5 * z * z - jnp.log(sensor.sigma) - 0.5 * _LOG_2PI - log_y
    return sensor.log_likelihood(yf[0], mf[0])


def _log_upper_bound(sensor, yf, mf, lw: Array, num_measurements: int) -> Array | None:
    """An upper bound on ``lw_n + sum_j log p(y_j | mean_jn)`` over ``n``, broadcastable to
    ``[S, M]`` (features as in :func:`_eig_mc`), or ``None`` for sensors without one."""
    if isinstance(sensor, GaussianSensor):  # log p <= -log std - log(2 pi) / 2
        const = sum(mf[2][j] for j in range(num_measurements))  # [S, 1, N]
        return jnp.max(const + lw, -1)
    if isinstance(sensor, PoissonSensor | ThresholdSensor):  # a pmf is <= 1
        return jnp.max(lw)
    if isinstance(sensor, LogNormalSensor):  # log p <= -log sigma - log(2 pi) / 2 - log y
        log_y = sum(yf[0][j][..., 0] for j in range(num_measurements))  # [S, M]
        const = -jnp.log(jnp.asarray(sensor.sigma)) - 0.5 * _LOG_2PI
        return jnp.max(lw) + num_measurements * const - log_y
    return None


def _joint_loglik(sensor, yf, mf, num_measurements: int) -> Array:
    """``sum_j log p(y_j | mean_j)`` with the measurement axis ``j`` leading in every feature."""
    total = _loglik(sensor, tuple(f[0] for f in yf), tuple(f[0] for f in mf))
    for j in range(1, num_measurements):
        total = total + _loglik(sensor, tuple(f[j] for f in yf), tuple(f[j] for f in mf))
    return total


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
    lw = _normalize(belief.log_weights)
    means = _means(belief, scenario, sets)  # [S, J, N]
    key_idx, key_y = jax.random.split(key)
    idx = _draw_indices(key_idx, lw, num_outcomes)  # [M], i_m ~ w
    means_gen = means[..., idx]  # [S, J, M]
    # The same key for every set: common random numbers across candidates.
    y = jax.vmap(lambda mu: sensor.sample(key_y, mu))(means_gen)  # [S, J, M]
    yf = _outcome_features(sensor, y)
    mf = _mean_features(sensor, means)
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
    lw = _normalize(belief.log_weights)
    means = _means(belief, scenario, sets)  # [S, J, N]
    values = jnp.arange(num_values, dtype=dtype)  # Poisson counts 0..C, or detections {0, 1}
    grid = jnp.stack(jnp.meshgrid(*([values] * num_meas), indexing="ij"), -1).reshape(
        -1, num_meas)  # [G, J]
    yf = tuple(f.T[:, None, :, None] for f in _outcome_features(sensor, grid))  # [J, 1, G, 1]
    mf = tuple(jnp.moveaxis(f, 1, 0)[..., None, :] for f in _mean_features(sensor, means))

    lw_safe = jnp.maximum(lw, _IMPOSSIBLE)  # zero weights stay exactly 0 after exp, no NaN
    barrier = jax.lax.optimization_barrier
    # Two passes over [S, G, N], each one fused reduction over the particles. The barriers keep
    # XLA from sharing the passes' elementwise work or merging the later sums over outcomes
    # into them, either of which materialises [S, G, N] arrays (4x slower on the CPU).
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
def _max_rate(belief: ParticleBelief, scenario: Scenario, sets: Array) -> Array:
    rate = scenario.sensor.rate(_means(belief, scenario, sets))
    return jnp.max(jnp.where(belief.log_weights > -jnp.inf, rate, 0.0))


def _poisson_max_count(rate: float, tail_eps: float) -> int:
    """Smallest ``C`` with ``P(Y > C) <= tail_eps`` for ``Y ~ Poisson(rate)`` (float64)."""
    if not rate > 0:
        return 0
    hi = int(math.ceil(rate + 12.0 * math.sqrt(rate) + 40.0))
    ks = np.arange(hi + 1, dtype=np.float64)
    log_fact = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, hi + 1, dtype=np.float64)))])
    pmf = np.exp(ks * math.log(rate) - rate - log_fact)
    upper = np.cumsum(pmf[::-1])[::-1]  # upper[c] = P(Y >= c), up to a negligible tail past hi
    above = np.append(upper[1:], 0.0)  # above[c] = P(Y > c)
    return int(np.argmax(above <= tail_eps))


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
    belief: ParticleBelief,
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

    * Discrete sensors, ``method="exact"`` (the default ``"auto"`` choice for ``PoissonSensor``
      and ``ThresholdSensor``): an exact sum over outcomes, ``sum_y sum_i w_i p(y | theta_i)
      [log p(y | theta_i) - log p(y)]``, non-negative (tiny negatives from rounding are
      clipped) and 0 for a point-mass belief. Poisson counts are summed over ``0..C``, where
      ``C = max_count`` or, when ``None``, the smallest count with
      ``P(Y > C | lambda_max) <= tail_eps`` for the largest expected count ``lambda_max``
      over the candidates and the particles of positive weight (the Poisson tail grows with
      the rate, so every particle's tail is below ``tail_eps``); ``C + 1`` is rounded up to a
      multiple of 8 to share compilations. The left-out mass is returned as ``tail_mass``.
      Choosing ``C`` from the data needs concrete inputs: under ``jit`` pass ``max_count``.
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
    ``K x N`` plume means); the exact path two passes over ``K x (C+1) x N`` (Poisson) or
    ``K x 2 x N`` (threshold). For ``GaussianSensor``, ``LogNormalSensor``, ``PoissonSensor``
    and ``ThresholdSensor`` the per-particle factors of the likelihood are computed once per
    candidate, not per outcome; other sensors call their ``log_likelihood`` (and, for the
    log-sum-exp, need a rarely taken fallback, which ``vmap`` evaluates anyway). ``tail_mass``
    is accurate to float rounding (~1e-7 in float32).

    Args:
        key: PRNG key (used by the Monte Carlo path only).
        belief: the current ``ParticleBelief`` (``N`` particles).
        scenario: the ``Scenario`` (plume, sensor, prior; the prior is not used).
        candidates: positions (m). ``[K, 2]``: ``K`` separate candidates, one EIG each.
            With ``joint=True``: ``[K, 2]`` is *one* set of ``K`` measurements taken together
            (e.g. by ``K`` agents at once) and the result is the EIG of the joint outcome, not
            the sum of single gains; ``[B, K, 2]`` gives ``B`` such sets.
        num_outcomes: ``M``, simulated outcomes per candidate (Monte Carlo path).
        joint: treat ``candidates`` as joint measurement sets (see above).
        method: ``"auto"``, ``"exact"`` (discrete sensors only) or ``"mc"``.
        max_count: Poisson truncation ``C`` (static); ``None`` chooses it from ``tail_eps``.
        tail_eps: Poisson tail probability left out (default :data:`POISSON_TAIL_EPS`).
        max_outcomes: the most outcome combinations an exact sum may enumerate (``(C+1)^K``
            for a joint Poisson set, ``2^K`` for threshold detectors); beyond it ``"auto"``
            uses Monte Carlo and ``"exact"`` raises.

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
    _check_belief("belief", belief)
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    method = _check_method(method, EIG_METHODS)
    num_outcomes = check_positive_int("num_outcomes", num_outcomes)
    max_outcomes = check_positive_int("max_outcomes", max_outcomes)
    if not isinstance(joint, bool):
        raise TypeError(f"`joint` must be a bool, got {joint!r}")
    sets, out_shape = _candidate_sets(candidates, joint)
    log_w = _check_log_weights("belief", belief.log_weights)
    belief = ParticleBelief(belief.particles, log_w)
    num_meas = sets.shape[1]
    sensor = scenario.sensor

    num_values = None
    if isinstance(sensor, ThresholdSensor):
        num_values = 2
    elif isinstance(sensor, PoissonSensor) and method != "mc":
        if max_count is not None:
            if isinstance(max_count, bool) or not isinstance(max_count, int | np.integer) or \
                    max_count < 0:
                raise ValueError(f"`max_count` must be a non-negative int, got {max_count!r}")
            num_values = int(max_count) + 1
        else:
            if not (0.0 < float(tail_eps) < 1.0):
                raise ValueError(f"`tail_eps` must be in (0, 1), got {tail_eps!r}")
            if not is_concrete(belief, scenario, sets):
                raise ValueError("`max_count` must be given for a PoissonSensor when the belief, "
                                 "scenario or candidates are traced (e.g. under jit)")
            rate = float(_max_rate(belief, scenario, sets))
            num_values = -(-(_poisson_max_count(rate, float(tail_eps)) + 1) // 8) * 8
    if method == "exact" and num_values is None:
        raise ValueError(f"`method`='exact' needs a PoissonSensor or ThresholdSensor, got "
                         f"{type(sensor).__name__}")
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


# =============================================================================================
# Nested Monte Carlo for numpyro models
# =============================================================================================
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


def _obs_log_prob(model, design, latents: dict, y: Array, observation_site: str) -> Array:
    """``log p(y | latents, design)`` of the observation site (summed over its elements)."""
    conditioned = handlers.condition(handlers.substitute(model, data=latents),
                                     data={observation_site: y})
    tr = handlers.trace(handlers.seed(conditioned, rng_seed=0)).get_trace(design)
    site = tr[observation_site]
    lp = jnp.sum(site["fn"].log_prob(site["value"]))
    return lp if site.get("scale") is None else site["scale"] * lp


@partial(jax.jit, static_argnames=("func", "num_outer", "num_inner", "observation_site",
                                   "latents"))
def _nmc(key, owner, design, func, num_outer, num_inner, observation_site, latents):
    model = owner if func is None else func if owner is None else partial(func, owner)
    key_outer, key_inner = jax.random.split(key)
    # Outer samples in equal chunks (the last padded, its extra terms dropped): one loop body,
    # a bounded working set of chunk x num_inner inner draws.
    chunk = min(num_outer, _NMC_CHUNK)
    num_chunks = -(-num_outer // chunk)
    sites = (*latents, observation_site)
    outer = numpyro.infer.Predictive(model, num_samples=num_chunks * chunk,
                                     return_sites=list(sites), parallel=True)(key_outer, design)
    inner_keys = jax.random.split(key_inner, num_chunks * chunk)
    prior = numpyro.infer.Predictive(model, num_samples=num_inner, return_sites=list(latents),
                                     parallel=True)
    log_prob = partial(_obs_log_prob, model, design, observation_site=observation_site)

    def one(args):
        k, sample = args
        y = sample[observation_site]
        theta = {n: sample[n] for n in latents}
        inner = prior(k, design)
        ll_outer = log_prob(theta, y)
        ll_inner = jax.vmap(lambda t: log_prob(t, y))(inner)
        return ll_outer - (logsumexp(ll_inner) - math.log(num_inner))

    blocks = jax.tree.map(lambda a: a.reshape(num_chunks, chunk, *a.shape[1:]),
                          (inner_keys, outer))
    terms = jax.lax.map(jax.vmap(one), blocks).reshape(-1)[:num_outer]
    eig = jnp.mean(terms)
    stderr = jnp.std(terms, ddof=1) / math.sqrt(num_outer) if num_outer > 1 else jnp.inf
    return EIGResult(eig, jnp.asarray(stderr, eig.dtype), jnp.zeros_like(eig))


def nmc_eig(key: PRNGKey, model, design, num_outer: int, num_inner: int,
            observation_site: str = "obs") -> EIGResult:
    """Nested Monte Carlo EIG (nats) of a design, for any numpyro model.

    ``EIG ~ 1/N sum_n [log p(y_n | theta_n, d) - log (1/M) sum_m p(y_n | theta_nm, d)]`` with
    ``(theta_n, y_n)`` drawn from the prior predictive and ``M`` fresh prior draws
    ``theta_nm`` per outer sample (Rainforth et al. 2018, "On nesting Monte Carlo
    estimators"). Sampling uses ``numpyro.infer.Predictive``; the likelihood of the observation
    site is read from the model with ``numpyro.handlers`` (``substitute`` the latents,
    ``condition`` the observation, ``trace``), so masks and scales in the model apply.

    Bias: the inner log-mean is biased low by Jensen's inequality, so the estimate is biased
    *high*, by ``E_y[Var_theta p(y | theta) / (2 M p(y)^2)] + O(1/M^2)``, i.e. ``O(1/M)``; the
    returned ``stderr`` (of the outer average, ``O(1/sqrt(N))``) does not include it. Balance
    the two with ``M`` of order ``sqrt(N)`` or more; for an unbiased estimate of a particle
    belief's EIG use :func:`expected_information_gain`.

    Args:
        key: PRNG key.
        model: a numpyro model function called as ``model(design)``: it samples the latent
            sites from their prior and the observation site (``y=None`` by default), e.g.
            ``scenario.numpyro_model`` with ``design = xy [K, 2]``. A module-level function,
            a ``functools.partial`` of hashable arguments, or a method of an equinox Module;
            each distinct one is compiled once.
        design: the design, passed to ``model`` as its first argument (array or pytree).
        num_outer: ``N``, outer prior-predictive samples (> 0).
        num_inner: ``M``, inner prior samples per outer sample (> 0).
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
    latents = tuple(_latent_sites(model, design, observation_site))
    return _nmc(key, owner, design, func, num_outer, num_inner, observation_site, latents)


def linear_gaussian_eig(prior_cov: ArrayLike, design: ArrayLike, noise_cov: ArrayLike) -> Array:
    """EIG (nats) of ``y = D theta + eps``, ``theta ~ N(., prior_cov)``, ``eps ~ N(0, noise_cov)``.

    ``0.5 log det(I + noise_cov^-1 D prior_cov D^T)``, computed as
    ``0.5 [log det(noise_cov + D prior_cov D^T) - log det(noise_cov)]`` with Cholesky factors.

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
    prior_cov = _check_cov("prior_cov", prior_cov)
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
    noise = _check_cov("noise_cov", noise)
    total = noise + design @ prior_cov @ jnp.swapaxes(design, -1, -2)

    def log_det(a):
        return 2.0 * jnp.sum(jnp.log(jnp.diagonal(jnp.linalg.cholesky(a), axis1=-2, axis2=-1)),
                             -1)

    return 0.5 * (log_det(total) - log_det(noise))


# =============================================================================================
# Mutual information between two agents' actions
# =============================================================================================
@partial(jax.jit, static_argnames=("num_i", "num_j", "bias_correction"))
def _plugin_mi(a_i, a_j, num_i, num_j, bias_correction):
    n = a_i.shape[0]
    counts = jnp.zeros((num_i, num_j), jnp.float32).at[a_i, a_j].add(1.0)
    p = counts / n
    p_i, p_j = p.sum(1), p.sum(0)
    h = lambda q: -jnp.sum(xlogy(q, q))
    mi = jnp.maximum(h(p_i) + h(p_j) - h(p), 0.0)
    if bias_correction:
        bins = lambda c: jnp.sum(c > 0)
        mi = mi + (bins(p_i) + bins(p_j) - bins(p) - 1) / (2.0 * n)
    return mi


@partial(jax.jit, static_argnames=("k",))
def _ksg_mi(x, y, k):
    n = x.shape[0]
    idx = jnp.arange(n)

    def one(args):
        xi, yi, i = args
        dx = jnp.max(jnp.abs(x - xi), -1)
        dy = jnp.max(jnp.abs(y - yi), -1)
        dz = jnp.where(idx == i, jnp.inf, jnp.maximum(dx, dy))
        for _ in range(k - 1):  # drop the k - 1 nearest (one at a time: ties count)
            dz = jnp.where(idx == jnp.argmin(dz), jnp.inf, dz)
        eps = jnp.min(dz)
        n_x = jnp.maximum(jnp.sum(dx < eps) - 1, 0)  # strictly inside, self excluded
        n_y = jnp.maximum(jnp.sum(dy < eps) - 1, 0)
        return digamma(n_x + 1.0) + digamma(n_y + 1.0)

    s = jax.lax.map(one, (x, y, idx), batch_size=_CHUNK)
    return digamma(float(k)) + digamma(float(n)) - jnp.mean(s)


def action_mutual_information(a_i: ArrayLike, a_j: ArrayLike, *, discrete: bool = True,
                              k: int = 3, num_actions: tuple[int, int] | int | None = None,
                              bias_correction: bool = False) -> Array:
    """Mutual information ``I(a_i; a_j)`` (nats) between two agents' sampled actions.

    ``a_i[s]`` and ``a_j[s]`` are the two agents' actions in the same sample ``s`` (the same
    state and shared latent), so their dependence is the coordination a learner induces.

    * ``discrete=True``: the plug-in estimator, the MI of the empirical joint distribution of
      integer actions, ``sum_ab p_ab log(p_ab / (p_a p_b))``. It is biased upwards: for
      independent actions its expectation is about ``(A_i - 1)(A_j - 1) / (2 S)`` for ``S``
      samples and ``A`` used actions. ``bias_correction=True`` applies the Miller-Madow
      correction to each entropy, adding ``(m_i + m_j - m_ij - 1) / (2 S)`` with ``m`` the
      numbers of non-empty cells (the result may then be slightly negative).
    * ``discrete=False``: the Kraskov-Stoegbauer-Grassberger estimator (KSG 1, Kraskov et al.
      2004) with max-norm ``k``-nearest neighbours in the joint space,
      ``psi(k) + psi(S) - <psi(n_i + 1) + psi(n_j + 1)>``. It assumes continuous actions:
      exact ties (e.g. actions clipped at a bound) bias it; add tiny noise if needed.

    Args:
        a_i, a_j: samples ``[S]`` (discrete: non-negative ints) or ``[S]``/``[S, d]``
            (continuous), with the same ``S``.
        discrete: which estimator.
        k: neighbours for KSG (``1 <= k < S``).
        num_actions: action counts ``(A_i, A_j)`` (or one int for both), static; ``None``
            infers ``max + 1`` from concrete inputs (required under ``jit``).
        bias_correction: apply Miller-Madow (discrete only).

    Returns:
        A scalar (nats).
    """
    if discrete:
        arrs = []
        for name, a in (("a_i", a_i), ("a_j", a_j)):
            a = jnp.asarray(a)
            if jnp.ndim(a) != 1 or a.shape[0] == 0:
                raise ValueError(f"`{name}` must be a non-empty vector [S] of action indices, "
                                 f"got shape {jnp.shape(a)}")
            if not jnp.issubdtype(a.dtype, jnp.integer):
                raise TypeError(f"`{name}` must hold integer actions for discrete=True, got "
                                f"dtype {a.dtype}")
            if is_concrete(a) and bool(np.any(np.asarray(a) < 0)):
                raise ValueError(f"`{name}` must hold non-negative action indices")
            arrs.append(a)
        a_i, a_j = arrs
        if a_i.shape != a_j.shape:
            raise ValueError(f"`a_j` must have the shape of `a_i` {a_i.shape}, got {a_j.shape}")
        if num_actions is None:
            if not is_concrete(a_i, a_j):
                raise ValueError("`num_actions` must be given when the actions are traced")
            num = (int(np.max(np.asarray(a_i))) + 1, int(np.max(np.asarray(a_j))) + 1)
        else:
            num = (num_actions, num_actions) if isinstance(num_actions, int | np.integer) else \
                tuple(num_actions)
            num = tuple(check_positive_int("num_actions", v) for v in num)
            if len(num) != 2:
                raise ValueError(f"`num_actions` must be an int or a pair, got {num_actions!r}")
            if is_concrete(a_i, a_j) and (int(np.max(np.asarray(a_i))) >= num[0]
                                          or int(np.max(np.asarray(a_j))) >= num[1]):
                raise ValueError(f"actions must be < `num_actions` {num}")
        return _plugin_mi(a_i, a_j, num[0], num[1], bool(bias_correction))
    x = as_float_array("a_i", a_i)
    y = as_float_array("a_j", a_j)
    x = x[:, None] if jnp.ndim(x) == 1 else x
    y = y[:, None] if jnp.ndim(y) == 1 else y
    for name, a in (("a_i", x), ("a_j", y)):
        if jnp.ndim(a) != 2 or a.shape[0] == 0:
            raise ValueError(f"`{name}` must be samples [S] or [S, d], got shape {jnp.shape(a)}")
        check_finite(name, a)
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"`a_j` must have as many samples as `a_i` ({x.shape[0]}), got "
                         f"{y.shape[0]}")
    k = _check_k(k, x.shape[0])
    return _ksg_mi(x, y, k)

