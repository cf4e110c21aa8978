"""Test doubles: analytically tractable plumes for conjugate checks."""

import jax.numpy as jnp

from infomarl.plumes.base import AbstractPlume


class LinearRatePlume(AbstractPlume):
    """Mean signal ``xy[0] * log_rate``: linear-Gaussian in ``log_rate``, flat in (x, y).

    With a ``GaussianSensor`` and the Gaussian prior on ``log_rate`` the posterior of
    ``log_rate`` is Gaussian in closed form, and (x, y) keep their uniform prior.
    """

    def mean(self, params, xy):
        xy = jnp.asarray(xy)
        return xy[..., 0] * params.log_rate


class LinearPositionPlume(AbstractPlume):
    """Mean signal ``xy[0] * x + xy[1] * y``: a linear design on the position."""

    def mean(self, params, xy):
        xy = jnp.asarray(xy)
        return xy[..., 0] * params.x + xy[..., 1] * params.y
