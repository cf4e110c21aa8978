"""Sharding: a team on a device mesh steps as on one device; bad layouts are refused."""

import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from infomarl.inference import decentralized as dc
from tests.inference.decentralized._cases import plume_scenario

SHARDED_SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np, pytest
    from infomarl.inference import decentralized as dc
    from tests.inference.decentralized._cases import plume_scenario, SOURCE, survey
    assert len(jax.devices()) == 4, jax.devices()
    sc = plume_scenario()
    A, N, T = 8, 128, 2
    def run(scheme, team, graph):
        step = jax.jit(scheme.step)
        for t in range(T):
            xy = survey(t, A, T)
            y = sc.simulate(jax.random.key(10 + t), SOURCE, xy)
            team, info = step(jax.random.key(t), team, graph, xy, y)
        return team, info
    graph = dc.ring_graph(A, message_loss=0.3)
    mesh = dc.agent_mesh()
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
    # Layouts that do not split: 3 agents over 4 devices, 127 particles over 2.
    with pytest.raises(ValueError, match="agents do not split"):
        dc.shard_team(sharing.init(jax.random.key(0), 3, N, T), mesh)
    with pytest.raises(ValueError, match="particles per agent do not split"):
        dc.shard_team(sharing.init(jax.random.key(0), 2, 127, T),
                      dc.agent_mesh(particle_devices=2))
    print("OK")
""")


@pytest.mark.slow
def test_sharded_team_step_equals_single_device():
    """Four forced host devices: the sharded steps give the single-device result.

    Filter states agree to float reassociation only (each device runs its shard of agents as
    a smaller batch, which XLA vectorizes differently), so the script runs in float64
    (``JAX_ENABLE_X64``): float32 rounding differences can flip a Metropolis accept or a
    resampling index, float64 ones (~1e-16) flip none here; 1e-10 relative.
    """
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu", JAX_ENABLE_X64="1")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__)))))
    out = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], env=env, cwd=root,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    assert "OK" in out.stdout


def test_shard_team_on_one_device_keeps_the_values():
    sc = plume_scenario()
    team = dc.measurement_sharing(sc).init(jax.random.key(0), 3, 16, 4)
    placed = dc.shard_team(team, dc.agent_mesh(jax.devices()[:1]))
    assert tuple(placed.filters.belief.log_weights.sharding.spec) == ("agents", "particles")
    for got, want in zip(jax.tree.leaves(placed), jax.tree.leaves(team), strict=True):
        np.testing.assert_array_equal(got, want)


def test_agent_mesh_and_shard_team_reject_bad_input():
    with pytest.raises(ValueError, match="particle_devices"):
        dc.agent_mesh(jax.devices()[:1], particle_devices=2)
    team = dc.measurement_sharing(plume_scenario()).init(jax.random.key(0), 3, 16, 4)
    with pytest.raises(TypeError, match="Team"):
        dc.shard_team(team.filters, dc.agent_mesh(jax.devices()[:1]))
