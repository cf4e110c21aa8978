"""Particle-filter speed: a ``particles``-comparable run, reweighting, resample-move, the bare
formula they are measured against, and peak memory.

Float32 on the CPU, after compilation. Prints one JSON line. ``python -m benchmarks
particle_filter`` runs everything; ``python benchmarks/particle_filter.py ibis`` only the
``particles``-comparable run.

The *bare formula* is the Gaussian plume and the Gaussian sensor's log-density written as one
jitted expression (no validation, masks or guards); the *floor* every ratio below is taken
against is the faster of it and ``Scenario.log_likelihood`` on the same 10^4 x 300 work.
``peer`` (``python -m benchmarks.particle_filter peer``; run as a module: ``python
benchmarks/particle_filter.py`` puts ``benchmarks/`` first on the path, where ``coverage.py``
shadows the package numba imports) runs the peer side by side: the
``particles`` library's IBIS (Chopin's; not a dependency of any extra: its metadata pins
``numpy<2``, which JAX cannot use, while its code runs on NumPy 2, so install it beside
infomarl with ``pip install --no-deps particles==0.4 && pip install numba scikit-learn
joblib``) on the same 300 measurements
with N = 10^4, standard IBIS (``wastefree=False``) and its default adaptive Gaussian
random-walk moves, the likelihood in NumPy as its users write it (``logpyt``, and
``loglik`` over the whole log at once rather than the default loop over ``logpyt``, so the
moves' targets are vectorised as ours are); in the same process,
alternating with this filter's ``run``. Both posteriors (mean, sd) and log-evidences are
compared with an exact grid posterior (float64, 96^3 cells over +-8 sd of the posterior).
A ratio against the peer is only ever taken within this run (never against a figure from
another session or machine).

``accuracy`` (``python -m benchmarks.particle_filter accuracy``) is the *time to accuracy*
on the three releases of ``ACCURACY_RELEASES`` (easy, few detections, sharp-edged): for each,
the exact grid posterior, then this filter at N = 10^3 ... 5 x 10^4 (3 seeds) until every
seed's posterior mean is within 0.1 exact sd, its sd within 5 % and its log-evidence within
0.5 nat of the exact ones, and the peer (standard IBIS with its default moves, and with its
``AdaptiveMCMCSequence``) at N = 10^4 ... 4 x 10^4 (2 seeds) until it is accurate or its wall
time passes 20x this filter's; a peer that never gets there gives a lower bound on the
ratio. The exact posterior's box comes from this filter's N = 5 x 10^4 runs (two passes as in
``peer``). ``levers`` runs each of ``LEVERS`` (``FilterOptions`` variants: longer moves, the
independent proposal, ...) on the two hard releases at N = 5 000 with 4 seeds.
"""

from __future__ import annotations

import json
import math
import resource
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from benchmarks._common import emit, timeit
from infomarl.experiments.demo import default_scenario, lawnmower
from infomarl.inference import particle_filter as pf
from infomarl.plumes import SourceParams
from infomarl.plumes.gaussian import _BRIGGS_RURAL, _BRIGGS_URBAN, _power


def bare_log_likelihood(scenario):
    """``f(x[N], y[N], log_rate[N], xy[M, 2], obs[M]) -> [N]``: the plume + Gaussian sensor
    log-likelihood of each source, one jitted expression with the scenario's constants folded
    in (wind along +x as in the demo scenario, no rotation)."""
    plume, sensor = scenario.plume, scenario.sensor
    ay, by, az, bz, pz = (_BRIGGS_URBAN if plume.urban else _BRIGGS_RURAL)[plume.stability]
    u, z, h = float(plume.wind_speed), float(plume.sensor_height), float(plume.release_height)
    md, s2, r2 = float(plume.min_distance), float(sensor.sigma) ** 2, float(sensor.relative) ** 2

    def one(x, y, log_rate, xy, obs):
        d = xy[:, 0] - x
        c = xy[:, 1] - y
        dd = jnp.maximum(d, md)
        inv_sy = jax.lax.rsqrt(1.0 + by * dd) * (ay * dd)
        inv_sy = 1.0 / inv_sy
        inv_sz = 1.0 / (az * dd * _power(1.0 + bz * dd, pz))
        conc = (jnp.exp(log_rate - 0.5 * (c * inv_sy) ** 2 - 0.5 * ((z - h) * inv_sz) ** 2)
                * (1.0 + jnp.exp(-2.0 * z * h * inv_sz**2)) * (inv_sy * inv_sz / (2 * math.pi * u)))
        conc = jnp.where(d > 0, conc, 0.0)
        var = s2 + r2 * conc**2
        return jnp.sum(-0.5 * (obs - conc) ** 2 / var - 0.5 * jnp.log(var)) - 0.5 * len(obs) * (
            math.log(2 * math.pi))

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None, None)))


def _release(scenario, num_steps):
    xy = jnp.asarray(lawnmower(num_steps), jnp.float32)
    y = scenario.simulate(jax.random.key(1), SourceParams(30.0, 55.0, 0.5), xy)
    return xy, y


def ibis_comparable(scenario, figures, n=10_000, num_steps=300, repeat=5):
    """300 sequential measurements along a sweep, N = 10^4, one ``run`` (a ``lax.scan``)."""
    xy, y = _release(scenario, num_steps)
    state = pf.init(jax.random.key(2), scenario, n, num_steps)
    bare = bare_log_likelihood(scenario)
    p = state.belief.particles
    t_bare = timeit(bare, p.x, p.y, p.log_rate, xy, y, repeat=20)["median_s"]
    # Scenario.log_likelihood on the same work: the likelihood at the floor.
    ll = jax.jit(jax.vmap(lambda q: scenario.log_likelihood(q, xy, y)))
    t_ll = timeit(ll, p, repeat=20)["median_s"]
    # The floor is the faster of the two (XLA fuses the library's expression at least as well
    # as the hand-written one here), so no ratio below flatters the filter.
    t_floor = min(t_bare, t_ll)
    per_eval = t_floor / (n * num_steps)  # seconds per evaluation at the floor

    def whole(key, options):
        return pf.run(key, state, scenario, xy, y, options=options)

    floors = []

    def timed(options):
        # On a shared CPU the load drifts: each timed run is paired with a floor timing taken
        # right after it, and the ratios use the paired floors (``floors``).
        ts = []
        for r in range(repeat):
            out = jax.block_until_ready(whole(jax.random.key(3 + r), options))
            if r == 0:  # compiled on the first call; time the rest
                continue
            ts.append(timeit(whole, jax.random.key(3 + r), options, repeat=1, warmup=0)
                      ["median_s"])
            floors.append(min(timeit(bare, p.x, p.y, p.log_rate, xy, y, repeat=3)["median_s"],
                              timeit(ll, p, repeat=3)["median_s"]))
        return float(np.median(ts)), out

    results, move_evals = {}, {}
    for label, options in (("", pf.FilterOptions()),
                           ("fixed5_", pf.FilterOptions(max_mcmc_steps=None))):
        total, (final, infos) = timed(options)
        per_eval = float(np.median(floors[-(repeat - 1):])) / (n * num_steps)
        moves = np.asarray(infos.num_moves)
        mcmc = np.asarray(infos.num_mcmc_steps)
        # Evaluations the run needs: one per particle and measurement for the reweighting
        # (plus one per stage of tempering), and K x (log length) per particle for a move.
        log_len = np.arange(1, num_steps + 1)
        evals = n * (np.asarray(infos.num_stages).sum() + moves.sum()
                     + (mcmc * log_len).sum())
        results[label] = total
        move_evals[label] = n * float((mcmc * log_len).sum())
        figures.update({
            f"ibis_{label}total_s": total,
            f"ibis_{label}steps": num_steps,
            f"ibis_{label}moves": int(moves.sum()),
            f"ibis_{label}steps_with_moves": int((moves > 0).sum()),
            f"ibis_{label}mcmc_steps": int(mcmc.sum()),
            f"ibis_{label}over_floor": total / (evals * per_eval),
            f"ibis_{label}post_mean": [float(v) for v in final.belief.mean()],
            f"ibis_{label}post_std": [float(v) for v in final.belief.std()],
            f"ibis_{label}log_evidence": float(final.log_evidence),
        })
    # A run that never resamples: the cost of a non-resampling step inside the scan.
    t_plain, _ = timed(pf.FilterOptions(ess_threshold=1e-9))
    per_eval = float(np.median(floors)) / (n * num_steps)
    step_s = t_plain / num_steps
    moves_total = figures["ibis_moves"]
    move_s = (results[""] - step_s * num_steps) / max(moves_total, 1)
    # The moves' share of the run against their MH evaluations (K x N x log length each).
    for label in results:
        figures[f"ibis_{label}moves_over_floor"] = (
            (results[label] - step_s * num_steps) / (move_evals[label] * per_eval))
    figures.update({
        "ibis_time_per_plain_step_ms": 1e3 * step_s,
        "ibis_plain_step_over_floor": step_s / (n * per_eval),
        "ibis_time_per_move_ms": 1e3 * move_s,
        "bare_1e4x300_ms": 1e3 * t_bare,
        "floor_1e4x300_ms": 1e3 * t_floor,
        "floor_evals_per_s": 1.0 / per_eval,
        "floor_paired_median_ms": 1e3 * per_eval * n * num_steps,
        "scenario_loglik_1e4x300_ms": 1e3 * t_ll,
        "scenario_loglik_over_bare": t_ll / t_bare,
        "targets": {"total_s": 0.5, "over_floor": 1.3, "loglik_over_bare": 1.3},
    })
    return per_eval


def _numpy_plume(scenario):
    """``conc(x[N], y[N], log_rate[N], xy[2]) -> [N]`` and the sensor's ``(sigma^2, rel^2)``:
    the scenario's Gaussian plume (wind along +x) in float64 NumPy, as a peer's user writes it."""
    plume, sensor = scenario.plume, scenario.sensor
    ay, by, az, bz, pz = (_BRIGGS_URBAN if plume.urban else _BRIGGS_RURAL)[plume.stability]
    u, z, h = float(plume.wind_speed), float(plume.sensor_height), float(plume.release_height)
    md = float(plume.min_distance)

    def conc(x, y, log_rate, xy):
        d = xy[0] - x
        dd = np.maximum(d, md)
        sy = ay * dd / np.sqrt(1.0 + by * dd)
        sz = az * dd * (1.0 + bz * dd) ** pz
        c = (np.exp(log_rate - 0.5 * ((xy[1] - y) / sy) ** 2 - 0.5 * ((z - h) / sz) ** 2)
             * (1.0 + np.exp(-2.0 * z * h / sz**2)) / (2 * math.pi * u * sy * sz))
        return np.where(d > 0, c, 0.0)

    return conc, float(sensor.sigma) ** 2, float(sensor.relative) ** 2


def exact_grid(scenario, xy, y, centre, half, cells=96):
    """Posterior mean, sd and log-evidence on a float64 grid of ``cells^3`` over ``centre +-
    half`` (x, y, log_rate), the prior's density included; also the largest share of the
    posterior mass on the box's faces (small when the box holds the posterior)."""
    conc, s2, r2 = _numpy_plume(scenario)
    prior = scenario.prior
    axes = [np.linspace(c - w, c + w, cells) for c, w in zip(centre, half, strict=True)]
    gx, gy, gr = np.meshgrid(*axes, indexing="ij")
    ll = np.zeros(gx.shape)
    for t in range(len(y)):
        c = conc(gx, gy, gr, xy[t])
        var = s2 + r2 * c * c
        ll += -0.5 * (y[t] - c) ** 2 / var - 0.5 * np.log(2 * math.pi * var)
    (x_lo, x_hi), (y_lo, y_hi) = np.asarray(prior.bounds, float)
    inside = (gx >= x_lo) & (gx <= x_hi) & (gy >= y_lo) & (gy <= y_hi)
    log_prior = (-math.log((x_hi - x_lo) * (y_hi - y_lo))
                 - 0.5 * ((gr - prior.log_rate_mean) / prior.log_rate_std) ** 2
                 - math.log(prior.log_rate_std * math.sqrt(2 * math.pi)))
    lp = np.where(inside, ll + log_prior, -np.inf)
    top = lp.max()
    w = np.exp(lp - top)
    volume = np.prod([a[1] - a[0] for a in axes])
    log_z = top + math.log(w.sum() * volume)
    w = w / w.sum()
    pts = np.stack([gx, gy, gr], -1).reshape(-1, 3)
    mean = w.ravel() @ pts
    sd = np.sqrt(w.ravel() @ (pts - mean) ** 2)
    faces = max(float(np.max(np.sum(np.take(w, [0, -1], axis=a), axis=None)))
                for a in range(3))
    return mean, sd, log_z, faces


def _peer_runner(scenario, xy, y):
    """``run(seed, n, adaptive=False) -> (wall_s, mean[3], sd[3], log_evidence)``: ``particles``'
    standard IBIS (``wastefree=False``) on ``(xy, y)`` with the likelihood in NumPy as its
    users write it. ``adaptive=False``: its default moves (``len_chain=10``, 9 random-walk
    steps); ``adaptive=True``: its ``AdaptiveMCMCSequence(len_chain=30, adaptive=True)``, up
    to 29 steps while the mean jump still grows by 10 % (what this filter's adaptive moves
    do)."""
    import time

    import particles
    from particles import distributions as dists
    from particles import smc_samplers as ssp

    xy64, y64 = np.asarray(xy, np.float64), np.asarray(y, np.float64)
    conc, s2, r2 = _numpy_plume(scenario)
    prior = scenario.prior
    (x_lo, x_hi), (y_lo, y_hi) = np.asarray(prior.bounds, float)

    def log_density(theta, rows):
        c = conc(theta["x"][:, None], theta["y"][:, None], theta["log_rate"][:, None],
                 xy64[rows].T)
        var = s2 + r2 * c * c
        return -0.5 * (y64[rows] - c) ** 2 / var - 0.5 * np.log(2 * math.pi * var)

    class PlumeModel(ssp.StaticModel):
        def logpyt(self, theta, t):
            return log_density(theta, slice(t, t + 1))[:, 0]

        def loglik(self, theta, t=None):
            # the whole log at once (the default sums logpyt over 0..t in a Python loop, one
            # call per measurement at every MH step): what a user who profiles writes
            t = self.T - 1 if t is None else t
            return np.sum(log_density(theta, slice(0, t + 1)), axis=1)

    peer_prior = dists.StructDist({
        "x": dists.Uniform(x_lo, x_hi), "y": dists.Uniform(y_lo, y_hi),
        "log_rate": dists.Normal(float(prior.log_rate_mean), float(prior.log_rate_std))})

    def run(seed, n, adaptive=False):
        np.random.seed(seed)  # noqa: NPY002 (particles draws from NumPy's global generator)
        move = (ssp.AdaptiveMCMCSequence(len_chain=30, adaptive=True) if adaptive else None)
        fk = ssp.IBIS(PlumeModel(data=y64, prior=peer_prior), wastefree=False, move=move)
        alg = particles.SMC(fk=fk, N=n, verbose=False)
        start = time.perf_counter()
        alg.run()
        wall = time.perf_counter() - start
        th = np.stack([alg.X.theta[k] for k in ("x", "y", "log_rate")], -1)
        mean = alg.W @ th
        return wall, mean, np.sqrt(alg.W @ (th - mean) ** 2), float(alg.logLt)

    run.version = particles.__version__
    return run


def _our_runner(scenario, xy, y, options=None):
    """``run(seed, n) -> (wall_s, mean[3], sd[3], log_evidence)``: this filter's ``run`` from
    ``n`` prior draws (``init`` key 2, run key ``3 + seed``), timed after compilation for
    that ``n``."""
    import time

    compiled = set()

    def run(seed, n):
        state = pf.init(jax.random.key(2), scenario, n, len(y))
        if n not in compiled:  # compile (and warm) once per particle count
            jax.block_until_ready(pf.run(jax.random.key(0), state, scenario, xy, y,
                                         options=options))
            compiled.add(n)
        start = time.perf_counter()
        final, _ = jax.block_until_ready(pf.run(jax.random.key(3 + seed), state, scenario,
                                                xy, y, options=options))
        wall = time.perf_counter() - start
        b = final.belief
        return (wall, np.asarray(b.mean(), float), np.asarray(b.std(), float),
                float(final.log_evidence))

    return run


def _exact_posterior(scenario, xy, y, rows):
    """The exact posterior in passes: a coarse grid over every run's mean +- 8 sd (``rows`` of
    ``(wall, mean, sd, log_z)``), then a fine one over the coarse posterior's mean +- 8 of its
    sd (at least 2 coarse cells). Returns ``(mean, sd, log_z, face_mass)``."""
    xy64, y64 = np.asarray(xy, np.float64), np.asarray(y, np.float64)
    lo = np.min([r[1] - 8.0 * r[2] for r in rows], 0)
    hi = np.max([r[1] + 8.0 * r[2] for r in rows], 0)
    c_mean, c_sd, _, _ = exact_grid(scenario, xy64, y64, (lo + hi) / 2, (hi - lo) / 2, 64)
    half = np.maximum(8.0 * c_sd, 2.0 * (hi - lo) / 63)
    return exact_grid(scenario, xy64, y64, c_mean, half)


def _accuracy(rows, exact):
    """Each run's worst mean error (exact sd), worst relative sd error and log-evidence error."""
    g_mean, g_sd, g_logz = exact[:3]
    return [(float(np.max(np.abs(r[1] - g_mean) / g_sd)), float(np.max(np.abs(r[2] / g_sd - 1))),
             float(abs(r[3] - g_logz))) for r in rows]


def peer(scenario, figures, n=10_000, num_steps=300, repeat=3):
    """``particles``' IBIS and this filter on the same data, in this process, alternating."""
    xy, y = _release(scenario, num_steps)
    run_peer = _peer_runner(scenario, xy, y)
    run_ours = _our_runner(scenario, xy, y)
    ours, theirs = [], []
    for r in range(repeat):
        ours.append(run_ours(r, n))
        theirs.append(run_peer(r, n))
    g_mean, g_sd, g_logz, faces = _exact_posterior(scenario, xy, y, ours + theirs)

    def report(rows):
        means, sds, logz = (np.array([r[i] for r in rows]) for i in (1, 2, 3))
        walls = [r[0] for r in rows]
        return {"wall_s": walls, "median_wall_s": float(np.median(walls)),
                "post_mean": means.mean(0).tolist(), "post_sd": sds.mean(0).tolist(),
                "log_evidence": logz.tolist(),
                "max_mean_error_in_exact_sd": float(np.max(np.abs(means - g_mean) / g_sd)),
                "max_sd_error_rel": float(np.max(np.abs(sds / g_sd - 1.0))),
                "max_log_evidence_error": float(np.max(np.abs(logz - g_logz)))}

    figures["peer"] = {
        "particles_version": run_peer.version, "N": n, "measurements": num_steps,
        "infomarl": report(ours), "particles_ibis": report(theirs),
        "exact": {"post_mean": g_mean.tolist(), "post_sd": g_sd.tolist(),
                  "log_evidence": float(g_logz), "grid_cells": 96**3,
                  "max_face_mass": faces},
    }
    figures["peer"]["speedup"] = (figures["peer"]["particles_ibis"]["median_wall_s"]
                                  / figures["peer"]["infomarl"]["median_wall_s"])


#: The time-to-accuracy releases: the true source ``(x, y, log_rate)`` of each, read along
#: the 300-step sweep of ``_release``. ``easy``: 27 readings above 3 mg/m^3 (3 noise sd);
#: ``few``: far downwind and weak, 3 such readings; ``sharp``: 0.95 m upwind of a sweep leg
#: and 3 m inside the prior's edge, so the plume's upwind cut-off and the prior's bound give
#: the posterior hard edges.
ACCURACY_RELEASES = {"easy": (30.0, 55.0, 0.5), "few": (80.0, 30.0, -0.5),
                     "sharp": (44.5, 97.0, 0.5)}
#: What "accurate" means (the issue's): every coordinate's posterior mean within 0.1 exact sd,
#: its sd within 5 %, the log-evidence within 0.5 nat of the exact grid posterior's.
ACCURACY_TOLERANCES = (0.1, 0.05, 0.5)


#: The ``FilterOptions`` the ``levers`` part compares (``docs/benchmarks.md``'s lever table).
LEVERS = {
    "default": {},
    "independent": {"move": "independent"},
    "steps_10_60": {"num_mcmc_steps": 10, "max_mcmc_steps": 60},
    "ess_0.7": {"ess_threshold": 0.7},
    "jump_tolerance_0.02": {"jump_tolerance": 0.02, "max_mcmc_steps": 60},
    "steps_30": {"num_mcmc_steps": 30, "max_mcmc_steps": None},
    "independent_steps_30": {"move": "independent", "num_mcmc_steps": 30,
                             "max_mcmc_steps": None},
    "steps_60": {"num_mcmc_steps": 60, "max_mcmc_steps": None},
}


def _accuracy_release(scenario, name, num_steps=300, reference_n=50_000):
    """``(xy, y, exact)`` of ``ACCURACY_RELEASES[name]``: the readings along the sweep and the
    exact posterior (its box from two of this filter's runs at ``reference_n``)."""
    lawn = jnp.asarray(lawnmower(num_steps), jnp.float32)
    y = scenario.simulate(jax.random.key(1), SourceParams(*ACCURACY_RELEASES[name]), lawn)
    ref = [_our_runner(scenario, lawn, y)(s, reference_n) for s in range(2)]
    return lawn, y, _exact_posterior(scenario, lawn, y, ref)


def _all_accurate(acc) -> bool:
    return all(a[0] <= ACCURACY_TOLERANCES[0] and a[1] <= ACCURACY_TOLERANCES[1]
               and a[2] <= ACCURACY_TOLERANCES[2] for a in acc)


def levers(scenario, figures, releases=("sharp", "few"), n=5000, seeds=4):
    """Each of ``LEVERS`` on the hard releases at one ``N``: the share of seeds accurate, the
    mean of each error and the median wall time."""
    out = {"N": n, "seeds": seeds, "releases": {}}
    for name in releases:
        xy, y, exact = _accuracy_release(scenario, name)
        rows_out = {}
        for label, kwargs in tqdm(LEVERS.items(), desc=f"levers ({name})", unit="option"):
            run = _our_runner(scenario, xy, y, pf.FilterOptions(**kwargs))
            rows = [run(s, n) for s in range(seeds)]
            acc = np.array(_accuracy(rows, exact))
            rows_out[label] = {
                "options": kwargs, "median_wall_s": float(np.median([r[0] for r in rows])),
                "accurate_share": float(np.mean([_all_accurate([a]) for a in acc])),
                "mean_error_in_exact_sd": float(acc[:, 0].mean()),
                "sd_error_rel": float(acc[:, 1].mean()),
                "log_evidence_error": float(acc[:, 2].mean())}
        out["releases"][name] = rows_out
    figures["levers"] = out


def time_to_accuracy(scenario, figures, seeds=3, ours_n=(1000, 2000, 5000, 10_000, 20_000,
                                                          50_000),
                     peer_n=(10_000, 20_000, 40_000), peer_seeds=2, stop_ratio=20.0,
                     num_steps=300):
    """The wall time each side needs to be accurate on each of ``ACCURACY_RELEASES``.

    For this filter, the smallest ``N`` of ``ours_n`` at which all ``seeds`` runs meet
    ``ACCURACY_TOLERANCES`` and their median wall time. For the peer (its default moves and
    its adaptive ones), ``peer_n`` in turn with ``peer_seeds`` runs each, until every run is
    accurate, or until its median wall time exceeds ``stop_ratio`` x this filter's
    time-to-accuracy (then the ratio is at least what was measured). Same process, same data,
    the exact grid posterior as the reference.
    """
    out = {"tolerances": {"mean_in_exact_sd": ACCURACY_TOLERANCES[0],
                          "sd_rel": ACCURACY_TOLERANCES[1], "log_evidence_nat":
                          ACCURACY_TOLERANCES[2]}, "releases": {}}
    for name, source in ACCURACY_RELEASES.items():
        # the reference: the exact posterior, its box from this filter's largest-N runs
        lawn, y, exact = _accuracy_release(scenario, name, num_steps, ours_n[-1])
        run_ours, run_peer = _our_runner(scenario, lawn, y), _peer_runner(scenario, lawn, y)
        rel = {"source": list(source), "detections_3sd": int(np.sum(np.asarray(y) > 3e-3)),
               "exact": {"post_mean": exact[0].tolist(), "post_sd": exact[1].tolist(),
                         "log_evidence": float(exact[2]), "max_face_mass": float(exact[3])},
               "infomarl": [], "particles_ibis": [], "particles_ibis_adaptive": []}

        t_ours = None
        for n in ours_n:
            rows = [run_ours(s, n) for s in range(seeds)]
            acc = _accuracy(rows, exact)
            rel["infomarl"].append({"N": n, "wall_s": [r[0] for r in rows], "accuracy": acc})
            if _all_accurate(acc):
                t_ours = float(np.median([r[0] for r in rows]))
                break
        rel["infomarl_time_to_accuracy_s"] = t_ours
        for label, adaptive in (("particles_ibis", False), ("particles_ibis_adaptive", True)):
            t_peer = None
            for n in peer_n:
                rows = [run_peer(s, n, adaptive) for s in range(peer_seeds)]
                acc = _accuracy(rows, exact)
                wall = float(np.median([r[0] for r in rows]))
                rel[label].append({"N": n, "wall_s": [r[0] for r in rows], "accuracy": acc})
                if _all_accurate(acc):
                    t_peer = wall
                    break
                if t_ours is not None and wall > stop_ratio * t_ours:
                    break
            rel[f"{label}_time_to_accuracy_s"] = t_peer
            last = rel[label][-1]
            rel[f"{label}_ratio"] = (
                (t_peer if t_peer is not None else float(np.median(last["wall_s"]))) / t_ours
                if t_ours else None)
            rel[f"{label}_ratio_is_lower_bound"] = t_peer is None
        out["releases"][name] = rel
        print(json.dumps({name: rel}), file=sys.stderr, flush=True)
    out["particles_version"] = run_peer.version
    figures["time_to_accuracy"] = out


def _filled_state(key, scenario, n, log_len):
    """A filter of ``n`` prior particles whose log holds ``log_len`` simulated measurements."""
    key_init, key_xy, key_y = jax.random.split(key, 3)
    state = pf.init(key_init, scenario, n, capacity=log_len)
    xy = jax.random.uniform(key_xy, (log_len, 2), minval=0.0, maxval=100.0)
    y = scenario.simulate(key_y, SourceParams(30.0, 55.0, 0.5), xy)
    log = state.log
    for t in range(log_len):
        log = log.append(xy[t], y[t])
    return state._replace(log=log), xy, y


def kernels(scenario, figures, per_eval):
    key = jax.random.key(0)
    # Reweighting only: a threshold no ESS falls under, one tempering stage (one jitted call,
    # so this includes the dispatch of a call).
    reweight = jax.jit(pf.build_kernel(ess_threshold=1e-9).step)
    for n in (10_000, 100_000):
        state, xy, y = _filled_state(key, scenario, n, 32)
        t = timeit(reweight, key, state, scenario, xy[0], y[0], repeat=20)
        figures[f"reweight_call_N{n}_ms"] = 1e3 * t["median_s"]

    # Resample-move: one stage that always resamples, K = 5 RWMH steps over a 300-long log.
    n, log_len, steps = 10_000, 300, 5
    move = jax.jit(pf.build_kernel(ess_threshold=1.0, max_tempering_stages=1,
                                   num_mcmc_steps=steps, max_mcmc_steps=None).step)
    state, xy, y = _filled_state(key, scenario, n, log_len)
    state = state._replace(log=state.log._replace(count=jnp.asarray(log_len - 1, jnp.int32)))
    t_move = timeit(move, key, state, scenario, xy[-1], y[-1], repeat=10)
    _, info = move(key, state, scenario, xy[-1], y[-1])
    assert bool(info.resampled)
    figures.update({
        "resample_move_N10000_log300_K5_ms": 1e3 * t_move["median_s"],
        "resample_move_over_K_floor": t_move["median_s"] / (steps * n * log_len * per_eval),
    })


def memory(figures):
    # Peak RSS of a filter of 10^6 particles (fresh process, so nothing else is counted).
    code = (
        "import resource, jax, jax.numpy as jnp\n"
        "from infomarl.experiments.demo import default_scenario\n"
        "from infomarl.inference import particle_filter as pf\n"
        "sc = default_scenario()\n"
        "s = pf.init(jax.random.key(0), sc, 1_000_000, capacity=64)\n"
        "k = jax.jit(pf.build_kernel().step)\n"
        "for t in range(3):\n"
        "    s, i = k(jax.random.key(t), s, sc, jnp.array([45.0, 55.0 + t]), 0.02)\n"
        "jax.block_until_ready(s)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    rss_kib = int(out.stdout.strip().splitlines()[-1])
    figures["peak_rss_N1e6_MB"] = rss_kib / 1024
    figures["peak_rss_target_MB"] = 2048


def no_nan(figures, cases_per_sensor=2500, n=64, num_updates=3):
    """The no-NaN property over ``4 x cases_per_sensor`` random cases (all four sensors,
    extreme plume parameters, measurement values and positions on/around the source);
    reports the number of cases with a non-finite belief, log-evidence or information gain."""
    from infomarl.plumes import (
        GaussianPlume,
        GaussianSensor,
        LogNormalSensor,
        PoissonSensor,
        Scenario,
        SourcePrior,
        ThresholdSensor,
    )

    sensors = {
        "gaussian": (GaussianSensor(sigma=1e-3, relative=0.1), (-1e6, 0.0, 1e-30, 1e6)),
        "lognormal": (LogNormalSensor(sigma=0.3, floor=1e-6), (1e-30, 1e-6, 1.0, 1e30)),
        "poisson": (PoissonSensor(dt=1.0, background=0.0), (0.0, 1.0, 1e6)),
        "threshold": (ThresholdSensor(threshold=1e-3, false_alarm=0.0, miss=0.0), (0.0, 1.0)),
    }
    rng = np.random.default_rng(0)
    step = pf.build_kernel().step
    failures, total = {}, 0
    for name, (sensor, extremes) in sensors.items():
        c = cases_per_sensor
        f32 = lambda a: jnp.asarray(a, jnp.float32)
        plume = GaussianPlume(
            wind_speed=f32(10 ** rng.uniform(-1.5, 1.7, c)),
            wind_direction=f32(rng.uniform(-np.pi, np.pi, c)), stability="C",
            release_height=f32(rng.choice([0.0, 2.0, 30.0], c)),
            sensor_height=f32(rng.choice([0.0, 1.5], c)),
            min_distance=f32(rng.choice([1e-3, 1.0], c)),
            upwind_taper=f32(rng.choice([0.0, 0.5], c)))
        mean = f32(rng.choice([-20.0, 0.0, 20.0], c))

        def one(key, plume, mean, offset, ys, sensor=sensor):
            sc = Scenario(plume, sensor, SourcePrior(((0.0, 100.0), (0.0, 100.0)), 0.0, 1.0))
            state = pf.init(key, sc, n, num_updates)
            particles = state.belief.particles._replace(
                log_rate=state.belief.particles.log_rate + mean)
            state = state._replace(belief=state.belief.__class__(particles,
                                                                 state.belief.log_weights))
            xy = jnp.stack([particles.x[0], particles.y[0]]) + offset
            ok = jnp.array(True)
            for t in range(num_updates):
                state, info = step(jax.random.fold_in(key, t), state, sc, xy, ys[t])
                lw = state.belief.log_weights
                ok &= (~jnp.any(jnp.isnan(lw)) & jnp.any(jnp.isfinite(lw))
                       & jnp.all(jnp.isfinite(state.belief.array()))
                       & jnp.isfinite(state.log_evidence) & jnp.isfinite(info.ess)
                       & jnp.isfinite(info.information_gain))
            return ok

        offsets = f32(rng.choice([0.0, 1e-4, -1e-4, 0.5, 1.0, 300.0], (c, 2)))
        ys = f32(rng.choice(extremes, (c, num_updates)))
        keys = jax.random.split(jax.random.key(7), c)
        ok = jax.jit(jax.vmap(one))(keys, plume, mean, offsets, ys)
        failures[name] = int(c - np.asarray(ok).sum())
        total += c
    figures["nonan_cases"] = total
    figures["nonan_failures"] = failures


def sbc(figures, num_releases=100, num_steps=1000, num_particles=256):
    """Simulation-based calibration over long clustered runs (see tests/inference/
    test_calibration.py): KS p-values of the PIT per parameter, and the 90 % central
    credible intervals' coverage of the true source."""
    from scipy import stats

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    from tests.inference.test_calibration import clustered_scenario, sbc_pit

    pit, _ = sbc_pit(jax.random.key(0), clustered_scenario(), num_releases, num_steps,
                     num_particles)
    figures["sbc_releases"], figures["sbc_steps"] = num_releases, num_steps
    figures["sbc_ks_p"] = {k: float(stats.kstest(pit[:, j], "uniform").pvalue)
                           for j, k in enumerate(("x", "y", "log_rate"))}
    figures["sbc_coverage_90"] = {k: float(np.mean((pit[:, j] > 0.05) & (pit[:, j] < 0.95)))
                                  for j, k in enumerate(("x", "y", "log_rate"))}


def main(parts=("ibis", "kernels", "memory", "nonan")) -> None:
    scenario = default_scenario()
    figures = {}
    if "nonan" in parts:
        no_nan(figures)
    if "sbc" in parts:
        sbc(figures)
    if "peer" in parts:
        peer(scenario, figures)
    if "accuracy" in parts:
        time_to_accuracy(scenario, figures)
    if "levers" in parts:
        levers(scenario, figures)
    if not {"ibis", "kernels"} & set(parts):
        emit("particle_filter", figures)
        return
    per_eval = ibis_comparable(scenario, figures)
    if "kernels" in parts:
        kernels(scenario, figures, per_eval)
    if "memory" in parts:
        memory(figures)
    figures["bench_process_rss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    figures["dtype"] = str(np.dtype(jnp.result_type(float)))
    emit("particle_filter", figures)


if __name__ == "__main__":
    main(tuple(sys.argv[1:]) or ("ibis", "kernels", "memory", "nonan"))
