"""Communication graphs: constructors, validation, the links realised on one step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference import decentralized as dc


def test_graph_constructors():
    g = dc.ring_graph(5)
    assert g.adjacency.shape == (5, 5) and bool(jnp.all(jnp.diag(g.adjacency)))
    np.testing.assert_array_equal(jnp.sum(g.adjacency, 1), 3)  # self + 2 neighbours
    np.testing.assert_array_equal(jnp.sum(dc.ring_graph(7, neighbours=2).adjacency, 1), 5)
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


def test_failed_agents_neither_send_nor_receive():
    alive = np.array([True, False, True])
    links = dc.sample_links(jax.random.key(0), dc.complete_graph(3, alive=alive))
    np.testing.assert_array_equal(links, [[1, 0, 1], [0, 0, 0], [1, 0, 1]])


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


@pytest.mark.parametrize(("make", "err", "match"), [
    (lambda: dc.complete_graph(0), ValueError, "num_agents"),
    (lambda: dc.ring_graph(4, neighbours=0), ValueError, "neighbours"),
    (lambda: dc.range_graph(jnp.zeros((3, 3)), 1.0), ValueError, "positions"),
    (lambda: dc.range_graph(jnp.zeros((3, 2)), -1.0), ValueError, "comm_range"),
])
def test_graph_constructors_reject_bad_input(make, err, match):
    with pytest.raises(err, match=match):
        make()
