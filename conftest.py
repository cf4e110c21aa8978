"""Repository-level pytest setup: the tutorials (executed by nbmake) belong to the slow set.

``pytest -m "not slow"`` is the quick set; a notebook runs a whole tutorial, so it is marked
``slow`` here (nbmake items carry no markers of their own).
"""

import pytest


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.suffix == ".ipynb":
            item.add_marker(pytest.mark.slow)
