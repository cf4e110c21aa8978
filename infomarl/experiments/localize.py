"""The 5-agent localization: three motion policies on the same release, with the figure."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from infomarl._validation import check_out_dir, check_positive_int
from infomarl.envs.plume_search import COMMUNICATION_MODES, PlumeSearch
from infomarl.experiments._common import plan_and_step
from infomarl.plumes.gaussian import GaussianPlume
from infomarl.plumes.puff import PuffPlume
from infomarl.plumes.scenarios import SCENARIOS, NamedScenario, get_scenario
from infomarl.plumes.sensors import IntermittentSensor
from infomarl.plumes.source import Scenario, SourceParams
from infomarl.policies.heuristics import (
    Heuristic,
    cost_weight_motion,
    info_gain_motion,
    random_motion,
)
from infomarl.tree import take

__all__ = ["LocalizeConfig", "POLICIES", "WORLDS", "SENSOR_MODES", "make_policy", "make_env",
           "make_advance", "run_policy", "run_localize", "sample_release", "summarize",
           "density_at", "puff_world", "robust_scenario"]

POLICIES = ("info", "cost", "random")
#: Where the readings come from: the scenario's own model, or an intermittent puff plume.
WORLDS = ("model", "puff")
#: The agents' sensor model: ``auto`` (robust in a puff world, plain otherwise), ``plain``
#: (the scenario's sensor) or ``robust`` (an ``IntermittentSensor`` fitted to the world).
SENSOR_MODES = ("auto", "plain", "robust")
#: Calibration releases (source known) the robust sensor is fitted on, and their readings:
#: 5 positions a second, uniform over the domain, for 300 s.
CALIBRATION_RELEASES, CALIBRATION_SECONDS, CALIBRATION_AGENTS = 10, 300, 5
RECORDS = ("positions", "measurements", "information_gain", "estimate_error", "distance",
           "messages", "above_background")


def make_policy(name: str) -> Heuristic:
    """``"info"`` (EIG), ``"cost"`` (cost-only) or ``"random"``."""
    if name == "info":
        return info_gain_motion()
    if name == "cost":
        return cost_weight_motion()
    if name == "random":
        return random_motion()
    raise ValueError(f"unknown `policy` {name!r}; choose from {POLICIES} or 'all'")


@dataclass(frozen=True)
class LocalizeConfig:
    """Settings of ``infomarl localize``, validated on construction.

    Attributes:
        num_agents: agents in the team.
        num_steps: steps per run (exactly this many are run).
        policies: which policies to run: names of :data:`POLICIES`, or one name, or
            ``"all"`` (stored as the tuple of names).
        seed: seed of the release, the agents' filters and the policies.
        num_particles: particles per agent.
        communication: ``"full"``, ``"range"`` or ``"none"``.
        scenario: a named scenario (:data:`infomarl.plumes.scenarios.SCENARIOS`).
        world: ``"model"`` (readings from the scenario's own plume and sensor) or ``"puff"``
            (an intermittent, meandering :class:`~infomarl.plumes.PuffPlume` with the
            scenario's wind, :func:`puff_world`, read by the scenario's sensor).
        sensor: the agents' sensor model, one of :data:`SENSOR_MODES`: ``"robust"`` is
            :func:`robust_scenario` (an ``IntermittentSensor`` fitted on calibration
            releases of the world, and in a puff world a plume that knows the wind's
            meander), ``"plain"`` the scenario's own; ``"auto"`` (default) is robust in a
            puff world, plain otherwise.
        message_loss: probability a message is lost.
        out: output folder (must not be an existing file).
        progress: show a progress bar.
        chunk: steps per jitted call (the progress bar's granularity).

    Raises:
        ValueError: a count that is not positive, an unknown policy, communication mode or
            scenario, a loss probability outside ``[0, 1]``, or ``out`` an existing file.
        TypeError: a count that is not an integer.
    """

    num_agents: int = 5
    num_steps: int = 300
    policies: tuple[str, ...] = POLICIES
    seed: int = 0
    num_particles: int = 1024
    communication: str = "full"
    scenario: str = "default"
    world: str = "model"
    sensor: str = "auto"
    message_loss: float = 0.0
    out: str = "results"
    progress: bool = True
    chunk: int = 25

    def __post_init__(self):
        for name in ("num_agents", "num_steps", "num_particles", "chunk"):
            check_positive_int(name, getattr(self, name))
        policies = self.policies
        if isinstance(policies, str):
            policies = POLICIES if policies == "all" else (policies,)
        policies = tuple(policies)
        if not policies:
            raise ValueError("`policies` must name at least one policy")
        for name in policies:
            if name not in POLICIES:
                raise ValueError(f"`policies`: unknown policy {name!r}; choose from {POLICIES} "
                                 "or 'all'")
        object.__setattr__(self, "policies", policies)
        if self.communication not in COMMUNICATION_MODES:
            raise ValueError(f"`communication` must be one of {COMMUNICATION_MODES}, got "
                             f"{self.communication!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"`scenario` must be one of {tuple(SCENARIOS)}, got "
                             f"{self.scenario!r}")
        if self.world not in WORLDS:
            raise ValueError(f"`world` must be one of {WORLDS}, got {self.world!r}")
        if self.sensor not in SENSOR_MODES:
            raise ValueError(f"`sensor` must be one of {SENSOR_MODES}, got {self.sensor!r}")
        if self.world == "puff" and not isinstance(get_scenario(self.scenario).scenario.plume,
                                                   GaussianPlume):
            raise ValueError(f"`world` 'puff' needs a Gaussian-plume scenario; "
                             f"{self.scenario!r} is not one")
        if not 0.0 <= self.message_loss <= 1.0:
            raise ValueError(f"`message_loss` must be a probability in [0, 1], got "
                             f"{self.message_loss!r}")
        check_out_dir("out", self.out)


def make_env(named: NamedScenario | str, num_agents: int, num_steps: int, *,
             num_particles: int = 1024, communication: str = "full",
             message_loss: float = 0.0, scenario: Scenario | None = None,
             **kwargs) -> PlumeSearch:
    """The ``PlumeSearch`` of a named scenario (its start layout, speed and radio range);
    ``scenario`` replaces the agents' models (e.g. :func:`robust_scenario`), ``kwargs`` go
    to ``PlumeSearch`` (e.g. ``world=puff_world(named)``)."""
    named = get_scenario(named) if isinstance(named, str) else named
    scenario = named.scenario if scenario is None else scenario
    return PlumeSearch(scenario, num_agents, num_steps, num_particles=num_particles,
                       communication=communication, comm_range=named.comm_range,
                       message_loss=message_loss, max_speed=named.max_speed,
                       start=named.start, **kwargs)


def puff_world(named: NamedScenario) -> PuffPlume:
    """The puff world of a Gaussian-plume scenario: :class:`PuffPlume`'s defaults (puffs at
    10/s, a direction meandering with sd 0.15 rad over 30 s) with the scenario's mean wind
    and heights."""
    plume = named.scenario.plume
    if not isinstance(plume, GaussianPlume):
        raise ValueError(f"a puff world needs a GaussianPlume scenario, got "
                         f"{type(plume).__name__}")
    return PuffPlume(wind_speed=plume.wind_speed, wind_direction=plume.wind_direction,
                     release_height=plume.release_height, sensor_height=plume.sensor_height)


def robust_scenario(key, named: NamedScenario, world: PuffPlume | None) -> Scenario:
    """The scenario of agents that expect an intermittent plume: an ``IntermittentSensor``
    around the scenario's sensor, fitted (:meth:`IntermittentSensor.fit`) on
    :data:`CALIBRATION_RELEASES` releases of ``world`` (``None``: the scenario's own model)
    whose sources are known, and in a puff world a Gaussian plume widened by the wind's
    meander (``wind_direction_sd`` and ``wind_direction_time`` of the world, what a wind
    vane beside the team measures).

    Args:
        key: PRNG key of the calibration releases (keep it apart from the evaluated ones).
        named: the named scenario.
        world: the puff world, or ``None``.
    """
    scenario = named.scenario
    plume = scenario.plume
    if world is not None:
        plume = eqx.tree_at(lambda p: (p.wind_direction_sd, p.wind_direction_time), plume,
                            (world.meander_sd, world.meander_time))
    prior = scenario.prior

    @jax.jit
    def readings(key):
        key_src, key_xy, key_world, key_noise = jax.random.split(key, 4)
        source = sample_release(key_src, named)
        xy = jax.random.uniform(key_xy, (CALIBRATION_SECONDS, CALIBRATION_AGENTS, 2),
                                minval=prior.lo, maxval=prior.hi)
        if world is None:
            conc = scenario.plume.mean(source, xy)
        else:
            conc = world.simulate(key_world, source, xy)
        return plume.mean(source, xy), scenario.sensor.sample(key_noise, conc)

    means, ys = zip(*(readings(k) for k in jax.random.split(key, CALIBRATION_RELEASES)),
                    strict=True)
    sensor = IntermittentSensor.fit(scenario.sensor, np.concatenate([np.ravel(m) for m in means]),
                                    np.concatenate([np.ravel(y) for y in ys]))
    return Scenario(plume, sensor, prior)


def make_advance(env: PlumeSearch, policy: Heuristic, chunk: int):
    """A jitted ``advance(key, state, num_valid) -> (state, records)`` running up to ``chunk``
    steps of a policy (the first ``num_valid`` of them; the rest leave the state as it is).

    The policy sees only ``env.agent_views(state)``; the targets it announces go to the env,
    which delivers them over the graph and counts them as messages. Build it once per
    (env, policy) and reuse it across seeds: it compiles on the first call.
    """
    chunk = check_positive_int("chunk", chunk)

    @jax.jit
    def advance(key, state, num_valid):
        def one(state, k):
            _, state, _, _, info = plan_and_step(env, policy, k, state, announce=True)
            return state, (state.positions, state.last_measurement, info["information_gain"],
                           info["estimate_error"], info["distance"], info["messages"],
                           info["above_background"])

        def body(state, xs):
            i, k = xs
            new, rec = one(state, k)
            keep = i < num_valid
            state = jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, state)
            return state, rec

        return jax.lax.scan(body, state, (jnp.arange(chunk), jax.random.split(key, chunk)))

    return advance


def run_policy(key, env: PlumeSearch, policy: Heuristic, source: SourceParams,
               num_steps: int, chunk: int = 25, progress=None, advance=None) -> dict:
    """Run one policy for exactly ``num_steps`` from ``env.reset(key, source)``.

    Args:
        advance: a :func:`make_advance` function to reuse (built here when ``None``).

    Returns numpy arrays: ``positions [T + 1, A, 2]``, ``measurements [T, A]``,
    ``information_gain [T, A]``, ``estimate_error [T, A]``, ``distance [T, A]``,
    ``messages [T, A]`` (cumulative), ``above_background [T, A]``, the final ``state``
    (after exactly ``T`` steps) and ``compile_s`` / ``run_s`` timings (``compile_s``
    includes the first chunk).
    """
    key_reset, key_run = jax.random.split(key)
    _, state = env.reset(key_reset, source)
    positions0 = np.asarray(state.positions)[None]
    if advance is None:
        advance = make_advance(env, policy, chunk)

    records, start = [], time.perf_counter()
    compile_s = None
    num_chunks = -(-num_steps // chunk)
    for c, k in enumerate(jax.random.split(key_run, num_chunks)):
        valid = min(chunk, num_steps - c * chunk)
        state, rec = advance(k, state, jnp.int32(valid))
        jax.block_until_ready(rec)
        if compile_s is None:
            compile_s = time.perf_counter() - start
        records.append([np.asarray(r)[:valid] for r in rec])
        if progress is not None:
            progress.update(valid)
    run_s = time.perf_counter() - start - compile_s
    cat = {name: np.concatenate([r[i] for r in records])
           for i, name in enumerate(RECORDS)}
    cat["positions"] = np.concatenate([positions0, cat["positions"]])
    return cat | {"state": state, "compile_s": compile_s, "run_s": run_s}


def density_at(xy: np.ndarray, weights: np.ndarray, point: np.ndarray) -> float:
    """Weighted Gaussian kernel density (per m^2) of particle positions ``xy[N, 2]`` at
    ``point[2]``: Scott's bandwidth ``ESS^(-1/6)`` times the weighted covariance."""
    w = np.asarray(weights, float)
    w = w / w.sum()
    xy = np.asarray(xy, float)
    mean = w @ xy
    cov = (xy - mean).T @ ((xy - mean) * w[:, None]) + 1e-9 * np.eye(2)
    ess = 1.0 / np.sum(w ** 2)
    h2 = ess ** (-2.0 / 6.0) * cov
    inv = np.linalg.inv(h2)
    d = np.asarray(point, float) - xy
    quad = np.einsum("ni,ij,nj->n", d, inv, d)
    norm = 2 * np.pi * np.sqrt(np.linalg.det(h2))
    return float(np.sum(w * np.exp(-0.5 * quad)) / norm)


def summarize(run: dict, threshold_m: float = 5.0, source: SourceParams | None = None) -> dict:
    """Per-policy figures of a run (team = sum or mean over agents, as named).

    With ``source``, also the final posterior entropy (nats, the Gaussian entropy of each
    agent's 3-D belief covariance — a volume measure that stays finite for the concentrated,
    resampled particle sets of a long run, where a k-NN estimate meets duplicates — mean over
    agents) and the posterior density at the true source position (per m^2, kernel
    estimate, mean over agents).
    """
    from infomarl.inference.information import entropy

    gain = run["information_gain"].sum(axis=1)  # team gain per step (nats)
    err = run["estimate_error"].mean(axis=1)
    below = np.nonzero(err < threshold_m)[0]
    out = {
        "cumulative_information_gain_nats": float(gain.sum()),
        "mean_step_information_gain_last100_nats": float(gain[-100:].mean()),
        "final_estimate_error_m": float(err[-1]),
        "steps_to_error_below_5m": int(below[0]) + 1 if below.size else None,
        "distance_travelled_m": float(run["distance"][-1].sum()),
        "messages": int(run["messages"][-1].sum()),
        "fraction_above_background": float(run["above_background"].mean()),
        "compile_s": run["compile_s"],
        "run_s": run["run_s"],
    }
    if source is not None:
        beliefs = run["state"].filters.belief
        num = beliefs.log_weights.shape[0]
        ents, dens = [], []
        for a in range(num):
            b = take(beliefs, a)
            ents.append(float(entropy(b, "gaussian")))
            dens.append(density_at(np.asarray(b.array())[:, :2], np.asarray(b.weights()),
                                   np.array([float(source.x), float(source.y)])))
        out["final_entropy_nats"] = float(np.mean(ents))
        out["density_at_source_per_m2"] = float(np.mean(dens))
    return out


def sample_release(key, named: NamedScenario | None = None) -> SourceParams:
    """A release drawn uniformly from the named scenario's ``release_box`` (default:
    ``"default"``'s x in [10, 60] m, y in [20, 80] m), ``log_rate`` within 0.5 of the prior
    mean, so that there is a plume inside the domain."""
    named = get_scenario("default") if named is None else named
    if not isinstance(named, NamedScenario):
        raise TypeError("`named` must be a NamedScenario (see plumes.scenarios.get_scenario)")
    (x0, x1), (y0, y1) = named.release_box
    u = jax.random.uniform(key, (3,))
    prior = named.scenario.prior
    return SourceParams(x0 + (x1 - x0) * u[0], y0 + (y1 - y0) * u[1],
                        prior.log_rate_mean + 0.5 * (2 * u[2] - 1))


def run_localize(config: LocalizeConfig = LocalizeConfig()) -> dict:
    """Run the policies on one release; write ``localize.png`` and ``summary.json``.

    Returns:
        The summary dictionary.
    """
    from infomarl.plotting import plot_localization

    named = get_scenario(config.scenario)
    key = jax.random.key(config.seed)
    key_src, key_runs = jax.random.split(key)
    world = puff_world(named) if config.world == "puff" else None
    robust = config.sensor == "robust" or (config.sensor == "auto" and world is not None)
    scenario = (robust_scenario(jax.random.fold_in(key, 2), named, world) if robust
                else named.scenario)
    env = make_env(named, config.num_agents, config.num_steps,
                   num_particles=config.num_particles, communication=config.communication,
                   message_loss=config.message_loss, scenario=scenario, world=world)
    source = sample_release(key_src, named)
    runs = {}
    total = config.num_steps * len(config.policies)
    with tqdm(total=total, desc="localize", disable=not config.progress, unit="step") as bar:
        for name in config.policies:
            bar.set_postfix(policy=name)
            # Same release, same start, same filter seeds: only the policy differs.
            runs[name] = run_policy(key_runs, env, make_policy(name), source, config.num_steps,
                                    config.chunk, bar)
    summary = {"config": asdict(config),
               "sensor": {k: float(getattr(scenario.sensor, k)) for k in (
                   "intermittency", "spread", "stray", "stray_level")} if robust else "plain",
               "source": {"x": float(source.x), "y": float(source.y),
                          "log_rate": float(source.log_rate)},
               "policies": {name: summarize(run, source=source) for name, run in runs.items()}}
    if "info" in runs and "random" in runs:
        info, rnd = summary["policies"]["info"], summary["policies"]["random"]
        summary["info_over_random_information_gain"] = (
            info["cumulative_information_gain_nats"]
            / max(rnd["cumulative_information_gain_nats"], 1e-12))
        summary["posterior_volume_ratio_random_over_info"] = float(np.exp(
            rnd["final_entropy_nats"] - info["final_entropy_nats"]))
    out = check_out_dir("out", config.out, create=True)
    first = config.policies[0]
    final = runs[first]["state"]
    belief = take(final.filters.belief, 0)
    instrument = env.world_sensor if env.world_sensor is not None else scenario.sensor
    noise = np.asarray(instrument.noise_std(jnp.asarray(runs[first]["measurements"])))
    png = plot_localization(
        out / "localize.png", bounds=np.asarray(scenario.prior.bounds), runs=runs,
        track_policy=first, particles=np.asarray(belief.array()),
        weights=np.asarray(belief.weights()),
        truth=np.array([float(source.x), float(source.y)]), noise_std=noise)
    summary["figure"] = str(png)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
