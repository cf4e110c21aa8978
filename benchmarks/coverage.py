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
- ``exact``: the same questions asked of the *exact* posterior of the same log (agent 0's:
  with full communication every agent holds the same measurements), by quadrature on a 3-D
  grid refined around it (64 x 64 x 48 cells over +-6 posterior sd, no mass at its faces). It
  separates the filter's error (its means and sds against the exact ones, in exact sd) from
  the releases' own spread: even an exact posterior covers a 90 % region's source in about
  ``90 % +- 4`` points of 50 releases (binomial), and the exact posterior is calibrated here
  by construction only on average over releases.

The issue's target: coverage between 80 % and 97 %. The true source is used only here, for
the metric; the planners never see it. Writes ``results/coverage.png`` (the ranks of the
source under the filter's and the exact posterior, and the filter's error against the exact
posterior).

Run: ``python -m benchmarks.coverage`` (environment variables ``INFOMARL_BENCH_RELEASES``,
``INFOMARL_BENCH_FIRST`` (first release seed), ``INFOMARL_BENCH_STEPS``,
``INFOMARL_BENCH_PARTICLES``, ``INFOMARL_BENCH_OUT``).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats
from tqdm.auto import tqdm

from benchmarks._common import emit
from infomarl.experiments.localize import make_advance, make_env, make_policy, run_policy
from infomarl.experiments.localize import sample_release as draw_release
from infomarl.plumes import SourceParams
from infomarl.plumes.scenarios import get_scenario
from infomarl.tree import take

NUM_RELEASES = int(os.environ.get("INFOMARL_BENCH_RELEASES", "100"))
FIRST = int(os.environ.get("INFOMARL_BENCH_FIRST", "0"))
NUM_STEPS = int(os.environ.get("INFOMARL_BENCH_STEPS", "300"))
NUM_PARTICLES = int(os.environ.get("INFOMARL_BENCH_PARTICLES", "1024"))
OUT = Path(os.environ.get("INFOMARL_BENCH_OUT", "results"))
LEVEL = 0.9
GRID = (64, 64, 48)  # cells in x, y, log_rate
CHUNK = 8192  # grid cells per evaluation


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
    return rank, in_gaussian_region(xy, w, source)


def in_gaussian_region(xy: np.ndarray, w: np.ndarray, point: np.ndarray) -> bool:
    """Whether ``point`` lies in the ``LEVEL`` ellipse of the weighted mean and covariance of
    ``xy[N, 2]`` (weights ``w`` summing to 1; chi-square, 2 degrees of freedom)."""
    mean = w @ xy
    cov = (xy - mean).T @ ((xy - mean) * w[:, None]) + 1e-9 * np.eye(2)
    d = point - mean
    return float(d @ np.linalg.solve(cov, d)) <= stats.chi2.ppf(LEVEL, 2)


def exact_posterior(log_joint, centre, half, xy, y, mask):
    """Posterior weights on the grid ``centre +- half`` (``GRID`` cells): ``(mean[3], sd[3],
    weights[GRID], axes, mass on the faces)``."""
    axes = [np.linspace(c - h, c + h, k) for c, h, k in zip(centre, half, GRID, strict=True)]
    cells = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    out = []
    for i in range(0, len(cells), CHUNK):
        chunk = cells[i:i + CHUNK]
        padded = np.concatenate([chunk, np.repeat(chunk[:1], CHUNK - len(chunk), 0)])
        lj = log_joint(jnp.asarray(padded, jnp.float32), xy, y, mask)
        out.append(np.asarray(lj, np.float64)[:len(chunk)])
    lj = np.concatenate(out)
    w = np.exp(lj - lj.max())
    w /= w.sum()
    grid_w = w.reshape(GRID)
    face = (grid_w[[0, -1]].sum() + grid_w[:, [0, -1]].sum() + grid_w[:, :, [0, -1]].sum())
    mean = w @ cells
    return mean, np.sqrt(w @ (cells - mean) ** 2), grid_w, axes, float(face)


def refined_exact_posterior(log_joint, start_mean, start_sd, xy, y, mask):
    """:func:`exact_posterior` on a grid found from a start: +-10 start sd (at least 0.3 m and
    0.6 in ``log_rate``), then twice +-6 sd of the grid's own posterior."""
    mean, sd = start_mean, np.maximum(10 * start_sd, [0.3, 0.3, 0.6]) / 6
    for _ in range(3):
        mean, sd, grid_w, axes, face = exact_posterior(log_joint, mean, 6 * sd, xy, y, mask)
    return mean, sd, grid_w, axes, face


def grid_rank(grid_w, axes, point) -> float:
    """Posterior mass of the (x, y) marginal's cells denser than the cell of ``point`` (1 when
    ``point`` lies off the grid: outside +-6 sd)."""
    marginal = grid_w.sum(2)
    idx = [int(np.round((p - a[0]) / (a[1] - a[0]))) for p, a in zip(point, axes, strict=False)]
    if not all(0 <= i < len(a) for i, a in zip(idx, axes, strict=False)):
        return 1.0
    return float(marginal[marginal > marginal[idx[0], idx[1]]].sum())


def plot(path, ranks, exact_ranks, z, sd_ratio):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4))
    bins = np.linspace(0, 1, 11)
    ax0.hist(ranks, bins, alpha=0.6, density=True, label="filter (KDE HPD), all agents")
    ax0.hist(exact_ranks, bins, alpha=0.6, density=True, label="exact posterior (grid)")
    ax0.axhline(1.0, color="k", ls=":")
    ax0.axvline(LEVEL, color="r", ls="--", lw=1)
    ax0.set_xlabel("posterior mass denser than the source (HPD rank)")
    ax0.set_ylabel("density")
    ax0.set_title(f"Rank of the source, {len(exact_ranks)} releases (uniform if calibrated)")
    ax0.legend(fontsize=8)
    names = ("x", "y", "log_rate")
    for i, name in enumerate(names):
        ax1.scatter(z[..., i].ravel(), sd_ratio[..., i].ravel(), s=8, alpha=0.5, label=name)
    ax1.axhline(1.0, color="k", ls=":")
    ax1.axvline(0.0, color="k", ls=":")
    ax1.set_xlabel("filter mean - exact mean (exact posterior sd)")
    ax1.set_ylabel("filter sd / exact sd")
    ax1.set_title("Each agent's filter against the exact posterior")
    ax1.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    named = get_scenario("default")
    env = make_env(named, 5, NUM_STEPS, num_particles=NUM_PARTICLES)
    policy = make_policy("info")
    advance = make_advance(env, policy, 25)
    scenario = named.scenario
    log_joint = jax.jit(jax.vmap(
        lambda t, xy, y, mask: scenario.log_joint(SourceParams(t[0], t[1], t[2]), xy, y, mask),
        in_axes=(0, None, None, None)))
    ranks, gauss, errors, sds = [], [], [], []
    exact_ranks, exact_gauss, truth_z, faces, z_filter, sd_ratio = [], [], [], [], [], []
    seeds = range(FIRST, FIRST + NUM_RELEASES)
    for seed in tqdm(seeds, desc="coverage", unit="release"):
        key_src, key_runs = jax.random.split(jax.random.key(seed))  # as `localize --seed`
        source = draw_release(key_src, named)
        run = run_policy(key_runs, env, policy, source, NUM_STEPS, advance=advance)
        filters = run["state"].filters
        beliefs = filters.belief
        truth = np.array([float(source.x), float(source.y)])
        truth3 = np.array([*truth, float(source.log_rate)])
        log = take(filters.log, 0)
        moments = []
        for a in range(env.num_agents):
            b = take(beliefs, a)
            params = np.asarray(b.array(), float)
            xy = params[:, :2]
            w = np.asarray(b.weights(), float)
            rank, inside = rank_and_cover(xy, w, truth)
            ranks.append(rank)
            gauss.append(inside)
            errors.append(float(np.linalg.norm(w @ xy / w.sum() - truth)))
            sds.append(float(np.sqrt(np.trace(np.cov(xy.T, aweights=w)))))
            mean = w @ params / w.sum()
            moments.append((mean, np.sqrt(w @ (params - mean) ** 2 / w.sum())))
            other = take(filters.log, a)
            if not (np.array_equal(other.y, log.y) and np.array_equal(other.mask, log.mask)):
                raise RuntimeError("agents hold different logs: the exact check assumes full "
                                   "communication")
        mean, sd, grid_w, axes, face = refined_exact_posterior(
            log_joint, *moments[0], log.xy, log.y, log.mask)
        faces.append(face)
        exact_ranks.append(grid_rank(grid_w, axes, truth))
        truth_z.append((truth3 - mean) / sd)
        z_filter.append([(m - mean) / sd for m, _ in moments])
        sd_ratio.append([s / sd for _, s in moments])
        cells = np.stack(np.meshgrid(*axes[:2], indexing="ij"), -1).reshape(-1, 2)
        exact_gauss.append(in_gaussian_region(cells, grid_w.sum(2).ravel(), truth))
    ranks = np.asarray(ranks)
    per_release = ranks.reshape(NUM_RELEASES, -1)
    exact_ranks, truth_z = np.asarray(exact_ranks), np.asarray(truth_z)
    z_filter, sd_ratio = np.asarray(z_filter), np.asarray(sd_ratio)
    binom = stats.binomtest(int(np.sum(exact_ranks < LEVEL)), NUM_RELEASES, LEVEL)
    plot(OUT / "coverage.png", ranks, exact_ranks, z_filter, sd_ratio)
    figures = {
        "releases": NUM_RELEASES, "first_seed": FIRST, "steps": NUM_STEPS,
        "particles": NUM_PARTICLES, "agents": env.num_agents, "level": LEVEL,
        "hpd_coverage_all_agents": float(np.mean(ranks < LEVEL)),
        "hpd_coverage_agent0": float(np.mean(per_release[:, 0] < LEVEL)),
        "gaussian_coverage_all_agents": float(np.mean(gauss)),
        "rank_ks_p_agent0": float(stats.kstest(per_release[:, 0], "uniform").pvalue),
        "median_error_m": float(np.median(errors)),
        "median_position_sd_m": float(np.median(sds)),
        "exact_hpd_coverage": float(np.mean(exact_ranks < LEVEL)),
        "exact_hpd_binomial_p_vs_level": float(binom.pvalue),
        "exact_gaussian_coverage": float(np.mean(exact_gauss)),
        "exact_rank_ks_p": float(stats.kstest(exact_ranks, "uniform").pvalue),
        "source_z_under_exact_mean": truth_z.mean(0).tolist(),
        "source_z_under_exact_sd": truth_z.std(0).tolist(),
        "filter_minus_exact_mean_in_sd_max_abs": np.abs(z_filter).max((0, 1)).tolist(),
        "filter_minus_exact_mean_in_sd_rms": np.sqrt((z_filter**2).mean((0, 1))).tolist(),
        "filter_over_exact_sd_range": [sd_ratio.min((0, 1)).tolist(),
                                       sd_ratio.max((0, 1)).tolist()],
        "exact_grid_face_mass_max": float(max(faces)),
        "figure": str(OUT / "coverage.png"),
        "target": [0.80, 0.97],
    }
    emit("coverage", figures)


if __name__ == "__main__":
    main()
