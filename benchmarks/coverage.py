"""Calibration of the final ``infomarl localize`` posteriors over many releases.

For ``NUM_RELEASES`` releases (the main job's setting: 5 agents, information policy, full
communication, ``NUM_STEPS`` steps, ``NUM_PARTICLES`` particles per agent; release ``s`` is
the one ``infomarl localize --seed s`` draws), it asks whether the true source lies inside each
agent's final 90 % credible region of the source position:

- ``hpd``: the highest-posterior-density region of a weighted Gaussian kernel density of the
  particles' (x, y) (:func:`infomarl.experiments.localize.density_at`'s bandwidth). The source
  is inside when the posterior mass of particles denser than the source is below 0.9; that
  mass is also a rank statistic, uniform on [0, 1] for a calibrated posterior (KS test).
- ``gaussian``: the 90 % ellipse of the weighted mean and covariance of (x, y) (chi-square, 2
  degrees of freedom), a check that does not depend on the bandwidth.

The issue's target: coverage between 80 % and 97 %. The true source is used only here, for
the metric; the planners never see it.

Run: ``python -m benchmarks.coverage`` (environment variables ``INFOMARL_BENCH_RELEASES``,
``INFOMARL_BENCH_STEPS``, ``INFOMARL_BENCH_PARTICLES``).
"""

from __future__ import annotations

import os

import jax
import numpy as np
from scipy import stats
from tqdm.auto import tqdm

from benchmarks._common import emit
from infomarl.experiments.localize import make_advance, make_env, make_policy, run_policy
from infomarl.experiments.localize import sample_release as draw_release
from infomarl.plumes.scenarios import get_scenario
from infomarl.tree import take

NUM_RELEASES = int(os.environ.get("INFOMARL_BENCH_RELEASES", "50"))
NUM_STEPS = int(os.environ.get("INFOMARL_BENCH_STEPS", "300"))
NUM_PARTICLES = int(os.environ.get("INFOMARL_BENCH_PARTICLES", "1024"))
LEVEL = 0.9


def _kde(xy: np.ndarray, w: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Weighted Gaussian KDE of ``xy[N, 2]`` at ``points[M, 2]`` (Scott's bandwidth)."""
    mean = w @ xy
    cov = (xy - mean).T @ ((xy - mean) * w[:, None]) + 1e-9 * np.eye(2)
    h2 = (1.0 / np.sum(w**2)) ** (-1.0 / 3.0) * cov
    inv = np.linalg.inv(h2)
    d = points[:, None, :] - xy[None, :, :]
    quad = np.einsum("mni,ij,mnj->mn", d, inv, d)
    return np.exp(-0.5 * quad) @ w


def rank_and_cover(xy: np.ndarray, w: np.ndarray, source: np.ndarray) -> tuple[float, bool]:
    """HPD rank of ``source`` (posterior mass denser than it) and Gaussian-ellipse coverage."""
    w = w / w.sum()
    dens = _kde(xy, w, xy)
    at_source = _kde(xy, w, source[None])[0]
    rank = float(np.sum(w[dens > at_source]))
    mean = w @ xy
    cov = (xy - mean).T @ ((xy - mean) * w[:, None]) + 1e-9 * np.eye(2)
    d = source - mean
    inside = float(d @ np.linalg.solve(cov, d)) <= stats.chi2.ppf(LEVEL, 2)
    return rank, inside


def main() -> None:
    named = get_scenario("default")
    env = make_env(named, 5, NUM_STEPS, num_particles=NUM_PARTICLES)
    policy = make_policy("info")
    advance = make_advance(env, policy, 25)
    ranks, gauss, errors, sds = [], [], [], []
    for seed in tqdm(range(NUM_RELEASES), desc="coverage", unit="release"):
        key_src, key_runs = jax.random.split(jax.random.key(seed))  # as `localize --seed`
        source = draw_release(key_src, named)
        run = run_policy(key_runs, env, policy, source, NUM_STEPS, advance=advance)
        beliefs = run["state"].filters.belief
        truth = np.array([float(source.x), float(source.y)])
        for a in range(env.num_agents):
            b = take(beliefs, a)
            xy = np.asarray(b.array(), float)[:, :2]
            w = np.asarray(b.weights(), float)
            rank, inside = rank_and_cover(xy, w, truth)
            ranks.append(rank)
            gauss.append(inside)
            errors.append(float(np.linalg.norm(w @ xy / w.sum() - truth)))
            sds.append(float(np.sqrt(np.trace(np.cov(xy.T, aweights=w)))))
    ranks = np.asarray(ranks)
    per_release = ranks.reshape(NUM_RELEASES, -1)
    figures = {
        "releases": NUM_RELEASES, "steps": NUM_STEPS, "particles": NUM_PARTICLES,
        "agents": env.num_agents, "level": LEVEL,
        "hpd_coverage_all_agents": float(np.mean(ranks < LEVEL)),
        "hpd_coverage_agent0": float(np.mean(per_release[:, 0] < LEVEL)),
        "gaussian_coverage_all_agents": float(np.mean(gauss)),
        "rank_ks_p_agent0": float(stats.kstest(per_release[:, 0], "uniform").pvalue),
        "median_error_m": float(np.median(errors)),
        "median_position_sd_m": float(np.median(sds)),
        "target": [0.80, 0.97],
    }
    emit("coverage", figures)


if __name__ == "__main__":
    main()
