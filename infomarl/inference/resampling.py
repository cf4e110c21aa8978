"""Resampling schemes, re-exported from ``blackjax.smc.resampling``.

Each has the signature ``(key, weights[N], num_samples) -> indices[num_samples]`` with
normalized ``weights``.
"""

from __future__ import annotations

from collections.abc import Callable

from blackjax.smc.resampling import multinomial, residual, stratified, systematic

__all__ = ["systematic", "stratified", "multinomial", "residual", "METHODS", "get_resampler"]

#: Resampling schemes by name.
METHODS: dict[str, Callable] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
    "residual": residual,
}


def get_resampler(method: str | Callable) -> Callable:
    """Resolve a resampling scheme by name (``"systematic"``, ...) or pass a callable through.

    Raises:
        ValueError: if ``method`` is not a known name.
    """
    if callable(method):
        return method
    if method not in METHODS:
        raise ValueError(f"unknown resampling `method` {method!r}; choose from {sorted(METHODS)}")
    return METHODS[method]
