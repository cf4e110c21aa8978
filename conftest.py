"""Repository-level pytest setup.

* Tests compile with XLA's LLVM backend at optimization level 1 (see below).
* The tutorials (executed by nbmake) belong to the slow set: ``pytest -m "not slow"`` is the
  quick set; a notebook runs a whole tutorial, so it is marked ``slow`` here (nbmake items
  carry no markers of their own).
* Longest files first. The suite runs on xdist workers one file at a time (``--dist
  loadfile``, ``--no-loadscope-reorder``), so the wall time is set by whichever file starts
  last: files are ordered by an estimate of their cost (a notebook or a ``slow`` test counts
  for many quick tests), so the notebooks and long statistical files start early and the
  short files fill the end instead of one 90-second notebook running alone.
"""

import os
import subprocess
import sys

import pytest

# The suite is bound by XLA compilation (each test builds its own filter, env or learner):
# about 72 % of its CPU time is XLA's backend compile (measured with jax.monitoring over the
# four longest test files). Two CPU-backend settings cut it, set before JAX starts its backend
# (this conftest is loaded first; xdist workers and the notebooks' kernels inherit them):
# * LLVM's optimization level 1 instead of XLA's default: about 30 % of the backend compile
#   of a VM3-AC training program, 10 % of a filter step; the programs ran as fast.
# * XLA's classic elemental emitters instead of its newer MLIR fusion emitters
#   (``--xla_cpu_use_fusion_emitters=false``): 26 % less compile CPU time again on a filter
#   team step, a VM3-AC and a MASAC training (4 alternating pairs, 17.3-20.4 against
#   23.5-27.2 CPU-s), running as fast.
# A setting already in XLA_FLAGS is left alone. XLA aborts on a flag it does not know, and the
# emitter switch is recent, so it is first tried in a subprocess (once per session, ~2 s).
_OPT_LEVEL, _EMITTERS = "--xla_backend_optimization_level=1", "--xla_cpu_use_fusion_emitters=false"


def _xla_accepts(flags: str) -> bool:
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    probe = [sys.executable, "-c", "import jax; jax.devices()"]
    return subprocess.run(probe, env=env, capture_output=True, timeout=120).returncode == 0


_flags = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _flags:
    _flags = f"{_flags} {_OPT_LEVEL}".strip()
if "xla_cpu_use_fusion_emitters" not in _flags and _xla_accepts(f"{_flags} {_EMITTERS}"):
    _flags = f"{_flags} {_EMITTERS}"
os.environ["XLA_FLAGS"] = _flags

#: Rough cost of one collected item, in units of a quick unit test (used only for ordering).
NOTEBOOK_COST, SLOW_COST, QUICK_COST = 90, 30, 1


def _cost(item) -> int:
    if item.path.suffix == ".ipynb":
        return NOTEBOOK_COST
    return SLOW_COST if item.get_closest_marker("slow") else QUICK_COST


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.suffix == ".ipynb":
            item.add_marker(pytest.mark.slow)
    cost: dict = {}
    for item in items:
        cost[item.path] = cost.get(item.path, 0) + _cost(item)
    # A stable sort: the order of the tests inside a file is kept.
    items.sort(key=lambda item: -cost[item.path])
