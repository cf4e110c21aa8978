"""Likelihood consensus: the fused factor, convergence to the centralized posterior; agreement."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference import decentralized as dc
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes import SourceParams
from tests.inference.decentralized._cases import (
    linear_scenario,
    plume_scenario,
    run_team,
)

#: Coefficients a consensus message carries: the quadratic basis in 3 parameters, 1 + 3 + 6.
NUM_COEFFS = 10


@pytest.mark.slow  # compiles a filter of its own: tens of seconds on 2 cores
def test_one_round_on_a_complete_graph_fuses_the_teammates_exact_likelihood():
    """A linear-Gaussian reading's log-likelihood is exactly quadratic, so each agent's fit is
    exact, and on a complete graph one round of Metropolis gossip averages exactly: after one
    step every agent holds the sum of its teammates' exact coefficients.

    ``log p(y_j | r) = -(y_j - c_j r)^2 / (2 s^2) + const`` with ``r = u + 0.5`` (the prior's
    standardization ``u = (r - 0.5) / 1``): coefficient ``c_j (y_j - 0.5 c_j) / s^2`` on ``u``
    and ``-c_j^2 / (2 s^2)`` on ``u^2``; nothing on the (flat) position.
    """
    sc = linear_scenario()
    a, n, sigma = 4, 400, 0.5
    rng = np.random.default_rng(1)
    c = rng.uniform(0.5, 2.0, a).astype(np.float32)
    xy = np.stack([c, rng.uniform(0, 100, a).astype(np.float32)], -1)
    y = (1.3 * c + sigma * rng.standard_normal(a)).astype(np.float32)
    scheme = dc.likelihood_consensus(sc, num_rounds=1)
    team = scheme.init(jax.random.key(0), a, n, 4)
    team, info = jax.jit(scheme.step)(jax.random.key(1), team, dc.complete_graph(a), xy, y)
    own = np.zeros((a, NUM_COEFFS))
    own[:, 3] = c * (y - 0.5 * c) / sigma**2  # u_r
    own[:, 9] = -(c**2) / (2 * sigma**2)  # u_r^2
    teammates = own.sum(0) - own
    got = np.asarray(team.shared.coeffs)
    # The fit is a float32 least-squares solve over 400 particles: ~1e-4 of the largest
    # coefficient (here up to ~25); 1e-2 absolute leaves a margin and still catches a missing
    # teammate (>= 0.5 on u_r^2) or a wrong standardization.
    np.testing.assert_allclose(got[:, 1:], teammates[:, 1:], atol=1e-2)
    assert float(info.consensus_error.max()) < 1e-5
    np.testing.assert_array_equal(info.floats, 1 * (a - 1) * NUM_COEFFS)
    np.testing.assert_array_equal(info.received, a - 1)
    np.testing.assert_array_equal(info.messages, a - 1)


@pytest.mark.slow
def test_fused_plume_factor_stays_concave():
    """The plume's log-likelihood is far from quadratic over a wide prior; the quadratic part of
    every fused factor is projected to a concave one, so the teammates' factor is integrable:
    negative semidefinite Hessian in the standardized parameters, and finite filters."""
    sc = plume_scenario()
    a, steps = 4, 4
    team, _ = run_team(dc.likelihood_consensus(sc, num_rounds=3), sc,
                       lambda t: dc.ring_graph(a), a, 64, steps)
    iu = np.triu_indices(3)
    for coeffs in np.asarray(team.shared.coeffs):
        h = np.zeros((3, 3))
        h[iu] = coeffs[4:]
        h = h + h.T  # u_k^2 enters the Hessian twice, u_k u_l (k < l) once
        assert np.abs(h).max() > 0  # the teammates' data did enter
        # float32 eigen-decompositions of a sum of projected pieces: 1e-4 of their scale.
        assert np.linalg.eigvalsh(h).max() <= 1e-4 * np.abs(h).max()
    assert np.all(np.isfinite(np.asarray(team.filters.log_evidence)))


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
    errors, consensus = {}, {}
    for rounds in (1, 30):
        scheme = dc.likelihood_consensus(sc, num_rounds=rounds)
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


# -- names that went private ------------------------------------------------------------------
@pytest.mark.parametrize("name", ["gossip", "metropolis_weights", "quadratic_features",
                                  "fit_log_likelihood", "NUM_COEFFS"])
def test_former_public_stages_warn_and_still_resolve(name):
    with pytest.warns(DeprecationWarning, match=f"decentralized.consensus._{name}"):
        value = getattr(dc, name)
    if name == "NUM_COEFFS":
        assert value == NUM_COEFFS
    else:
        assert callable(value)
    with pytest.raises(AttributeError, match="no_such_name"):
        dc.no_such_name  # noqa: B018


def test_former_gossip_still_averages():
    with pytest.warns(DeprecationWarning):
        gossip, metropolis_weights = dc.gossip, dc.metropolis_weights
    x = jax.random.normal(jax.random.key(1), (7, 3))
    w = jnp.broadcast_to(metropolis_weights(dc.ring_graph(7).adjacency), (200, 7, 7))
    # Metropolis weights on a ring of 7 contract the disagreement by their second eigenvalue
    # 1/3 + 2/3 cos(2 pi / 7) = 0.75 per round: after 200 rounds only float32 round-off is left.
    np.testing.assert_allclose(gossip(x, w), jnp.broadcast_to(x.mean(0), (7, 3)), atol=1e-5)
