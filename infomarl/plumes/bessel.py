"""The modified Bessel function ``K0`` (Abramowitz & Stegun 9.8.5 / 9.8.6), in JAX and NumPy.

JAX has no ``K0``; the isotropic plume (:mod:`infomarl.plumes.isotropic`, traced, float32) and
OTTO's hit model (:mod:`infomarl.plumes.otto`, host side, float64) both need it, so the one
table of coefficients lives here.
"""

from __future__ import annotations

import jax.numpy as jnp
import jax.scipy.special as jsp
import numpy as np

from infomarl.types import Array, ArrayLike

__all__ = ["K0_LARGE", "K0_SMALL", "k0", "k0_float64", "log_k0"]

# Abramowitz & Stegun 9.8.5, 0 < x <= 2, t = (x / 2)^2, |error| < 1e-8:
#   K0(x) = -ln(x / 2) I0(x) + sum_k c_k t^k
K0_SMALL = (-0.57721566, 0.42278420, 0.23069756, 0.03488590, 0.00262698, 0.00010750,
             0.00000740)
# Abramowitz & Stegun 9.8.6, x >= 2, s = 2 / x, |error| < 1.9e-7:
#   sqrt(x) exp(x) K0(x) = sum_k c_k s^k
K0_LARGE = (1.25331414, -0.07832358, 0.02189568, -0.01062446, 0.00587872, -0.00251540,
             0.00053208)


def _horner(coeffs: tuple[float, ...], t: Array) -> Array:
    out = jnp.full_like(t, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * t + c
    return out


def _k0_parts(x: ArrayLike) -> tuple[Array, Array, Array, Array]:
    """Both A&S branches of ``K0``, each fed only inputs inside its own range (double where).

    Returns ``(small, k0_small, x_large, poly_large)``: the mask ``x <= 2``, ``K0`` by 9.8.5
    (valid where ``small``), and the argument and polynomial of 9.8.6
    (``K0 = exp(-x) / sqrt(x) * poly``, valid elsewhere).
    """
    x = jnp.asarray(x)
    x = x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))
    small = x <= 2.0
    xs = jnp.where(small, x, 1.0)
    xl = jnp.where(small, 2.0, x)
    half = 0.5 * xs
    k0_small = -jnp.log(half) * jsp.i0(xs) + _horner(K0_SMALL, half * half)
    return small, k0_small, xl, _horner(K0_LARGE, 2.0 / xl)


def log_k0(x: ArrayLike) -> Array:
    """Natural log of the modified Bessel function of the second kind ``K0(x)``, ``x > 0``.

    Abramowitz & Stegun 9.8.5 (``x <= 2``) and 9.8.6 (``x > 2``, evaluated in log space so it
    does not underflow for large ``x``), about 2e-7 relative accuracy in ``K0`` (in float32
    the result is further limited by the spacing of floats near ``log K0 ~ -x``). The
    gradient is finite for all ``x > 0``. Elementwise; returns the shape of ``x``.
    """
    small, k0_small, xl, poly = _k0_parts(x)
    log_large = -xl - 0.5 * jnp.log(xl) + jnp.log(poly)
    return jnp.where(small, jnp.log(k0_small), log_large)


def k0(x: ArrayLike) -> Array:
    """Modified Bessel function of the second kind of order zero, ``K0(x)`` for ``x > 0``.

    JAX has no ``K0``; this uses the Abramowitz & Stegun polynomial approximations 9.8.5 and
    9.8.6 (about 2e-7 relative accuracy) and has finite gradients for all ``x > 0``.

    Args:
        x: argument (dimensionless, > 0), any shape.

    Returns:
        ``K0(x)``, the shape of ``x``; underflows to 0 beyond ``x`` of about 87 in float32
        (use :func:`log_k0` for the logarithm).

    Example:
        >>> round(float(k0(1.0)), 6)
        0.421024
    """
    small, k0_small, xl, poly = _k0_parts(x)
    return jnp.where(small, k0_small, jnp.exp(-xl) * poly / jnp.sqrt(xl))


def k0_float64(x: ArrayLike) -> np.ndarray:
    """``K0(x)`` in float64 NumPy, ``x > 0`` (the same approximations, ~2e-7 relative).

    For tables built once on the host (OTTO's hit model), where float32 would lose the
    far-field values.

    Args:
        x: argument (dimensionless, > 0), any shape.

    Returns:
        ``K0(x)``, float64, the shape of ``x``.
    """
    x = np.asarray(x, np.float64)
    small = x <= 2.0
    xs = np.where(small, x, 1.0)
    xl = np.where(small, 2.0, x)
    t = (0.5 * xs) ** 2
    k_small = -np.log(0.5 * xs) * np.i0(xs) + np.polyval(K0_SMALL[::-1], t)
    poly_l = np.polyval(K0_LARGE[::-1], 2.0 / xl)
    with np.errstate(under="ignore"):
        k_large = np.exp(-xl) / np.sqrt(xl) * poly_l
    return np.where(small, k_small, k_large)
