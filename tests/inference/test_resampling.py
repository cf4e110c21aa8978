"""Resampling schemes are blackjax's, re-exported under our names."""

import blackjax.smc.resampling as bjr
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference import resampling


@pytest.mark.parametrize("name", ["systematic", "stratified", "multinomial", "residual"])
def test_reexports_blackjax(name):
    assert getattr(resampling, name) is getattr(bjr, name)
    assert resampling.get_resampler(name) is getattr(bjr, name)
    w = jnp.array([0.1, 0.2, 0.7])
    idx = resampling.get_resampler(name)(jax.random.key(0), w, 100)
    assert idx.shape == (100,)
    assert int(idx.min()) >= 0 and int(idx.max()) <= 2


def test_systematic_counts_are_within_one_of_expectation():
    w = jnp.array([0.15, 0.35, 0.5])
    idx = resampling.systematic(jax.random.key(3), w, 1000)
    counts = np.bincount(np.asarray(idx), minlength=3)
    assert np.all(np.abs(counts - 1000 * np.asarray(w)) <= 1)


def test_unknown_method():
    with pytest.raises(ValueError, match="method"):
        resampling.get_resampler("stochastic-universal")
    f = lambda key, w, n: jnp.zeros(n, int)
    assert resampling.get_resampler(f) is f
