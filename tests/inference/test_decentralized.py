"""Decentralized inference: graphs, measurement sharing, likelihood consensus, faults, sharding."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference import decentralized as dc
from infomarl.inference import particle_filter as pf
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes import GaussianPlume, GaussianSensor, Scenario, SourceParams, SourcePrior
from infomarl.tree import take
from tests.inference._models import LinearRatePlume

PRIOR = SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.5, log_rate_std=1.0)


def plume_scenario():
    # Slightly unstable (C) 3 m/s wind towards +x; 1 mg/m^3 noise floor + 10 % relative noise.
    return Scenario(GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="C"),
                    GaussianSensor(sigma=1e-3, relative=0.1),
                    SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.0,
                                log_rate_std=1.0))


def linear_scenario():
    return Scenario(LinearRatePlume(), GaussianSensor(sigma=0.5), PRIOR)


SOURCE = SourceParams(jnp.float32(30.0), jnp.float32(55.0), jnp.float32(0.0))


def survey(t, num_agents, num_steps):
    """Crosswind sweeps at fixed downwind distances: every lane crosses the plume once."""
    xs = np.linspace(95, 35, num_agents)
    return jnp.asarray(np.stack([xs, np.full(num_agents, 100 * (t + 0.5) / num_steps)], -1),
                       jnp.float32)


def run_team(scheme, scenario, graph_at, num_agents, num_particles, num_steps, seed=0):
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


# -- graphs -----------------------------------------------------------------------------------
def test_graph_constructors():
    g = dc.ring_graph(5)
    assert g.adjacency.shape == (5, 5) and bool(jnp.all(jnp.diag(g.adjacency)))
    np.testing.assert_array_equal(jnp.sum(g.adjacency, 1), 3)  # self + 2 neighbours
    r = dc.range_graph(jnp.array([[0.0, 0.0], [5.0, 0.0], [50.0, 0.0]]), 10.0)
    np.testing.assert_array_equal(r.adjacency, [[1, 1, 0], [1, 1, 0], [0, 0, 1]])
    full = dc.complete_graph(4, message_loss=1.0)
    np.testing.assert_array_equal(dc.sample_links(jax.random.key(0), full), np.eye(4))
    half = dc.complete_graph(200, message_loss=0.5)
    links = dc.sample_links(jax.random.key(1), half, symmetric=True)
    np.testing.assert_array_equal(links, links.T)
    # 200 * 199 = 39800 directed links, s.e. of the kept fraction 0.0025 -> 4 s.e. = 0.01.
    kept = float(jnp.sum(links & ~jnp.eye(200, dtype=bool))) / (200 * 199)
    assert abs(kept - 0.5) < 0.01


@pytest.mark.parametrize(("kwargs", "err", "match"), [
    (dict(adjacency=np.ones((3, 2), bool)), ValueError, "square"),
    (dict(adjacency=np.ones((3, 3))), TypeError, "boolean"),
    (dict(adjacency=np.ones((3, 3), bool), message_loss=1.5), ValueError, "message_loss"),
    (dict(adjacency=np.ones((3, 3), bool), message_loss=-0.1), ValueError, "message_loss"),
    (dict(adjacency=np.ones((3, 3), bool), alive=np.ones(2, bool)), ValueError, "alive"),
    (dict(adjacency=np.ones((3, 3), bool), alive=np.ones(3)), TypeError, "alive"),
])
def test_comm_graph_rejects_bad_input(kwargs, err, match):
    with pytest.raises(err, match=match):
        dc.comm_graph(**kwargs)


def test_schemes_reject_bad_input():
    sc = plume_scenario()
    with pytest.raises(ValueError, match="num_rounds"):
        dc.likelihood_consensus(sc, num_rounds=0)
    with pytest.raises(ValueError, match="max_hops"):
        dc.measurement_sharing(sc, max_hops=0)
    with pytest.raises(ValueError, match="window"):
        dc.measurement_sharing(sc, max_hops=3, window=2)
    with pytest.raises(TypeError, match="scenario"):
        dc.measurement_sharing("not a scenario")
    scheme = dc.measurement_sharing(sc)
    team = scheme.init(jax.random.key(0), 3, 16, 8)
    xy, y = survey(0, 3, 4), jnp.zeros(3)
    with pytest.raises(ValueError, match="graph"):
        scheme.step(jax.random.key(1), team, dc.complete_graph(4), xy, y)
    with pytest.raises(ValueError, match="one measurement per agent"):
        scheme.step(jax.random.key(1), team, dc.complete_graph(3), xy[:2], y[:2])
    with pytest.raises(TypeError, match="CommGraph"):
        scheme.step(jax.random.key(1), team, np.ones((3, 3), bool), xy, y)
    with pytest.raises(ValueError, match="y"):
        scheme.step(jax.random.key(1), team, dc.complete_graph(3), xy, jnp.full(3, jnp.nan))
    # A team built for another scenario (its particles lie outside this prior's box).
    other = Scenario(sc.plume, sc.sensor, SourcePrior(((200.0, 300.0), (0.0, 100.0))))
    foreign = dc.measurement_sharing(other).init(jax.random.key(0), 3, 16, 8)
    with pytest.raises(ValueError, match="scenario"):
        scheme.step(jax.random.key(1), foreign, dc.complete_graph(3), xy, y)


# -- measurement sharing ----------------------------------------------------------------------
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
    np.testing.assert_array_equal(infos[-1].floats, a * (a - 1) * dc.FLOATS_PER_MEASUREMENT)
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


# -- likelihood consensus ---------------------------------------------------------------------
@pytest.mark.slow
def test_fit_log_likelihood_recovers_a_quadratic_and_projects_convex_parts():
    key = jax.random.key(0)
    params = PRIOR.sample(key, 500)
    u = dc.quadratic_features(params, PRIOR)
    true = jnp.array([1.0, 0.5, -0.2, 0.3, -2.0, 0.1, 0.0, -1.0, 0.2, -0.5])
    ll = u @ true
    got = dc.fit_log_likelihood(params, jnp.zeros(500), ll, PRIOR)
    np.testing.assert_allclose(got, true, atol=1e-3)  # exact up to float32 solves
    convex = dc.fit_log_likelihood(params, jnp.zeros(500), -ll, PRIOR)
    h = np.zeros((3, 3))
    h[np.triu_indices(3)] = np.asarray(convex[4:])
    h = h + h.T
    assert np.all(np.linalg.eigvalsh(h) <= 1e-5)


@pytest.mark.slow
def test_likelihood_consensus_converges_to_the_centralized_posterior():
    sc = linear_scenario()
    a, n, steps = 6, 2000, 5
    rng = np.random.default_rng(0)
    xy = np.stack([rng.uniform(0.5, 2.0, (steps, a)), rng.uniform(0, 100, (steps, a))],
                  -1).astype(np.float32)
    y = (xy[..., 0] * 1.3 + 0.5 * rng.standard_normal((steps, a))).astype(np.float32)
    c, yy = xy[..., 0].ravel(), y.ravel()
    precision = 1 / 1.0**2 + np.sum(c**2) / 0.25
    exact_mean = (0.5 + np.sum(c * yy) / 0.25) / precision
    exact_sd = precision**-0.5
    ring = dc.ring_graph(a)
    errors, consensus, schemes = {}, {}, {}
    for rounds in (1, 30):
        scheme = schemes[rounds] = dc.likelihood_consensus(sc, num_rounds=rounds)
        team = scheme.init(jax.random.key(0), a, n, steps)
        step = jax.jit(scheme.step)
        for t in range(steps):
            team, info = step(jax.random.key(t), team, ring, xy[t], y[t])
        means = np.asarray(jax.vmap(ParticleBelief.mean)(team.filters.belief))[:, 2]
        errors[rounds] = np.mean(np.abs(means - exact_mean)) / exact_sd
        consensus[rounds] = float(info.consensus_error.max())
    # The error falls with the rounds (gossip on a ring of 6 mixes at rate ~0.6 per round).
    assert errors[1] > 2 * errors[30] and errors[1] > 0.5
    assert consensus[1] > 100 * consensus[30] and consensus[30] < 1e-3
    # At 30 rounds only Monte Carlo error is left: per agent s.e. ~ sd / sqrt(ESS); with an
    # effective 200 of the 2000 particles that is 0.07 sd; 4 s.e. = 0.28 sd.
    assert errors[30] < 0.28
    # Complete graph: Metropolis weights average exactly in one round.
    scheme = schemes[1]
    team = scheme.init(jax.random.key(0), a, n, steps)
    _, info = jax.jit(scheme.step)(jax.random.key(0), team, dc.complete_graph(a), xy[0], y[0])
    assert float(info.consensus_error.max()) < 1e-5
    np.testing.assert_array_equal(info.floats, 1 * (a - 1) * dc.NUM_COEFFS)
    np.testing.assert_array_equal(info.received, a - 1)


def test_init_team_shared_seed():
    sc = plume_scenario()
    same = dc.init_team(jax.random.key(0), sc, 3, 16, 4, shared_seed=True)
    own = dc.init_team(jax.random.key(0), sc, 3, 16, 4)
    assert bool(jnp.all(same.belief.particles.x == same.belief.particles.x[0]))
    assert not bool(jnp.all(own.belief.particles.x == own.belief.particles.x[0]))
    assert same.log.capacity == 4 and same.belief.log_weights.shape == (3, 16)


@pytest.mark.slow
def test_gossip_and_metropolis_weights():
    links = dc.sample_links(jax.random.key(0), dc.ring_graph(7, 0.2), symmetric=True)
    w = dc.metropolis_weights(links)
    np.testing.assert_allclose(jnp.sum(w, 0), 1.0, atol=1e-6)  # doubly stochastic
    np.testing.assert_allclose(jnp.sum(w, 1), 1.0, atol=1e-6)
    x = jax.random.normal(jax.random.key(1), (7, 3))
    out = dc.gossip(x, jnp.broadcast_to(dc.metropolis_weights(dc.ring_graph(7).adjacency),
                                        (200, 7, 7)))
    np.testing.assert_allclose(out, jnp.broadcast_to(x.mean(0), (7, 3)), atol=1e-5)


# -- agreement --------------------------------------------------------------------------------
@pytest.mark.slow
def test_agreement_measures():
    key_a, key_b = jax.random.split(jax.random.key(0))
    scale = jnp.array([2.0, 3.0, 0.2])
    centre = jnp.array([40.0, 60.0, 0.0])

    def gaussian_belief(key, n, shift=0.0):
        z = centre + shift + scale * jax.random.normal(key, (n, 3))
        return ParticleBelief(SourceParams(z[:, 0], z[:, 1], z[:, 2]), jnp.zeros(n))

    team = jax.tree.map(lambda *v: jnp.stack(v), gaussian_belief(key_a, 2000),
                        gaussian_belief(key_b, 2000, jnp.array([scale[0], 0.0, 0.0])))
    ref = gaussian_belief(jax.random.key(5), 2000)
    out = dc.agreement(team, ref)
    # Agent 0 ~ reference: KL ~ 0 (kNN s.e. at 2000 samples in 3-D ~0.03 -> tolerance 0.1);
    # agent 1 shifted by one sd in x: KL = 0.5 nat.
    assert abs(float(out.kl[0])) < 0.1 and abs(float(out.kl[1]) - 0.5) < 0.1
    # Mean errors: s.e. of a 2000-sample mean is sd / 45 -> 0.05 m in x, 0.07 m in y.
    assert float(out.error[0]) < 0.3 and abs(float(out.error[1]) - 2.0) < 0.3
    assert abs(float(out.mahalanobis[1]) - 1.0) < 0.15
    assert abs(float(out.disagreement) - 1.0) < 0.15  # both 1 m from their midpoint
    assert np.isnan(dc.agreement(team).kl).all()


# -- sharding ---------------------------------------------------------------------------------
SHARDED_SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    from infomarl.inference import decentralized as dc
    from tests.inference.test_decentralized import plume_scenario, SOURCE, survey
    assert len(jax.devices()) == 4, jax.devices()
    sc = plume_scenario()
    A, N, T = 8, 128, 2
    def run(scheme, team, graph, mesh=None):
        step = jax.jit(scheme.step)
        for t in range(T):
            xy = survey(t, A, T)
            y = sc.simulate(jax.random.key(10 + t), SOURCE, xy)
            team, info = step(jax.random.key(t), team, graph, xy, y)
        return team, info
    graph = dc.ring_graph(A, message_loss=0.3)
    mesh = dc.agent_mesh()
    # gossip under shard_map: bit-identical (the same dot products, gathered)
    links = jax.vmap(lambda k: dc.sample_links(k, graph, symmetric=True))(
        jax.random.split(jax.random.key(0), 5))
    w = jax.vmap(dc.metropolis_weights)(links)
    x = jax.random.normal(jax.random.key(1), (A, 10))
    np.testing.assert_array_equal(dc.gossip(x, w),
                                  jax.jit(lambda x, w: dc.gossip(x, w, mesh=mesh))(x, w))
    sharing = dc.measurement_sharing(sc, max_hops=2)
    cases = [  # agents over 2 devices x particles over 2; agents over 4 with shard_map gossip
        ("sharing", sharing, sharing, dc.agent_mesh(particle_devices=2)),
        ("consensus", dc.likelihood_consensus(sc, num_rounds=4),
         dc.likelihood_consensus(sc, num_rounds=4, mesh=mesh), mesh),
    ]
    for name, plain, sharded, m in cases:
        team = plain.init(jax.random.key(0), A, N, A * T)
        want, _ = run(plain, team, graph)
        got, _ = run(sharded, dc.shard_team(team, m), graph)
        spec = got.filters.belief.log_weights.sharding.spec
        assert tuple(spec)[0] == "agents", spec
        for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got)):
            a, b = np.asarray(a), np.asarray(b)
            if a.dtype == bool or np.issubdtype(a.dtype, np.integer):
                np.testing.assert_array_equal(a, b)
            else:
                np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10, err_msg=name)
    assert team.filters.belief.log_weights.dtype == np.float64
    print("OK")
""")


@pytest.mark.slow
def test_sharded_team_step_equals_single_device():
    """Four forced host devices: the sharded steps give the single-device result.

    The gossip is bit-identical. Filter states agree to float reassociation only (each device
    runs its shard of agents as a smaller batch, which XLA vectorizes differently), so the
    script runs in float64 (``JAX_ENABLE_X64``): float32 rounding differences can flip a
    Metropolis accept or a resampling index, float64 ones (~1e-16) flip none here; 1e-10
    relative.
    """
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu", JAX_ENABLE_X64="1")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], env=env, cwd=root,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    assert "OK" in out.stdout


def test_shard_team_rejects_indivisible_layouts():
    sc = plume_scenario()
    team = dc.measurement_sharing(sc).init(jax.random.key(0), 3, 16, 4)
    mesh = dc.agent_mesh(jax.devices()[:1])
    assert dc.shard_team(team, mesh).num_agents == 3
    with pytest.raises(ValueError, match="particle_devices"):
        dc.agent_mesh(jax.devices()[:1], particle_devices=2)
