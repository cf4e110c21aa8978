"""Mutual information between two agents' sampled actions: plug-in (discrete) or KSG."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import digamma, xlogy

from infomarl._validation import as_float_array, check_finite, check_positive_int, is_concrete
from infomarl.inference.information._samples import check_k
from infomarl.types import Array, ArrayLike

__all__ = ["action_mutual_information"]

_CHUNK = 256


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
    k = check_k(k, x.shape[0])
    return _ksg_mi(x, y, k)
