"""Entropy and KL divergence of beliefs and sample sets, and the information gain of an update.

Two weightings of the *same* particles: an exact finite sum. Gaussians or first two moments:
closed forms (numpyro's ``MultivariateNormal``). Different supports: k-nearest-neighbour
(Kozachenko & Leonenko 1987; Wang, Kulkarni & Verdu 2009) and Gaussian kernel-density
estimators. All in nats.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpyro.distributions as dist
from numpyro.distributions import kl

from infomarl._validation import as_float_array, check_finite
from infomarl.inference.information import _neighbours
from infomarl.inference.information._samples import (
    as_samples,
    check_cov,
    check_k,
    check_method,
    regularized,
    same_support,
    weighted_moments,
)
from infomarl.types import Array, ArrayLike

__all__ = [
    "ENTROPY_METHODS",
    "KL_METHODS",
    "entropy",
    "gaussian_entropy",
    "kl_divergence",
    "gaussian_kl",
    "information_gain",
]

ENTROPY_METHODS = ("knn", "kde", "gaussian")
KL_METHODS = ("auto", "exact", "gaussian", "knn")


def gaussian_entropy(cov: ArrayLike) -> Array:
    """Differential entropy of a Gaussian, ``0.5 * log det(2 pi e cov)`` (nats).

    numpyro's ``MultivariateNormal.entropy``, in a cached jitted function (one compilation per
    shape rather than one per eager operation).

    Args:
        cov: covariance ``[..., d, d]`` (symmetric positive definite).

    Returns:
        Entropy of shape ``cov.shape[:-2]``.

    Example:
        >>> import jax.numpy as jnp
        >>> float(gaussian_entropy(jnp.eye(2)))  # doctest: +ELLIPSIS
        2.837...
    """
    return _gaussian_entropy(check_cov("cov", cov))


@jax.jit
def _gaussian_entropy(cov: Array) -> Array:
    return dist.MultivariateNormal(covariance_matrix=cov).entropy()


def gaussian_kl(mean_p: ArrayLike, cov_p: ArrayLike, mean_q: ArrayLike,
                cov_q: ArrayLike) -> Array:
    """``D_KL(N(mean_p, cov_p) || N(mean_q, cov_q))`` in closed form (nats).

    ``0.5 [tr(Sq^-1 Sp) + (mq - mp)^T Sq^-1 (mq - mp) - d + log det Sq - log det Sp]``,
    numpyro's ``kl_divergence`` of two ``MultivariateNormal`` (Cholesky solves), clipped at 0
    against rounding, in a cached jitted function.

    Args:
        mean_p, mean_q: means ``[..., d]``.
        cov_p, cov_q: covariances ``[..., d, d]`` (symmetric positive definite).

    Returns:
        The divergence, shape of the broadcast batch dimensions.
    """
    mean_p, mean_q = as_float_array("mean_p", mean_p), as_float_array("mean_q", mean_q)
    cov_p, cov_q = check_cov("cov_p", cov_p), check_cov("cov_q", cov_q)
    d = cov_p.shape[-1]
    for name, m, c in (("mean_p", mean_p, cov_p), ("mean_q", mean_q, cov_q)):
        if jnp.ndim(m) < 1 or m.shape[-1] != d or c.shape[-1] != d:
            raise ValueError(f"`{name}` must have a trailing axis of size {d} (the covariances' "
                             f"size), got shape {jnp.shape(m)}")
        check_finite(name, m)
    return _gaussian_kl(mean_p, cov_p, mean_q, cov_q)


@jax.jit
def _gaussian_kl(mean_p: Array, cov_p: Array, mean_q: Array, cov_q: Array) -> Array:
    p = dist.MultivariateNormal(mean_p, covariance_matrix=cov_p)
    q = dist.MultivariateNormal(mean_q, covariance_matrix=cov_q)
    return jnp.maximum(kl.kl_divergence(p, q), 0.0)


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
    method = check_method(method, ENTROPY_METHODS)
    x, log_w, _ = as_samples("belief", belief)
    if method == "gaussian":
        _, cov = weighted_moments(x, log_w)
        return _gaussian_entropy(regularized(cov))
    if method == "kde":
        if x.shape[0] < 2:
            raise ValueError("`belief` must hold at least 2 samples for a kernel density")
        return _neighbours.kde_entropy(x, log_w)
    k = check_k(k, x.shape[0], what="samples in `belief`")
    return _neighbours.knn_entropy(x, log_w, k)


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
    method = check_method(method, KL_METHODS)
    xp, lwp, leaves_p = as_samples("p", p)
    xq, lwq, leaves_q = as_samples("q", q)
    if xp.shape[-1] != xq.shape[-1]:
        raise ValueError(f"`q` must have the dimension of `p` ({xp.shape[-1]}), got "
                         f"{xq.shape[-1]}")
    if method in ("auto", "exact"):
        same = same_support(leaves_p, leaves_q)
        if method == "exact" and same is False:
            raise ValueError("`q` must be a weighting of the same particles as `p` for "
                             "method='exact' (the particle arrays differ); use 'knn' or "
                             "'gaussian' for different supports")
        if method == "exact" or same:
            return _exact_kl(lwp, lwq)
        method = "knn"
    if method == "gaussian":
        mp, cp = weighted_moments(xp, lwp)
        mq, cq = weighted_moments(xq, lwq)
        return _gaussian_kl(mp, regularized(cp), mq, regularized(cq))
    k = check_k(k, min(xp.shape[0], xq.shape[0]), what="samples in `p` and `q`")
    return _neighbours.knn_kl(xp, lwp, xq, lwq, k)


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
