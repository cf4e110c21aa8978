"""Shared test setup: force JAX onto the CPU and provide a fixed PRNG key."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The CLI's persistent compilation cache stays off in tests (tests/test_cli.py checks it).
os.environ.setdefault("INFOMARL_COMPILATION_CACHE", "off")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_platforms", "cpu")


@pytest.fixture
def key():
    """A fixed typed PRNG key, ``jax.random.key(0)``."""
    return jax.random.key(0)


@pytest.fixture
def x64():
    """Run the test in float64 (``jax.enable_x64``): for checks that two differently compiled
    programs compute the same thing. In float32 their rounding differs by a few ulp (XLA fuses
    and vectorizes each program its own way, and differently on different CPUs), which can
    flip a Metropolis accept or a resampling index and send a particle down another path; in
    float64 the same programs agree to ~1e-14 (measured: bit for bit on the filter tests)."""
    with jax.enable_x64(True):
        yield


# -- a skip for a missing module is a failure ---------------------------------------------------
# Every optional dependency a test needs is installed by the `dev` extra, so a test skipped
# because a module could not be imported (``pytest.importorskip``) means an upstream rename or
# a broken install: report it as a failure, so CI goes red instead of quietly losing coverage.
_MISSING = ("could not import", "No module named")


def _skipped_for_missing_module(report) -> bool:
    if not report.skipped:
        return False
    text = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    return any(m in text for m in _MISSING)


def _fail_missing(report) -> None:
    if _skipped_for_missing_module(report):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.outcome = "failed"
        report.longrepr = f"skipped for a missing module (a dev dependency?): {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_missing(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_missing(outcome.get_result())


# -- a quick exit for xdist workers -------------------------------------------------------------
# At the end of a run execnet gives each worker 5 s to finish and then sends it a SIGINT. A
# worker that has run many tests holds a large heap (compiled programs, traced jaxprs,
# hypothesis' data), and the full garbage collection its teardown triggers could outlast
# that, so the interrupt landed inside hypothesis' gc callback (the Python code that runs at
# the end of each collection), which printed a KeyboardInterrupt traceback. Dropping JAX's
# caches and collecting once here, then freezing what survives (no later collection walks it
# again), makes that teardown short. This hook runs before xdist reports the worker finished.
def pytest_sessionfinish(session, exitstatus):
    import gc

    jax.clear_caches()
    gc.collect()
    gc.freeze()
