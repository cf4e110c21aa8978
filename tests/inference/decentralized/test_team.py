"""The team: stacked filters, and the input checks every fusion scheme's step shares."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference import decentralized as dc
from infomarl.plumes import Scenario, SourcePrior
from tests.inference.decentralized._cases import plume_scenario, survey


def test_init_team_shared_seed():
    sc = plume_scenario()
    same = dc.init_team(jax.random.key(0), sc, 3, 16, 4, shared_seed=True)
    own = dc.init_team(jax.random.key(0), sc, 3, 16, 4)
    assert bool(jnp.all(same.belief.particles.x == same.belief.particles.x[0]))
    assert not bool(jnp.all(own.belief.particles.x == own.belief.particles.x[0]))
    assert same.log.capacity == 4 and same.belief.log_weights.shape == (3, 16)


def test_schemes_reject_bad_input():
    sc = plume_scenario()
    with pytest.raises(ValueError, match="num_rounds"):
        dc.likelihood_consensus(sc, num_rounds=0)
    with pytest.raises(TypeError, match="scenario"):
        dc.likelihood_consensus("not a scenario")
    with pytest.raises(ValueError, match="max_hops"):
        dc.measurement_sharing(sc, max_hops=0)
    with pytest.raises(ValueError, match="window"):
        dc.measurement_sharing(sc, max_hops=3, window=2)
    with pytest.raises(TypeError, match="scenario"):
        dc.measurement_sharing("not a scenario")
    scheme = dc.measurement_sharing(sc)
    team = scheme.init(jax.random.key(0), 3, 16, 8)
    xy, y = survey(0, 3, 4), jnp.zeros(3)
    with pytest.raises(TypeError, match="Team"):
        scheme.step(jax.random.key(1), team.filters, dc.complete_graph(3), xy, y)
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
