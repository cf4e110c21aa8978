"""The reward-free MI warm-up (``mi_warmup_updates``): VM3-AC with the marginal bound and the
critic-chosen ``z*`` finds the climbing game's optimum in more seeds than MASAC."""

import jax
import jax.numpy as jnp
import pytest

from infomarl.envs import MatrixGame
from infomarl.policies import vm3ac
from infomarl.tree import take

SEEDS = 8
# The matrix preset on half its budget (its learning rates, temperature and critic): 1 400
# gradient updates after the uniform exploration; for VM3-AC 600 of them reward-free and 4
# latent values (a 4-value latent's warm-up forms its modes faster than 8: its latent head
# starts with larger per-value offsets).
COMMON = dict(total_steps=3_200, buffer_size=3_200)
VM3AC = dict(mi_warmup_updates=600, num_latents=4)


def _optimal_seeds(algorithm: str, z, **overrides) -> int:
    env = MatrixGame("climbing")
    cfg = vm3ac.preset("matrix", algorithm, **COMMON, **overrides)
    state, _ = jax.jit(jax.vmap(vm3ac.make_train(cfg, env)))(
        jax.random.split(jax.random.key(0), SEEDS))
    found = 0
    for s in range(SEEDS):
        policy = take(state.params.policy, s)
        a = vm3ac.act(None, policy, jnp.ones((2, 1)), z)
        found += int(float(env.payoff[a[0], a[1]]) == env.optimal_value)
    return found


@pytest.mark.slow  # two vmapped runs of 8 seeds: ~1 min on a loaded 2-core CPU
def test_warmup_and_zstar_beat_masac_on_climbing():
    """Climbing ([[11, -30, 0], [-30, 7, 6], [0, 0, 5]]): MASAC's independent soft policies
    climb to the sub-optimal equilibrium (1, 1) = 7 (0 of 16 seeds optimal with the full
    preset); after the warm-up the latent values hold different coordinated joint actions,
    and z* is the optimal (0, 0) where one of them does (8 and 5 of two sets of 16 seeds
    with the full preset; 6 of these 8 seeds, MASAC 0, when this test was written).

    Seed count: if each VM3-AC seed is optimal with probability p ~ 0.4 and a MASAC seed
    with probability ~ 0, 8 seeds give at least 2 optimal VM3-AC seeds with probability
    1 - 0.6^8 - 8 * 0.4 * 0.6^7 = 0.89 (the seeds are fixed, so the test is deterministic
    up to the platform's floating point; the margin of 2 leaves room for that)."""
    masac = _optimal_seeds("masac", None)
    vm3 = _optimal_seeds("vm3ac", "best", **VM3AC)
    assert vm3 >= masac + 2, (vm3, masac)
