"""Measurement sharing: the centralized filter on a complete graph, relay, queues, faults."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference import decentralized as dc
from infomarl.inference import particle_filter as pf
from infomarl.inference.belief import ParticleBelief
from infomarl.tree import take
from tests.inference.decentralized._cases import SOURCE, plume_scenario, run_team, survey


@pytest.mark.slow
def test_sharing_on_complete_graph_is_the_centralized_filter(x64):
    sc = plume_scenario()
    a, n, steps = 4, 256, 6
    scheme = dc.measurement_sharing(sc)
    team, _ = run_team(scheme, sc, lambda t: dc.complete_graph(a), a, n, steps)
    # Reference: each agent's filter given *all* measurements of each step, in origin order,
    # with the key the scheme hands that agent (same batched team kernel).
    kernel = pf.build_kernel().team_step
    ref = scheme.init(jax.random.key(0), a, n, steps * a).filters
    single = pf.build_kernel().step
    solo = [take(ref, i) for i in range(a)]
    for t in range(steps):
        xy = survey(t, a, steps)
        y = sc.simulate(jax.random.key(1000 + t), SOURCE, xy)
        _, keys = jax.random.split(jax.random.key(t))
        keys = jax.random.split(keys, a)
        ref, _ = jax.jit(kernel)(keys, ref, sc, jnp.broadcast_to(xy, (a, a, 2)),
                                 jnp.broadcast_to(y, (a, a)), jnp.ones((a, a), bool))
        solo = [jax.jit(single)(keys[i], solo[i], sc, xy, y)[0] for i in range(a)]
    # The data each filter holds is identical, bit for bit (the sharing bookkeeping delivers
    # every measurement once, in origin order) ...
    for got, want in zip(team.filters.log, ref.log, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(team.filters.num_updates, ref.num_updates)
    # ... and the filter arithmetic equal to float64 rounding: XLA fuses the two jitted
    # programs differently (contractions, reduction order); 1e-10 relative is ~10^6 ulp.
    assert team.filters.belief.log_weights.dtype == jnp.float64
    for got, want in zip(jax.tree.leaves(team.filters.belief), jax.tree.leaves(ref.belief),
                         strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    # Unbatched filters too (XLA vectorizes a batch of 4 and a batch of 1 differently).
    for i, s in enumerate(solo):
        np.testing.assert_allclose(team.filters.log_evidence[i], s.log_evidence, rtol=1e-10)
        np.testing.assert_allclose(take(team.filters.belief, i).array(), s.belief.array(),
                                   rtol=1e-10, atol=1e-10)


@pytest.mark.slow
def test_relay_assimilates_each_measurement_once():
    sc = plume_scenario()
    a, steps = 4, 6
    # A path 0-1-2-3: measurements need up to 3 hops (one per step).
    path = dc.comm_graph(np.abs(np.arange(a)[:, None] - np.arange(a)[None]) <= 1)
    scheme = dc.measurement_sharing(sc, max_hops=3)
    team, infos = run_team(scheme, sc, lambda t: path, a, 32, steps)
    hops = np.abs(np.arange(a)[:, None] - np.arange(a)[None])
    # Measurement (origin j, step t) reaches agent i at step t + hops - 1 (own: at t).
    arrival = np.maximum(hops - 1, 0)
    expected = np.sum((steps - 1 - arrival[:, :, None]) >= np.arange(steps)[None, None], (1, 2))
    np.testing.assert_array_equal(team.filters.log.count, expected)
    for i in range(a):  # no measurement twice in an agent's log
        held = np.asarray(team.filters.log.xy[i][np.asarray(team.filters.log.mask[i])])
        assert len(np.unique(held, axis=0)) == len(held)
    # Complete graph with relay: every agent re-forwards what it heard, everyone already has
    # it, and de-duplication keeps the logs at exactly A measurements per step.
    full = dc.measurement_sharing(sc, max_hops=2)
    team, infos = run_team(full, sc, lambda t: dc.complete_graph(a), a, 32, steps)
    np.testing.assert_array_equal(team.filters.log.count, a * steps)
    # Step >= 1: own measurement + the A - 1 heard last step, each to A - 1 neighbours.
    np.testing.assert_array_equal(infos[-1].messages, a * (a - 1))
    np.testing.assert_array_equal(infos[-1].floats, a * (a - 1) * 3)  # x, y, value
    np.testing.assert_array_equal(infos[-1].assimilated, a)


@pytest.mark.slow
def test_bounded_batch_queues_and_drops_the_overflow():
    sc = plume_scenario()
    a, steps = 4, 5
    scheme = dc.measurement_sharing(sc, max_hops=1, window=2, max_batch=2)
    team, infos = run_team(scheme, sc, lambda t: dc.complete_graph(a), a, 32, steps)
    # Each step 4 arrive, 2 are assimilated; the queue spills after one step of waiting.
    assert all(int(i.assimilated.max()) <= 2 for i in infos)
    assert sum(int(i.dropped.sum()) for i in infos) > 0
    assert int(team.filters.log.count[0]) == 2 * steps


@pytest.mark.slow
def test_message_loss_and_failed_agents():
    sc = plume_scenario()
    a, steps = 5, 4
    scheme = dc.measurement_sharing(sc)
    lost = dc.complete_graph(a, message_loss=1.0)
    team, infos = run_team(scheme, sc, lambda t: lost, a, 32, steps)
    np.testing.assert_array_equal(team.filters.log.count, steps)  # only their own
    np.testing.assert_array_equal(infos[0].messages, a - 1)  # transmitted, all lost
    np.testing.assert_array_equal(infos[0].received, 0)
    alive = np.array([False, False, True, True, True])
    dead = dc.complete_graph(a, alive=alive)
    start = scheme.init(jax.random.key(0), a, 32, steps * a)
    team, infos = run_team(scheme, sc, lambda t: dead, a, 32, steps)
    np.testing.assert_array_equal(team.filters.log.count, [0, 0, 3 * steps, 3 * steps,
                                                           3 * steps])
    np.testing.assert_array_equal(infos[-1].messages, [0, 0, 2, 2, 2])
    for got, want in zip(jax.tree.leaves(take(team.filters, slice(0, 2))),
                         jax.tree.leaves(take(start.filters, slice(0, 2))),
                         strict=True):
        np.testing.assert_array_equal(got, want)  # failed agents are frozen


@pytest.mark.slow
def test_faults_survivors_still_localize():
    """30 % and 60 % message loss, and 2 of 5 agents failing halfway: no NaN, survivors
    localize. Lossless, every agent ends ~1 m from the source (crosswind sweeps on 5 lanes,
    40 steps: the posterior's own offset for these data, shared by all agents); the
    tolerance 3 m allows for the information lost (with 60 % loss an agent hears ~40 % of
    its teammates' 160 measurements)."""
    sc = plume_scenario()
    a, n, steps = 5, 256, 40
    scheme = dc.measurement_sharing(sc)
    truth = np.array([float(SOURCE.x), float(SOURCE.y)])
    alive_after = np.array([False, False, True, True, True])
    cases = {
        "lossless": lambda t: dc.complete_graph(a),
        "loss30": lambda t: dc.complete_graph(a, 0.3),
        "loss60": lambda t: dc.complete_graph(a, 0.6),
        "fail2": lambda t: dc.complete_graph(a, alive=alive_after if t >= steps // 2 else None),
    }
    errors = {}
    for name, graph_at in cases.items():
        team, infos = run_team(scheme, sc, graph_at, a, n, steps)
        lw = np.asarray(team.filters.belief.log_weights)
        assert not np.any(np.isnan(lw)) and np.all(np.isfinite(np.asarray(
            team.filters.log_evidence)))
        means = np.asarray(jax.vmap(ParticleBelief.mean)(team.filters.belief))
        errors[name] = np.linalg.norm(means[:, :2] - truth, axis=-1)
    assert np.all(errors["lossless"] < 2.0)
    assert np.median(errors["loss30"]) < 3.0 and np.median(errors["loss60"]) < 3.0
    assert np.all(errors["fail2"][2:] < 3.0)  # the survivors
