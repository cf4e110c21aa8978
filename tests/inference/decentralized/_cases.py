"""Shared cases of the decentralized tests: a plume and a linear-Gaussian scenario, a survey."""

import jax
import jax.numpy as jnp
import numpy as np

from infomarl.plumes import GaussianPlume, GaussianSensor, Scenario, SourceParams, SourcePrior
from tests.inference._models import LinearRatePlume

PRIOR = SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.5, log_rate_std=1.0)
SOURCE = SourceParams(jnp.float32(30.0), jnp.float32(55.0), jnp.float32(0.0))


def plume_scenario():
    # Slightly unstable (C) 3 m/s wind towards +x; 1 mg/m^3 noise floor + 10 % relative noise.
    return Scenario(GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="C"),
                    GaussianSensor(sigma=1e-3, relative=0.1),
                    SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.0,
                                log_rate_std=1.0))


def linear_scenario():
    """``y = xy[0] * log_rate + N(0, 0.5^2)``, prior ``log_rate ~ N(0.5, 1)``: exact Gaussian."""
    return Scenario(LinearRatePlume(), GaussianSensor(sigma=0.5), PRIOR)


def survey(t, num_agents, num_steps):
    """Crosswind sweeps at fixed downwind distances: every lane crosses the plume once."""
    xs = np.linspace(95, 35, num_agents)
    return jnp.asarray(np.stack([xs, np.full(num_agents, 100 * (t + 0.5) / num_steps)], -1),
                       jnp.float32)


def run_team(scheme, scenario, graph_at, num_agents, num_particles, num_steps, seed=0):
    """``num_steps`` jitted team steps of the survey; returns the team and each step's info."""
    team = scheme.init(jax.random.key(seed), num_agents, num_particles,
                       num_steps * num_agents)
    step = jax.jit(scheme.step)
    infos = []
    for t in range(num_steps):
        xy = survey(t, num_agents, num_steps)
        y = scenario.simulate(jax.random.key(1000 + t), SOURCE, xy)
        team, info = step(jax.random.key(100 * seed + t), team, graph_at(t), xy, y)
        infos.append(info)
    return team, infos
