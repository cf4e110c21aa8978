"""Information measures on beliefs: entropy, KL divergence, expected information gain, MI.

Everything is in nats and runs under ``jit``/``vmap``. The estimators, by input, one module
each:

* :mod:`~infomarl.inference.information.divergences`: two weightings of the *same* particles
  (the usual case after one reweighting step): :func:`kl_divergence` is exact, a finite sum
  over the particles; Gaussians, or beliefs summarised by their first two moments: closed forms
  (:func:`gaussian_entropy`, :func:`gaussian_kl`, from numpyro's ``MultivariateNormal``);
  sample sets of different support (after resample-move, two agents' beliefs, NUTS draws):
  k-nearest-neighbour estimators (Kozachenko & Leonenko 1987; Wang, Kulkarni & Verdu 2009)
  and a Gaussian kernel-density estimator;
* :mod:`~infomarl.inference.information.eig`: the expected information gain of a candidate
  measurement (:func:`expected_information_gain`): an exact sum over outcomes for discrete
  sensors, Monte Carlo over outcomes simulated from the particles for continuous ones, in one
  batched jitted call over candidates; what it needs of a sensor (outcome support, noise
  table, log-likelihood on a grid of outcomes) the sensor answers itself
  (:mod:`infomarl.plumes.sensors`);
* :mod:`~infomarl.inference.information.nmc`: nested Monte Carlo (:func:`nmc_eig`) for any
  numpyro model, and the linear-Gaussian closed form (:func:`linear_gaussian_eig`);
* :mod:`~infomarl.inference.information.action_mi`: the mutual information of two agents'
  sampled actions (:func:`action_mutual_information`): plug-in (discrete) or
  Kraskov-Stoegbauer-Grassberger (continuous).

Sample-set inputs (``p``, ``q``, ``belief`` of :func:`entropy`) may be a
:class:`~infomarl.inference.belief.ParticleBelief`, an array ``[N, d]`` of equally weighted
samples, or a pair ``(samples [N, d], log_weights [N])``.
"""

from infomarl.inference.information import action_mi, divergences, eig, nmc
from infomarl.inference.information.action_mi import action_mutual_information
from infomarl.inference.information.divergences import (
    ENTROPY_METHODS,
    KL_METHODS,
    entropy,
    gaussian_entropy,
    gaussian_kl,
    information_gain,
    kl_divergence,
)
from infomarl.inference.information.eig import (
    EIG_METHODS,
    POISSON_TAIL_EPS,
    EIGResult,
    expected_information_gain,
)
from infomarl.inference.information.nmc import linear_gaussian_eig, nmc_eig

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
    "divergences",
    "eig",
    "nmc",
    "action_mi",
]
