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

import pytest

# The suite is bound by XLA compilation (each test builds its own filter, env or learner).
# LLVM's optimization level 1 instead of XLA's default cuts the backend compile of a VM3-AC
# training program by about 30 % and of a filter step by about 10 % here, and the compiled
# programs ran as fast as at the default level in the same measurement; XLA's own HLO
# passes are unchanged. Set before JAX starts its backend (this conftest is loaded first);
# the notebooks' kernels inherit it. A level already in XLA_FLAGS is left alone.
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _flags:
    os.environ["XLA_FLAGS"] = f"{_flags} --xla_backend_optimization_level=1".strip()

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
