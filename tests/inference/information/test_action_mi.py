"""Mutual information of two agents' actions: plug-in and KSG against closed forms."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference.information import action_mutual_information


def test_action_mi_discrete_plugin():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 4, 4000)
    # identical actions: I = H(a), the plug-in entropy
    p = np.bincount(a) / a.size
    np.testing.assert_allclose(action_mutual_information(jnp.asarray(a), jnp.asarray(a)),
                               -np.sum(p * np.log(p)), rtol=1e-5)
    # independent actions: plug-in bias ~ (4 - 1)(4 - 1) / (2 * 4000) = 0.0011; Miller-Madow
    # removes it to O(1/S^2) plus noise (s.d. ~ 0.0011 too).
    b = rng.integers(0, 4, 4000)
    plug = float(action_mutual_information(jnp.asarray(a), jnp.asarray(b)))
    mm = float(action_mutual_information(jnp.asarray(a), jnp.asarray(b), bias_correction=True))
    assert plug < 0.006  # ~5 s.d. above the plug-in bias
    np.testing.assert_allclose(plug - mm, 9 / 8000, rtol=1e-4)
    # against a NumPy plug-in reference on a dependent pair
    c = np.where(rng.uniform(size=4000) < 0.7, a, b)
    joint = np.zeros((4, 4))
    np.add.at(joint, (a, c), 1)
    joint /= joint.sum()
    pa, pc = joint.sum(1), joint.sum(0)
    nz = joint > 0
    ref = np.sum(joint[nz] * np.log(joint[nz] / np.outer(pa, pc)[nz]))
    np.testing.assert_allclose(action_mutual_information(jnp.asarray(a), jnp.asarray(c),
                                                         num_actions=4), ref, rtol=1e-5)


@pytest.mark.slow
def test_action_mi_ksg_gaussian():
    # rho = 0.8: I = -0.5 log(1 - rho^2) = 0.511. KSG at S = 2000, k = 3: s.d. ~ 0.015, bias
    # < 0.01 for Gaussians, so 0.05 is > 3 s.d.
    rng = np.random.default_rng(0)
    x = rng.standard_normal(2000)
    y = 0.8 * x + 0.6 * rng.standard_normal(2000)
    est = float(action_mutual_information(x.astype(np.float32), y.astype(np.float32),
                                          discrete=False))
    assert abs(est - (-0.5 * math.log(1 - 0.64))) < 0.05
    ind = float(action_mutual_information(x.astype(np.float32),
                                          rng.standard_normal((2000, 2)).astype(np.float32),
                                          discrete=False))
    assert abs(ind) < 0.03


def test_bad_action_mi_inputs():
    with pytest.raises(TypeError, match="a_i"):
        action_mutual_information(np.zeros(5), np.zeros(5, int))
    with pytest.raises(ValueError, match="a_j"):
        action_mutual_information(np.zeros(5, int), np.zeros(6, int))
    with pytest.raises(ValueError, match="a_i"):
        action_mutual_information(-np.ones(5, int), np.zeros(5, int))
    with pytest.raises(ValueError, match="a_j"):
        action_mutual_information(np.zeros(5), np.zeros(6), discrete=False)
    with pytest.raises(ValueError, match="num_actions"):
        action_mutual_information(np.zeros(5, int), np.full(5, 3), num_actions=2)
