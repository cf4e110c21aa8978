"""Expected-information-gain speed: Monte Carlo (Gaussian), exact (Poisson), nested MC, floor.

Float32 on the CPU, after compilation. Prints one JSON line.

* ``eig_gaussian_*``: ``expected_information_gain`` for K = 64 candidates on an 8 x 8 grid,
  N = 4096 prior particles of ``default_scenario()``, M = 64 simulated outcomes per candidate.
* ``eig_poisson_*``: the same with a ``PoissonSensor`` (exact sum over counts ``0..C``).
* ``floor_*``: the bare work of that estimate as one jitted computation: the K x N particle
  means and the K x M x N likelihoods ``p(y_km | theta_n)``, summed over particles (nothing
  K x M x N is stored). ``hoisted`` precomputes the per-(candidate, particle) noise terms,
  as the EIG kernel does (the ratio is against it); ``generic`` calls
  ``sensor.log_likelihood``; ``loglik_only`` sums log-likelihoods, without the ``exp``.
* ``nmc_*``: ``nmc_eig`` on the linear-Gaussian model ``y = D theta + eps`` (3 x 2 design,
  prior sds [1, 1.5], unit noise) at a 1 % relative standard error: ``num_inner`` puts the
  ``O(1/M)`` bias at a quarter of it, ``num_outer`` comes from a pilot run (20 000 outer
  samples). ``nmc_floor_ms``
  is the bare computation on the same number of draws: the ``N x M`` Gaussian log-likelihoods
  written out by hand (pool means laid out ``[K, M]``), reduced by ``logsumexp`` over the
  pool, in one jitted expression (the fastest of a few block sizes);
  ``nmc_floor_with_sampling_ms`` draws the ``N + M`` prior samples and the noise inside it
  too. ``*_min_ms`` are the fastest of the repeats (the machine is shared: medians wander).
  ``nmc_pyro_s_quoted`` is pyro's ``nmc_eig`` at the same accuracy
  as quoted in the issue (2.78 s; pyro is not installed here, so not measured).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import logsumexp

from benchmarks._common import emit, timeit
from infomarl.experiments.demo import default_scenario
from infomarl.inference import information as info
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes import PoissonSensor, Scenario

K, N, M = 64, 4096, 64
PRIOR_SDS = (1.0, 1.5)
DESIGN = ((1.0, 0.0), (0.0, 1.0), (1.0, 1.0))
PYRO_NMC_S = 2.78  # pyro's nmc_eig at 1 % relative s.e. on this model, quoted (not run here)


def linear_gaussian_model(design, y=None):
    """``theta ~ N(0, diag(PRIOR_SDS)^2)``, ``y ~ N(design @ theta, I)``."""
    theta = numpyro.sample("theta", dist.Normal(0.0, jnp.asarray(PRIOR_SDS)).to_event(1))
    numpyro.sample("obs", dist.Normal(design @ theta, 1.0).to_event(1), obs=y)


def _nmc_bias_coefficient(design: np.ndarray) -> float:
    """``c`` in NMC's bias ``c / M`` for ``y = D theta + N(0, I)``, ``theta ~ N(0, S)``:
    ``(E_y[E_theta p(y|theta)^2 / p(y)^2] - 1) / 2``, in closed form."""
    k = len(design)
    prior = np.diag(np.asarray(PRIOR_SDS) ** 2)
    s = np.eye(k) + design @ prior @ design.T
    a = np.eye(k) / 2 + design @ prior @ design.T
    c = np.linalg.inv(a) - np.linalg.inv(s)
    ratio = 2 ** (-k / 2) * np.sqrt(np.linalg.det(s) / np.linalg.det(a) / np.linalg.det(c))
    return float(ratio - 1.0) / 2.0


def _nmc_floors(key, design, num_outer: int, num_inner: int) -> tuple[dict, dict]:
    """Timings (``timeit`` dicts) of the bare NMC computation: on pre-drawn samples (the
    fastest of a few block sizes), and with the draws inside the jitted expression. The pool's
    means are laid out ``[K, M]`` and the sum over the K measurements written out, so the inner
    loop runs along the pool (the fastest form found)."""
    sds = jnp.asarray(PRIOR_SDS)
    num_meas = design.shape[0]
    const = -0.5 * num_meas * math.log(2 * math.pi)

    def estimate(theta, y, pool, batch):
        means = (pool @ design.T).T  # [K, M]
        ll_outer = const - 0.5 * jnp.sum((y - theta @ design.T) ** 2, -1)

        def log_marginal(y_n):
            sq = sum((y_n[j] - means[j]) ** 2 for j in range(num_meas))
            return logsumexp(const - 0.5 * sq) - math.log(num_inner)

        return jnp.mean(ll_outer - jax.lax.map(log_marginal, y, batch_size=batch))

    def draws(k):
        k_theta, k_noise, k_pool = jax.random.split(k, 3)
        theta = jax.random.normal(k_theta, (num_outer, 2)) * sds
        y = theta @ design.T + jax.random.normal(k_noise, (num_outer, num_meas))
        return theta, y, jax.random.normal(k_pool, (num_inner, 2)) * sds

    theta, y, pool = draws(key)
    best, best_batch = None, 1
    for block in (2**16, 2**17, 2**18, 2**19):
        batch = max(1, min(num_outer, block // num_inner))
        fn = jax.jit(lambda t, yy, p, b=batch: estimate(t, yy, p, b))
        t = timeit(fn, theta, y, pool, repeat=20)
        if best is None or t["median_s"] < best["median_s"]:
            best, best_batch = t, batch
    sampled = jax.jit(lambda k: estimate(*draws(k), best_batch))
    return best, timeit(sampled, key, repeat=20)


def main() -> None:
    scenario = default_scenario()
    key = jax.random.key(0)
    key_belief, key_eig, key_nmc = jax.random.split(key, 3)
    belief = ParticleBelief.from_prior(key_belief, scenario, N)
    grid = np.linspace(5.0, 95.0, 8)
    candidates = jnp.asarray(np.stack(np.meshgrid(grid, grid), -1).reshape(-1, 2), jnp.float32)
    figures = {"K": K, "N": N, "M": M}

    # Gaussian sensor: Monte Carlo over outcomes.
    eig = jax.jit(lambda k, b, c: info.expected_information_gain(k, b, scenario, c, M))
    t_eig = timeit(eig, key_eig, belief, candidates, repeat=20)
    figures["eig_gaussian_ms"] = 1e3 * t_eig["median_s"]
    figures["eig_gaussian_target_ms"] = 50.0

    # The floor: the particle means (K x N plume evaluations) and the K x M x N likelihoods
    # p(y_km | theta_n), summed over particles as the mixture marginal needs (nothing K x M x N
    # is stored). "hoisted" precomputes the per-(candidate, particle) noise terms as the EIG
    # kernel does; "generic" calls sensor.log_likelihood; "loglik_only" drops the exp.
    sensor = scenario.sensor
    means0 = jax.vmap(lambda p: scenario.mean(p, candidates))(belief.particles).T  # [K, N]
    y = sensor.sample(key_eig, means0[:, :M])  # [K, M] outcomes

    def features(particles):
        means = jax.vmap(lambda p: scenario.mean(p, candidates))(particles).T
        std = sensor.std(means)
        return means, 1.0 / std, -jnp.log(std) - 0.5 * math.log(2 * math.pi)

    @jax.jit
    def floor_hoisted(particles, y):
        means, inv, const = features(particles)
        z = (y[:, :, None] - means[:, None, :]) * inv[:, None, :]
        return jnp.sum(jnp.exp(const[:, None, :] - 0.5 * z * z), -1)

    @jax.jit
    def floor_loglik_only(particles, y):
        means, inv, const = features(particles)
        z = (y[:, :, None] - means[:, None, :]) * inv[:, None, :]
        return jnp.sum(const[:, None, :] - 0.5 * z * z, -1)

    @jax.jit
    def floor_generic(particles, y):
        means = jax.vmap(lambda p: scenario.mean(p, candidates))(particles).T
        return jnp.sum(jnp.exp(sensor.log_likelihood(y[:, :, None], means[:, None, :])), -1)

    t_floor = {name: timeit(fn, belief.particles, y, repeat=20)["median_s"]
               for name, fn in (("hoisted", floor_hoisted), ("loglik_only", floor_loglik_only),
                                ("generic", floor_generic))}
    figures.update({f"floor_{name}_ms": 1e3 * t for name, t in t_floor.items()})
    figures["eig_over_floor"] = t_eig["median_s"] / t_floor["hoisted"]
    figures["eig_over_floor_target"] = 1.3

    # Poisson sensor: exact sum over counts (C chosen from the 1e-6 tail bound).
    poisson = Scenario(scenario.plume, PoissonSensor(dt=100.0), scenario.prior)
    res = info.expected_information_gain(key_eig, belief, poisson, candidates)
    max_mean = float(jnp.max(means0))
    rate = float(poisson.sensor.rate(max_mean))
    num_counts = poisson.sensor.outcome_support(max_mean, info.POISSON_TAIL_EPS)
    num_counts = -(-num_counts // 8) * 8
    eig_p = jax.jit(lambda b, c: info.expected_information_gain(
        key_eig, b, poisson, c, max_count=num_counts - 1))
    t_p = timeit(eig_p, belief, candidates, repeat=10)
    t_p_auto = timeit(lambda b, c: info.expected_information_gain(key_eig, b, poisson, c),
                      belief, candidates, repeat=10)
    figures.update({
        "eig_poisson_dt": 100.0,
        "eig_poisson_max_rate": rate,
        "eig_poisson_counts": num_counts,
        "eig_poisson_ms": 1e3 * t_p["median_s"],
        "eig_poisson_auto_count_ms": 1e3 * t_p_auto["median_s"],
        "eig_poisson_max_tail_mass": float(jnp.max(res.tail_mass)),
    })

    # Nested Monte Carlo on the linear-Gaussian model, sized for 1 % relative s.e.: num_inner
    # puts the O(1/M) bias (closed form below) at a quarter of that s.e., num_outer comes
    # from a pilot's per-term standard deviation.
    design = jnp.asarray(DESIGN)
    exact = float(info.linear_gaussian_eig(jnp.diag(jnp.asarray(PRIOR_SDS) ** 2), design, 1.0))
    target_se = 0.01 * exact
    num_inner = int(math.ceil(_nmc_bias_coefficient(np.asarray(DESIGN)) / (0.25 * target_se)))
    pilot_outer = 20_000  # the per-term s.d. to ~0.5 %, so num_outer is stable across keys
    pilot = info.nmc_eig(key_nmc, linear_gaussian_model, design, pilot_outer, num_inner)
    term_sd = float(pilot.stderr) * math.sqrt(pilot_outer)
    num_outer = int(math.ceil((term_sd / target_se) ** 2 / 100.0)) * 100
    nmc = lambda k: info.nmc_eig(k, linear_gaussian_model, design, num_outer, num_inner)
    t_nmc = timeit(nmc, key_nmc, repeat=20)
    res = nmc(key_nmc)
    floor_nmc, floor_nmc_sampling = _nmc_floors(key_nmc, design, num_outer, num_inner)
    figures.update({
        "nmc_exact_eig": exact,
        "nmc_eig": float(res.eig),
        "nmc_rel_stderr": float(res.stderr) / exact,
        "nmc_bias_estimate": _nmc_bias_coefficient(np.asarray(DESIGN)) / num_inner,
        "nmc_num_outer": num_outer,
        "nmc_num_inner": num_inner,
        "nmc_ms": 1e3 * t_nmc["median_s"],
        "nmc_min_ms": 1e3 * t_nmc["min_s"],
        "nmc_floor_ms": 1e3 * floor_nmc["median_s"],
        "nmc_floor_min_ms": 1e3 * floor_nmc["min_s"],
        "nmc_floor_with_sampling_ms": 1e3 * floor_nmc_sampling["median_s"],
        "nmc_over_floor": t_nmc["median_s"] / floor_nmc["median_s"],
        "nmc_over_floor_min": t_nmc["min_s"] / floor_nmc["min_s"],
        "nmc_target_ms": 140.0,
        "nmc_pyro_s_quoted": PYRO_NMC_S,
        "pyro_over_nmc": PYRO_NMC_S / t_nmc["median_s"],
    })
    figures["dtype"] = str(np.dtype(jnp.result_type(float)))
    emit("information", figures)


if __name__ == "__main__":
    main()
