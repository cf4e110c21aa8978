"""Work-arounds for third-party interactions (kept in one place, each with its reason)."""

from __future__ import annotations

import sys

__all__ = ["restore_submodule_attributes"]


def restore_submodule_attributes(package: str = "numpyro") -> None:
    """Re-attach imported submodules of ``package`` to their parent modules.

    ArviZ >= 1.0 registers numpyro as a *lazy* module (``lazy_loader.load("numpyro")``) when
    arviz is imported first. When that lazy module is then loaded, CPython's ``LazyLoader``
    replaces the module's namespace and drops the submodule attributes set while it loaded
    (``numpyro.distributions.distribution`` disappears, and ``numpyro.factor`` fails with
    ``AttributeError``). The submodules are still in ``sys.modules``; this puts them back.
    """
    prefix = package + "."
    for name, module in list(sys.modules.items()):
        if module is None or not name.startswith(prefix):
            continue
        parent_name, _, child = name.rpartition(".")
        parent = sys.modules.get(parent_name)
        if parent is not None and child not in vars(parent):
            setattr(parent, child, module)
