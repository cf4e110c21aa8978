"""Particle-filter speed: reweight, resample-move, the likelihood floor, and peak memory.

Float32 on the CPU, after compilation. Prints one JSON line.
"""

from __future__ import annotations

import resource
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import emit, timeit
from infomarl.experiments.demo import default_scenario
from infomarl.inference import particle_filter as pf
from infomarl.plumes import SourceParams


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


def main() -> None:
    scenario = default_scenario()
    key = jax.random.key(0)
    figures = {}

    # Reweighting only: a threshold no ESS falls under, one tempering stage.
    reweight = jax.jit(pf.build_kernel(ess_threshold=1e-9))
    for n in (10_000, 100_000):
        state, xy, y = _filled_state(key, scenario, n, 32)
        t = timeit(reweight, key, state, scenario, xy[0], y[0], repeat=20)
        figures[f"reweight_N{n}_ms"] = 1e3 * t["median_s"]

    # Resample-move: one stage that always resamples, K = 5 RWMH steps over a 300-long log.
    n, log_len, steps = 10_000, 300, 5
    move = jax.jit(pf.build_kernel(ess_threshold=1.0, max_tempering_stages=1,
                                   num_mcmc_steps=steps))
    state, xy, y = _filled_state(key, scenario, n, log_len)
    state = state._replace(log=state.log._replace(count=jnp.asarray(log_len - 1, jnp.int32)))
    t_move = timeit(move, key, state, scenario, xy[-1], y[-1], repeat=10)
    _, info = move(key, state, scenario, xy[-1], y[-1])
    assert bool(info.resampled)

    log = state.log

    @jax.jit
    def floor(particles):
        return jax.vmap(lambda p: scenario.log_likelihood(p, log.xy, log.y, log.mask))(particles)

    t_floor = timeit(floor, state.belief.particles, repeat=20)
    figures.update({
        "resample_move_N10000_log300_K5_ms": 1e3 * t_move["median_s"],
        "floor_loglik_N10000_log300_ms": 1e3 * t_floor["median_s"],
        "resample_move_over_K_floors": t_move["median_s"] / (steps * t_floor["median_s"]),
        "target_ratio": 1.5,
    })

    # Peak RSS of a filter of 10^6 particles (fresh process, so nothing else is counted).
    code = (
        "import resource, jax, jax.numpy as jnp\n"
        "from infomarl.experiments.demo import default_scenario\n"
        "from infomarl.inference import particle_filter as pf\n"
        "sc = default_scenario()\n"
        "s = pf.init(jax.random.key(0), sc, 1_000_000, capacity=64)\n"
        "k = jax.jit(pf.build_kernel())\n"
        "for t in range(3):\n"
        "    s, i = k(jax.random.key(t), s, sc, jnp.array([45.0, 55.0 + t]), 0.02)\n"
        "jax.block_until_ready(s)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    rss_kib = int(out.stdout.strip().splitlines()[-1])
    figures["peak_rss_N1e6_MB"] = rss_kib / 1024
    figures["peak_rss_target_MB"] = 2048
    figures["bench_process_rss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    figures["dtype"] = str(np.dtype(jnp.result_type(float)))
    emit("particle_filter", figures)


if __name__ == "__main__":
    main()
