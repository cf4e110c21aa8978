"""Decentralized fusion: cost per team step vs team size, faults, consensus rounds, sharding.

* Time per team step (float32, CPU, after compilation; the mean over a jitted ``scan`` of
  ``STEPS`` steps of crosswind sweeps, so resample-moves are included as they happen) for
  A = 5, 20, 100 agents x 1024 particles, per scheme, on a ring where each agent hears its
  two neighbours on each side (degree 4: the local work is linear in A, the messages
  proportional to the edges), with messages and floats sent per step. A complete graph at
  A = 5 and the centralized filter (one filter given everything) for reference.
* Faults (5 agents, complete graph): final error of the survivors with 0 / 30 / 60 % message
  loss and with 2 of 5 agents failing halfway, per scheme, over seeds.
* Likelihood consensus: disagreement with the centralized posterior against gossip rounds
  (ring of 5 and the plume), with a PNG.
* Consensus Monte Carlo: error of the combined mean, in posterior sd, against full-data NUTS
  on a Gaussian case and on the plume (where subposteriors are non-Gaussian).
* Sharding: the A = 20 / 100 sharing step on 4 forced host devices vs 1 (a subprocess).

Prints one JSON line; writes ``results/decentralized.png``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from benchmarks._common import emit
from infomarl.experiments.demo import default_scenario
from infomarl.inference import decentralized as dc
from infomarl.inference import particle_filter as pf
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes import SourceParams

STEPS = 20
NUM_PARTICLES = 1024
SOURCE = SourceParams(jnp.float32(30.0), jnp.float32(55.0), jnp.float32(0.0))
OUT = Path(os.environ.get("INFOMARL_BENCH_OUT", "results"))


def survey(num_agents: int, num_steps: int) -> jax.Array:
    """``[T, A, 2]`` crosswind sweeps on lanes at x = 35..95 m (downwind of the source)."""
    lanes = jnp.linspace(95.0, 35.0, num_agents)
    ys = 100.0 * (jnp.arange(num_steps) + 0.5) / num_steps
    return jnp.stack([jnp.broadcast_to(lanes, (num_steps, num_agents)),
                      jnp.broadcast_to(ys[:, None], (num_steps, num_agents))], -1)


def data(scenario, num_agents, num_steps, seed=0):
    xy = survey(num_agents, num_steps)
    y = jax.vmap(lambda k, p: scenario.simulate(k, SOURCE, p))(
        jax.random.split(jax.random.key(1000 + seed), num_steps), xy)
    return xy, y


def scan_run(scheme, graphs_fn, num_agents, num_particles, xy, y, seed=0, capacity=None):
    """Jitted ``scan`` of the scheme over ``T`` steps; returns ``(run, team0)``.

    ``capacity``: each agent's log (default ``T * A``, everything it could hear).
    """
    steps = y.shape[0]
    capacity = steps * num_agents if capacity is None else capacity
    team0 = scheme.init(jax.random.key(seed), num_agents, num_particles, capacity)

    @jax.jit
    def run(team, key):
        def body(team, inputs):
            t, k, xy_t, y_t = inputs
            return scheme.step(k, team, graphs_fn(t), xy_t, y_t)

        keys = jax.random.split(key, steps)
        return jax.lax.scan(body, team, (jnp.arange(steps), keys, xy, y))

    return run, team0


def centralized_run(scenario, num_particles, xy, y, seed=0):
    """One filter given every agent's measurement each step."""
    steps, a = y.shape
    kernel = pf.build_kernel()
    state0 = pf.init(jax.random.key(seed), scenario, num_particles, steps * a)

    @jax.jit
    def run(state, key):
        def body(state, inputs):
            k, xy_t, y_t = inputs
            return kernel.step(k, state, scenario, xy_t, y_t)

        return jax.lax.scan(body, state, (jax.random.split(key, steps), xy, y))

    return run, state0


def time_run(run, state, repeat=3):
    out = jax.block_until_ready(run(state, jax.random.key(1)))  # compile
    times = []
    for r in range(repeat):
        start = time.perf_counter()
        jax.block_until_ready(run(state, jax.random.key(2 + r)))
        times.append(time.perf_counter() - start)
    return float(np.median(times)), out


def step_costs(scenario) -> dict:
    figures = {}
    sizes = [5, 20, 100]
    # Batches sized to what an agent can newly hold per step on this graph (itself + 4
    # neighbours; + 4 two-hop neighbours when relaying), so the local work is O(degree).
    schemes = {
        "sharing": dc.measurement_sharing(scenario, max_batch=5),
        "sharing_relay2": dc.measurement_sharing(scenario, max_hops=2, max_batch=9),
        "consensus_r10": dc.likelihood_consensus(scenario, num_rounds=10),
    }
    bar = tqdm(total=len(sizes) * (len(schemes) + 1) + 1, desc="team step cost")
    for a in sizes:
        xy, y = data(scenario, a, STEPS)
        ring = dc.ring_graph(a, neighbours=2)  # degree 4 (complete at A = 5)
        for name, scheme in schemes.items():
            # Capacity: what an agent can hear per step (itself + 4 neighbours, relayed 2x).
            run, team0 = scan_run(scheme, lambda t, g=ring: g, a, NUM_PARTICLES, xy, y,
                                  capacity=STEPS * min(a, 13))
            sec, (_, infos) = time_run(run, team0)
            figures[f"{name}_A{a}_ms_per_step"] = 1e3 * sec / STEPS
            figures[f"{name}_A{a}_messages_per_step"] = float(jnp.sum(infos.messages) / STEPS)
            figures[f"{name}_A{a}_floats_per_step"] = float(jnp.sum(infos.floats) / STEPS)
            figures[f"{name}_A{a}_dropped"] = int(jnp.sum(infos.dropped))
            bar.update()
        run, state0 = centralized_run(scenario, NUM_PARTICLES, xy, y)
        sec, _ = time_run(run, state0)
        figures[f"centralized_A{a}_ms_per_step"] = 1e3 * sec / STEPS
        bar.update()
    xy, y = data(scenario, 5, STEPS)
    run, team0 = scan_run(dc.measurement_sharing(scenario), lambda t: dc.complete_graph(5), 5,
                          NUM_PARTICLES, xy, y)
    sec, _ = time_run(run, team0)
    figures["sharing_complete_A5_ms_per_step"] = 1e3 * sec / STEPS
    bar.update()
    bar.close()
    for name in schemes:
        t = [figures[f"{name}_A{a}_ms_per_step"] for a in sizes]
        figures[f"{name}_growth_A20_over_A5"] = t[1] / t[0]
        figures[f"{name}_growth_A100_over_A20"] = t[2] / t[1]
    return figures


def faults(scenario, seeds=3, steps=40) -> dict:
    a = 5
    truth = np.array([float(SOURCE.x), float(SOURCE.y)])
    alive_after = jnp.array([False, False, True, True, True])
    cases = {
        "lossless": lambda t: dc.complete_graph(a),
        "loss30": lambda t: dc.complete_graph(a, 0.3),
        "loss60": lambda t: dc.complete_graph(a, 0.6),
        "fail2": lambda t: dc.complete_graph(a, alive=jnp.where(t >= steps // 2, alive_after,
                                                                True)),
    }
    schemes = {"sharing": dc.measurement_sharing(scenario),
               "consensus": dc.likelihood_consensus(scenario, num_rounds=10)}
    figures = {}
    bar = tqdm(total=len(schemes) * len(cases) * seeds, desc="faults")
    for sname, scheme in schemes.items():
        for cname, graph_at in cases.items():
            errs, nan = [], False
            for seed in range(seeds):
                xy, y = data(scenario, a, steps, seed)
                run, team0 = scan_run(scheme, graph_at, a, 256, xy, y, seed)
                team, _ = run(team0, jax.random.key(seed))
                lw = np.asarray(team.filters.belief.log_weights)
                nan |= bool(np.any(np.isnan(lw)))
                means = np.asarray(jax.vmap(ParticleBelief.mean)(team.filters.belief))
                err = np.linalg.norm(means[:, :2] - truth, axis=-1)
                errs.append(err[2:] if cname == "fail2" else err)
                bar.update()
            figures[f"faults_{sname}_{cname}_median_error_m"] = float(np.median(errs))
            figures[f"faults_{sname}_{cname}_max_error_m"] = float(np.max(errs))
            figures[f"faults_{sname}_{cname}_nan"] = nan
    bar.close()
    return figures


def linear_gaussian_rounds(steps=5) -> dict:
    """LC vs rounds where its quadratic basis is exact (Gaussian-linear in the log-rate):
    the agents' mean error against the closed-form posterior, in posterior sd (ring of 6)."""
    from infomarl.plumes import GaussianSensor, Scenario, SourcePrior
    from tests.inference._models import LinearRatePlume

    a, n = 6, 2000
    sc = Scenario(LinearRatePlume(), GaussianSensor(sigma=0.5),
                  SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.5,
                              log_rate_std=1.0))
    rng = np.random.default_rng(0)
    xy = np.stack([rng.uniform(0.5, 2.0, (steps, a)), rng.uniform(0, 100, (steps, a))],
                  -1).astype(np.float32)
    y = (xy[..., 0] * 1.3 + 0.5 * rng.standard_normal((steps, a))).astype(np.float32)
    c, yy = xy[..., 0].ravel(), y.ravel()
    precision = 1.0 + np.sum(c**2) / 0.25
    mean, sd = (0.5 + np.sum(c * yy) / 0.25) / precision, precision**-0.5
    curve = {}
    for rounds in tqdm((1, 2, 5, 10, 30), desc="consensus rounds (linear-Gaussian)"):
        scheme = dc.likelihood_consensus(sc, num_rounds=rounds)
        run, team0 = scan_run(scheme, lambda t: dc.ring_graph(a), a, n, jnp.asarray(xy),
                              jnp.asarray(y))
        team, infos = run(team0, jax.random.key(3))
        means = np.asarray(jax.vmap(ParticleBelief.mean)(team.filters.belief))[:, 2]
        curve[rounds] = {"error_sd": float(np.mean(np.abs(means - mean)) / sd),
                         "consensus_error": float(jnp.mean(infos.consensus_error))}
    return curve


def consensus_rounds(scenario, steps=30) -> tuple[dict, dict]:
    """LC vs rounds on a ring of 5: distance / KL of each agent to the centralized posterior."""
    a, n = 5, 1024
    xy, y = data(scenario, a, steps)
    run, state0 = centralized_run(scenario, n, xy, y)
    central, _ = run(state0, jax.random.key(3))
    ring = dc.ring_graph(a)
    curve = {}
    for rounds in tqdm((1, 2, 5, 10, 30), desc="consensus rounds"):
        scheme = dc.likelihood_consensus(scenario, num_rounds=rounds)
        run, team0 = scan_run(scheme, lambda t: ring, a, n, xy, y)
        team, infos = run(team0, jax.random.key(3))
        agree = dc.agreement(team, central.belief)
        curve[rounds] = {"error_m": float(jnp.mean(agree.error)),
                         "kl": float(jnp.mean(agree.kl)),
                         "consensus_error": float(jnp.mean(infos.consensus_error))}
    sharing = dc.measurement_sharing(scenario)
    run, team0 = scan_run(sharing, lambda t: dc.complete_graph(a), a, n, xy, y)
    team, _ = run(team0, jax.random.key(3))
    agree = dc.agreement(team, central.belief)
    ref = {"sharing_complete_error_m": float(jnp.mean(agree.error)),
           "sharing_complete_kl": float(jnp.mean(agree.kl))}
    return curve, ref


def cmc(scenario) -> dict:
    """Consensus Monte Carlo against full-data NUTS: a Gaussian case and the plume."""
    from infomarl.inference.mcmc import nuts
    from infomarl.plumes import GaussianSensor, Scenario, SourcePrior
    from tests.inference._models import LinearPositionPlume

    figures = {}
    a, t = 4, 10
    rng = np.random.default_rng(0)
    lin = Scenario(LinearPositionPlume(), GaussianSensor(sigma=1.0),
                   SourcePrior(((0.0, 100.0), (0.0, 100.0))))
    xy_l = rng.uniform(-1, 1, (a, t, 2)).astype(np.float32)
    y_l = (xy_l @ np.array([40.0, 60.0], np.float32) + rng.standard_normal((a, t))).astype(
        np.float32)
    plume_xy, plume_y = data(scenario, a, t)
    plume_xy, plume_y = np.swapaxes(np.asarray(plume_xy), 0, 1), np.asarray(plume_y).T
    for name, sc, xy, y in (("gaussian", lin, xy_l, y_l), ("plume", scenario, plume_xy,
                                                         plume_y)):
        full, _ = nuts(jax.random.key(0), sc, xy.reshape(-1, 2), y.reshape(-1),
                       num_samples=1000, num_warmup=500, num_chains=1)
        mean, sd = np.asarray(full.mean()), np.asarray(full.std())
        for method in ("consensus", "parametric"):
            start = time.perf_counter()
            out = dc.consensus_monte_carlo(jax.random.key(1), sc, xy, y, num_samples=1000,
                                           num_warmup=500, method=method)
            figures[f"cmc_{name}_{method}_s"] = time.perf_counter() - start
            z = np.abs(np.asarray(out.belief.mean()) - mean) / sd
            figures[f"cmc_{name}_{method}_max_error_sd"] = float(np.max(z))
    return figures


SHARD_SCRIPT = """
import json, time, jax, jax.numpy as jnp
from benchmarks.decentralized import data, scan_run, time_run
from infomarl.experiments.demo import default_scenario
from infomarl.inference import decentralized as dc
sc = default_scenario()
out = {}
for a in (20, 100):
    xy, y = data(sc, a, 10)
    ring = dc.ring_graph(a, neighbours=2)
    scheme = dc.measurement_sharing(sc)
    run, team0 = scan_run(scheme, lambda t: ring, a, 1024, xy, y, capacity=10 * 5)
    one, _ = time_run(run, team0)
    sharded, _ = time_run(run, dc.shard_team(team0, dc.agent_mesh()))
    out[f"sharded_A{a}_1dev_ms_per_step"] = 1e3 * one / 10
    out[f"sharded_A{a}_4dev_ms_per_step"] = 1e3 * sharded / 10
    out[f"sharded_A{a}_speedup"] = one / sharded
print(json.dumps(out))
"""


def sharding() -> dict:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    out = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], env=env, capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def plot(figures, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (axl, ax0, ax1) = plt.subplots(1, 3, figsize=(15, 4))
    lin = figures.get("consensus_rounds_linear_gaussian")
    if lin:
        rounds = sorted(lin)
        axl.loglog(rounds, [lin[r]["consensus_error"] for r in rounds], "o-",
                   label="consensus error (relative)")
        axl.loglog(rounds, [lin[r]["error_sd"] for r in rounds], "s-",
                   label="|mean - exact posterior mean| (sd)")
        axl.set_xlabel("gossip rounds per step")
        axl.set_title("Likelihood consensus, Gaussian-linear, ring of 6")
        axl.legend(fontsize=8)
    curve = figures.get("consensus_rounds_plume")
    if curve:
        rounds = sorted(curve)
        ax0.loglog(rounds, [curve[r]["consensus_error"] for r in rounds], "o-",
                   label="consensus error (relative)")
        ax0.loglog(rounds, [curve[r]["error_m"] for r in rounds], "s-",
                   label="|mean - centralized mean| (m)")
        ax0.axhline(figures["sharing_complete_error_m"], color="gray", ls="--",
                    label="measurement sharing, complete graph (m)")
        ax0.set_xlabel("gossip rounds per step")
        ax0.set_title("Likelihood consensus, plume, ring of 5")
        ax0.legend(fontsize=8)
    sizes = [5, 20, 100]
    if "sharing_A5_ms_per_step" in figures:
        for name in ("sharing", "sharing_relay2", "consensus_r10", "centralized"):
            ax1.loglog(sizes, [figures[f"{name}_A{a}_ms_per_step"] for a in sizes], "o-",
                       label=name)
        ax1.loglog(sizes, [figures["sharing_A5_ms_per_step"] * a / 5 for a in sizes], "k:",
                   label="linear in A")
    ax1.set_xlabel("agents A (1024 particles each)")
    ax1.set_ylabel("ms per team step")
    ax1.set_title("Cost per team step (ring, degree 4)")
    ax1.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


PARTS = ("steps", "faults", "consensus", "cmc", "sharding")


def main() -> None:
    """Every part, or those named in ``INFOMARL_BENCH_PARTS`` (comma-separated)."""
    parts = os.environ.get("INFOMARL_BENCH_PARTS", ",".join(PARTS)).split(",")
    scenario = default_scenario()
    figures = {"steps": STEPS, "num_particles": NUM_PARTICLES, "parts": parts}
    if "steps" in parts:
        figures.update(step_costs(scenario))
    if "faults" in parts:
        figures.update(faults(scenario))
    if "consensus" in parts:
        figures["consensus_rounds_linear_gaussian"] = linear_gaussian_rounds()
        curve, ref = consensus_rounds(scenario)
        figures["consensus_rounds_plume"] = curve
        figures.update(ref)
    if "cmc" in parts:
        figures.update(cmc(scenario))
    if "sharding" in parts:
        figures.update(sharding())
    plot(figures, OUT / "decentralized.png")
    figures["figure"] = str(OUT / "decentralized.png")
    emit("decentralized", figures)


if __name__ == "__main__":
    main()
