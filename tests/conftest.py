"""Shared test setup: force JAX onto the CPU and provide a fixed PRNG key."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_platforms", "cpu")


@pytest.fixture
def key():
    """A fixed typed PRNG key, ``jax.random.key(0)``."""
    return jax.random.key(0)
