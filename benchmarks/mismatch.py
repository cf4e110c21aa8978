"""Model mismatch: the filter believes a Gaussian plume while the world is an intermittent,
meandering puff plume.

For each of ``MISMATCH_RELEASES`` releases (release ``r`` draws everything from
``jax.random.fold_in(key(0), r)``): a source uniform in the default scenario's release box
(``(10, 60) x (20, 80)`` m, ``log_rate`` uniform within 0.5 of the prior mean), and 5 agents'
worth of readings: 5 positions a second, uniform over the 100 m x 100 m domain, for 300 s
(1 500 readings). The *world* is :class:`~infomarl.plumes.puff.PuffPlume` with its defaults
(puffs at 10/s, a 3 m/s wind towards +x whose direction meanders with sd 0.15 rad over 30 s,
60 s of spin-up), read instantaneously; the *filter* believes ``get_scenario("default")``'s
plume: the class-C Gaussian plume of the same mean wind (3 m/s towards +x). The puffs' own
long-time average, ``PuffPlume.mean``, is within a factor 1.8 of that plume's centreline from
20 to 80 m downwind, so the mismatch is mostly intermittency, not a wrong mean.

Each built-in continuous or binary sensor reads the same concentrations, its parameters set
from the default scenario's sensor (1 mg/m^3 noise floor, 10 % relative noise):
``GaussianSensor(1e-3, relative=0.1)``, ``LogNormalSensor(sigma=0.1, floor=1e-3)``,
``ThresholdSensor(threshold=1e-3)`` (false alarm and miss 1 %). The noise of a reading is the
sensor's own, so the sensor model is right and only the plume is wrong. A particle filter of
``MISMATCH_PARTICLES`` (2 048) particles assimilates the 5 readings of each second jointly
(``build_kernel().step``, one ``lax.scan`` over the 300 s). The control (*matched*) runs the
same filter on readings drawn from the filter's own model at the same positions with the same
noise draws.

Each sensor is also run as a *robust* model, :class:`~infomarl.plumes.IntermittentSensor`
around it, its four numbers fitted (:meth:`IntermittentSensor.fit`) on ``CALIBRATION``
(10) separate *training* releases (indices 1000-1009, the true source known, as a tracer
trial at the site would give) and then held fixed for the evaluated releases 0-49. Models:

- ``plain``: the sensor itself, the default scenario's Gaussian plume;
- ``robust``: the fitted ``IntermittentSensor``, the same plume;
- ``meander``: the fitted ``IntermittentSensor`` on a plume that also knows the wind's
  direction statistics, ``GaussianPlume(wind_direction_sd=0.15, wind_direction_time=30)``
  (what a wind vane beside the team measures; the puff world's meander), fitted against
  that plume;
- ``coarsened`` (not in the default list): *site-calibrated*, as a team would set it up at
  a site from its wind vane and tracer releases. In the puff world, ``meander``'s plume and
  fitted sensor inside a :class:`~infomarl.plumes.CoarsenedSensor` whose weight (a power on
  the likelihood: the readings share the meander's error, so each counts as a fraction of
  an independent one) is set by
  :func:`~infomarl.inference.diagnostics.coarsening_weight` from the filter's posteriors on
  the same 10 training releases (``MISMATCH_WEIGHT_ROUNDS``, default 2, rounds: run at the
  current weight, recompute). In the matched world, everything is calibrated on the
  matched world's own training releases instead: the plain plume (the vane sees no meander),
  the sensor fitted to Gaussian-plume readings, the weight from those releases.

The matched control of ``plain``, ``robust`` and ``meander`` reads the same plain
Gaussian-plume data as ``plain``'s (the filter's own model, the sensor's noise) with the
model fitted in the puff world, so it shows what robustness costs when the plume *is* the
model but the fit came from elsewhere; ``coarsened``'s shows what it costs when the team
calibrates where it works.

Reported per model, sensor and world: the median distance (m) from the posterior mean of (x, y) to
the source, the median posterior sd (sqrt of the trace of the (x, y) covariance, m), and the
90 % coverage of the source by two regions of the (x, y) posterior: ``hpd`` the
highest-density region of a weighted Gaussian kernel density of the particles (the rank rule
of ``benchmarks/coverage.py``), and ``gaussian`` the ellipse of the weighted mean and
covariance (chi-square, 2 dof). Over 50 releases a calibrated posterior covers in 90 +- 4 %
(binomial sd). Also: the fraction of readings above 1 mg/m^3 and the updates the filter
rejected as outliers.

Run: ``python -m benchmarks mismatch`` or ``python benchmarks/mismatch.py`` (environment:
``MISMATCH_RELEASES`` (default 50), ``MISMATCH_PARTICLES`` (2048), ``MISMATCH_FIRST`` (first
release index, 0), ``MISMATCH_MODELS`` (comma-separated, default ``plain,robust,meander``),
``MISMATCH_SENSORS`` (default ``gaussian,lognormal,threshold``), ``MISMATCH_WEIGHT`` (a probe,
default 1: the ``robust`` and ``meander`` models' log-likelihood multiplied by this fixed
power; ``coarsened`` sets its own), ``MISMATCH_WEIGHT_ROUNDS``). Prints one JSON line, with
the per-release figures, so that runs over consecutive chunks of releases pool into one. On
a loaded 2-core CPU about 10-20 s a release for each plain model, sensor and world, and
30-60 s for each robust one (its likelihood has 17 components).
"""

from __future__ import annotations

import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from benchmarks._common import emit
from benchmarks.coverage import rank_and_cover
from infomarl.inference import particle_filter as pf
from infomarl.inference.diagnostics import coarsening_weight
from infomarl.plumes import (
    CoarsenedSensor,
    GaussianSensor,
    IntermittentSensor,
    LogNormalSensor,
    Scenario,
    SourceParams,
    ThresholdSensor,
    get_scenario,
)
from infomarl.plumes.puff import PuffPlume

NUM_RELEASES = int(os.environ.get("MISMATCH_RELEASES", "50"))
NUM_PARTICLES = int(os.environ.get("MISMATCH_PARTICLES", "2048"))
FIRST = int(os.environ.get("MISMATCH_FIRST", "0"))
MODELS = os.environ.get("MISMATCH_MODELS", "plain,robust,meander").split(",")
CALIBRATION = 10  # training releases 1000 .. 1009 for the robust sensors' fit
WEIGHT = float(os.environ.get("MISMATCH_WEIGHT", "1"))
#: Rounds of the coarsened model's weight calibration (each: the filter on every calibration
#: release at the current weight, then ``coarsening_weight``).
WEIGHT_ROUNDS = int(os.environ.get("MISMATCH_WEIGHT_ROUNDS", "2"))


class _Tempered(IntermittentSensor):
    """The probe of ``MISMATCH_WEIGHT``: the fitted sensor's log-likelihood times ``WEIGHT``."""

    def log_likelihood(self, y, mean):
        return WEIGHT * super().log_likelihood(y, mean)
SECONDS, AGENTS, SPIN_UP_S = 300, 5, 60.0
DETECTION = 1e-3  # g/m^3: the default sensor's noise floor

SENSORS = {
    "gaussian": GaussianSensor(sigma=1e-3, relative=0.1),
    "lognormal": LogNormalSensor(sigma=0.1, floor=1e-3),
    "threshold": ThresholdSensor(threshold=1e-3, false_alarm=0.01, miss=0.01),
}
SENSORS = {k: SENSORS[k] for k in os.environ.get("MISMATCH_SENSORS", ",".join(SENSORS)).split(",")}


def meander_plume(plume):
    """The Gaussian plume that also knows the puff world's wind direction statistics."""
    world = PuffPlume()
    return eqx.tree_at(lambda p: (p.wind_direction_sd, p.wind_direction_time), plume,
                       (world.meander_sd, world.meander_time))


def _calibration_release(named, draw, r, world):
    """Training release ``r``: ``(source, xy, readings' concentrations, key_noise, key_filter)``
    in the ``world`` (``"puff"`` or ``"matched"``, the default scenario's Gaussian plume)."""
    key_world, key_noise, key_filter = jax.random.split(
        jax.random.fold_in(jax.random.key(0), r), 3)
    source, xy, puff = draw(key_world)
    conc = puff if world == "puff" else named.scenario.plume.concentration(source, xy)
    return source, xy, conc, key_noise, key_filter


def calibrate(named, draw, plume, sensor, world="puff") -> IntermittentSensor:
    """``IntermittentSensor.fit`` on the training releases 1000 .. 1009 (source known) of the
    ``world``."""
    means, ys = [], []
    for r in range(1000, 1000 + CALIBRATION):
        source, xy, conc, key_noise, _ = _calibration_release(named, draw, r, world)
        means.append(np.asarray(plume.mean(source, xy)).ravel())
        ys.append(np.asarray(sensor.sample(key_noise, conc)).ravel())
    return IntermittentSensor.fit(sensor, np.concatenate(means), np.concatenate(ys))


def calibrate_weight(named, draw, plume, sensor, base, world="puff") -> tuple[float, list]:
    """The ``CoarsenedSensor`` weight of ``sensor`` on ``plume`` from the training releases of
    the ``world`` (readings drawn with ``base``): ``WEIGHT_ROUNDS`` rounds of the filter on
    every release at the current weight, then :func:`coarsening_weight` of the (x, y)
    posteriors' errors and covariances. Returns the weight and its value after each round."""
    weight, trace = 1.0, []
    for _ in range(WEIGHT_ROUNDS):
        model = CoarsenedSensor(sensor, weight) if weight < 1.0 else sensor
        run = make_filter(Scenario(plume, model, named.scenario.prior))
        errors, covs = [], []
        for r in range(1000, 1000 + CALIBRATION):
            source, xy, conc, key_noise, key_filter = _calibration_release(named, draw, r,
                                                                           world)
            state, _ = run(key_filter, xy, base.sample(key_noise, conc))
            mean, cov = _xy_moments(state.belief)
            errors.append(mean - np.array([float(source.x), float(source.y)]))
            covs.append(cov + 1e-12 * np.eye(2))
        weight = coarsening_weight(np.array(errors), np.array(covs), current=weight)
        trace.append(weight)
        if weight == 1.0:  # calibrated at full weight: further rounds change nothing
            break
    return weight, trace


def release(key, named):
    """The source, positions ``[T, A, 2]`` and the puff world's concentrations ``[T, A]``."""
    key_src, key_rate, key_xy, key_world = jax.random.split(key, 4)
    (x_lo, x_hi), (y_lo, y_hi) = named.release_box
    lo, hi = jnp.asarray([x_lo, y_lo]), jnp.asarray([x_hi, y_hi])
    xy0 = jax.random.uniform(key_src, (2,), minval=lo, maxval=hi)
    prior = named.scenario.prior
    log_rate = prior.log_rate_mean + jax.random.uniform(key_rate, (), minval=-0.5, maxval=0.5)
    source = SourceParams(xy0[0], xy0[1], log_rate)
    xy = jax.random.uniform(key_xy, (SECONDS, AGENTS, 2), minval=prior.lo, maxval=prior.hi)
    world = PuffPlume()
    puff = world.simulate(key_world, source, xy, spin_up_s=SPIN_UP_S)
    return source, xy, puff


def make_filter(scenario):
    """``run(key, xy[T, A, 2], y[T, A]) -> (final FilterState, outliers)``, jitted."""
    step = pf.build_kernel(pf.FilterOptions()).step

    @jax.jit
    def run(key, xy, y):
        key_init, key_run = jax.random.split(key)
        state = pf.init(key_init, scenario, NUM_PARTICLES, SECONDS * AGENTS)

        def body(state, inputs):
            k, xy_t, y_t = inputs
            state, info = step(k, state, scenario, xy_t, y_t)
            return state, info.outlier

        state, outliers = jax.lax.scan(body, state, (jax.random.split(key_run, SECONDS), xy, y))
        return state, jnp.sum(outliers)

    return run


def _xy_moments(belief) -> tuple[np.ndarray, np.ndarray]:
    """The weighted mean ``[2]`` and covariance ``[2, 2]`` of the particles' (x, y), float64."""
    params = np.asarray(belief.array(), np.float64)
    w = np.asarray(belief.weights(), np.float64)
    w = w / w.sum()
    xy = params[:, :2]
    mean = w @ xy
    return mean, (xy - mean).T @ ((xy - mean) * w[:, None])


def summarize(belief, source) -> tuple[float, float, bool, bool]:
    """``(error m, posterior sd m, inside the 90 % HPD region, inside the 90 % ellipse)``."""
    params = np.asarray(belief.array(), np.float64)
    w = np.asarray(belief.weights(), np.float64)
    w = w / w.sum()
    xy = params[:, :2]
    truth = np.array([float(source.x), float(source.y)])
    mean, cov = _xy_moments(belief)
    rank, inside_ellipse = rank_and_cover(xy, w, truth)
    return float(np.linalg.norm(mean - truth)), float(np.sqrt(np.trace(cov))), rank < 0.9, \
        bool(inside_ellipse)


def main() -> None:
    named = get_scenario("default")
    gaussian_plume = named.scenario.plume
    draw = jax.jit(lambda key: release(key, named))
    worlds = ("puff", "matched")
    scenarios, fitted = {}, {}
    for model in MODELS:
        for name, base in SENSORS.items():
            for world in worlds:
                if model == "coarsened":
                    # site-calibrated: the plume of the site's wind statistics, the sensor
                    # fitted and the weight set on the site's own training releases
                    plume = meander_plume(gaussian_plume) if world == "puff" else gaussian_plume
                    sensor = calibrate(named, draw, plume, base, world)
                    weight, trace = calibrate_weight(named, draw, plume, sensor, base, world)
                    fitted[f"{name}_{model}_{world}"] = {
                        **{k: float(getattr(sensor, k)) for k in (
                            "intermittency", "spread", "stray", "stray_level")},
                        "weight": weight, "weight_rounds": trace}
                    sensor = CoarsenedSensor(sensor, weight)
                else:
                    plume = meander_plume(gaussian_plume) if model == "meander" \
                        else gaussian_plume
                    sensor = base
                    if model != "plain":
                        sensor = calibrate(named, draw, plume, base)
                        fitted[f"{name}_{model}"] = {k: float(getattr(sensor, k)) for k in (
                            "intermittency", "spread", "stray", "stray_level")}
                        if WEIGHT != 1.0:
                            sensor = _Tempered(sensor.base, sensor.intermittency,
                                               sensor.spread, sensor.stray,
                                               sensor.stray_level, sensor.nodes)
                scenarios[(model, name, world)] = Scenario(plume, sensor, named.scenario.prior)
    runs = {k: make_filter(sc) for k, sc in scenarios.items()}
    rows = {k: [] for k in scenarios}
    outliers = dict.fromkeys(rows, 0)
    detected = {"puff": [], "matched": []}
    start = time.perf_counter()
    for r in tqdm(range(FIRST, FIRST + NUM_RELEASES), desc="mismatch", unit="release"):
        key = jax.random.fold_in(jax.random.key(0), r)
        key_world, key_noise, key_filter = jax.random.split(key, 3)
        source, xy, puff = draw(key_world)
        matched = gaussian_plume.concentration(source, xy)
        detected["puff"].append(float(jnp.mean(puff > DETECTION)))
        detected["matched"].append(float(jnp.mean(matched > DETECTION)))
        for name, sensor in SENSORS.items():
            key_sensor = jax.random.fold_in(key_noise, len(name))
            for world, conc in (("puff", puff), ("matched", matched)):
                y = sensor.sample(key_sensor, conc)  # the same noise draws in both worlds
                for model in MODELS:
                    state, n_out = runs[(model, name, world)](key_filter, xy, y)
                    rows[(model, name, world)].append(summarize(state.belief, source))
                    outliers[(model, name, world)] += int(n_out)
    wall = time.perf_counter() - start
    figures = {"releases": NUM_RELEASES, "first": FIRST, "particles": NUM_PARTICLES,
               "seconds": SECONDS, "agents": AGENTS, "wall_s": wall, "fitted": fitted,
               "weight": WEIGHT,
               "readings_above_1mg_puff": float(np.mean(detected["puff"])),
               "readings_above_1mg_matched": float(np.mean(detected["matched"])),
               "coverage_region": "hpd: weighted Gaussian KDE of the particles' (x, y); "
                                  "gaussian: 90 % ellipse of their mean and covariance"}
    for (model, name, world), values in rows.items():
        err, sd, hpd, ellipse = (np.asarray(v) for v in zip(*values, strict=True))
        label = f"{name}_{world}" if model == "plain" else f"{name}_{model}_{world}"
        figures[label] = {
            "median_error_m": float(np.median(err)),
            "median_posterior_sd_m": float(np.median(sd)),
            "hpd_coverage_90": float(np.mean(hpd)),
            "gaussian_coverage_90": float(np.mean(ellipse)),
            "median_error_over_sd": float(np.median(err / sd)),
            "outlier_updates": outliers[(model, name, world)],
            # per release, in order: to pool runs made in chunks (``MISMATCH_FIRST``)
            "per_release": {"error_m": np.round(err, 4).tolist(),
                            "sd_m": np.round(sd, 4).tolist(),
                            "hpd": hpd.astype(int).tolist(),
                            "gaussian": ellipse.astype(int).tolist()},
        }
    emit("mismatch", figures)


if __name__ == "__main__":
    main()
