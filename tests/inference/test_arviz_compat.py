"""Importing arviz before infomarl must not break numpyro (arviz 1.x loads numpyro lazily)."""

import subprocess
import sys

import pytest

SCRIPT = """
import arviz  # first: with arviz >= 1 this makes numpyro a lazy module
import jax, jax.numpy as jnp
from infomarl.inference.mcmc import nuts
from infomarl.plumes import GaussianPlume, GaussianSensor, Scenario, SourcePrior
sc = Scenario(GaussianPlume(), GaussianSensor(sigma=1.0), SourcePrior(((0.0, 10.0), (0.0, 10.0))))
belief, data = nuts(jax.random.key(0), sc, jnp.ones((3, 2)), jnp.ones(3), num_samples=20,
                    num_warmup=20, num_chains=1, init="prior", warn=False)
assert belief.num_particles == 20
print("ok")
"""


@pytest.mark.slow
def test_arviz_first_then_nuts():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=300, env={"JAX_PLATFORMS": "cpu", **__import__("os").environ})
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok")
