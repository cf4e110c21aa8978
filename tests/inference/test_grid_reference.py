"""NUTS and the particle filter held to an exact 3-D grid posterior of a sharp-edged release.

The release: 60 measurements on two sweep legs, one just upwind of the source (all zero
signal) and one 6 m downwind of it (one detection). The plume is exactly zero upwind of the
source, so the posterior has a sharp edge in the downwind coordinate — where NUTS from the
prior diverges (~30 % of transitions) and gets lost on the no-signal plateau — and a funnel
towards it (a source close upwind of the detecting leg needs a narrow plume and a high rate).
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.experiments.demo import default_scenario, lawnmower
from infomarl.inference import mcmc
from infomarl.inference import particle_filter as pf
from infomarl.plumes import SourceParams


def grid_posterior(scenario, xy, y, axes):
    """Mean and sd ``[3]`` of the posterior by quadrature on the regular grid ``axes``."""
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    pad = -len(grid) % 4096
    theta = jnp.asarray(np.concatenate([grid, np.repeat(grid[:1], pad, 0)]), jnp.float32)

    def log_joint(t):
        return scenario.log_joint(SourceParams(t[0], t[1], t[2]), xy, y)

    lj = np.asarray(jax.lax.map(jax.vmap(log_joint), theta.reshape(-1, 4096, 3)).ravel(),
                    np.float64)[:len(grid)]
    w = np.exp(lj - lj.max())
    w /= w.sum()
    mean = w @ grid
    return mean, np.sqrt(w @ (grid - mean) ** 2), w.reshape([len(a) for a in axes])


@pytest.mark.slow
def test_nuts_and_filter_match_the_exact_grid_posterior():
    scenario = default_scenario()
    xy = jnp.asarray(lawnmower(300)[60:120], jnp.float32)
    y = scenario.simulate(jax.random.key(11), SourceParams(30.0, 55.0, 0.5), xy)
    # 160 x 80 x 80 cells over +-3.6 sd (x), +-12 sd (y), +-5 sd (log_rate) of the posterior:
    # no mass at the faces, cells <= 0.13 sd wide.
    axes = (np.linspace(25, 37, 160), np.linspace(50, 60, 80), np.linspace(-1.5, 2.5, 80))
    mean, sd, w = grid_posterior(scenario, xy, y, axes)
    assert w[[0, -1]].sum() < 1e-6 and w[:, [0, -1]].sum() < 1e-6

    state = pf.init(jax.random.key(0), scenario, 16_000, capacity=60)
    state, _ = pf.run(jax.random.key(1), state, scenario, xy, y)
    # The filter's error on this release is mostly Monte Carlo: over seeds at N = 4000 its
    # mean moved by ~0.4 sd (s.d.), so ~0.2 sd at N = 16000; 2.5 s.e. = 0.5 sd. The sd ratio
    # varied by ~0.15 at N = 4000 (measured, 3 seeds): allow 0.3 at N = 16000.
    z = (np.asarray(state.belief.mean()) - mean) / sd
    np.testing.assert_array_less(np.abs(z), 0.5)
    np.testing.assert_array_less(np.abs(np.asarray(state.belief.std()) / sd - 1), 0.3)

    # NUTS at its defaults (4 chains, target_accept_prob 0.99, dense mass, chains started at
    # draws of its own filter run). Measured over 14 keys (chains started from the 16 000-
    # particle filter above): 0.03-0.25 % divergent in 13 of them (means within 0.08 sd, sds
    # within 9 %); in one a chain got stuck in the funnel next to the edge (4.5 % divergent,
    # R-hat 1.25), which its diagnostics flag. Later, over keys 2-21 of this test's own call,
    # under both of XLA's CPU emitters: 24 of 34 runs passed their diagnostics (<= 1 %
    # divergent, every split-R-hat <= 1.01) and all 24 matched the grid at the tolerances
    # below; the flagged ones include a log_rate sd 25 % too wide at R-hat 1.04. So: the
    # contract is "a run whose diagnostics pass can be trusted"; three keys, every passing run
    # must match the grid, and at least one of the three must pass.
    passed = []
    for k in (2, 3, 4):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", mcmc.NutsDiagnosticsWarning)
            result = mcmc.nuts(jax.random.key(k), scenario, xy, y)
        d = result.diagnostics
        passed.append(d.ok)
        if not d.ok:
            continue
        ess = np.array([d.ess[n] for n in ("x", "y", "log_rate")])
        # Tolerances from NUTS's own ESS: s.e.(mean) = sd / sqrt(ESS), s.e.(sd)/sd ~
        # 1 / sqrt(2 ESS); 4 s.e. each (ESS ~350-700 here: about 0.2 sd and 14 %).
        z = (np.asarray(result.belief.mean()) - mean) / sd
        np.testing.assert_array_less(np.abs(z), 4 / np.sqrt(ess))
        ratio = np.asarray(result.belief.std()) / sd
        np.testing.assert_array_less(np.abs(ratio - 1), 4 / np.sqrt(2 * ess))
    assert any(passed), passed
