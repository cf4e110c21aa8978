"""Eager input checks used at the public boundary (skipped for traced values)."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "is_concrete",
    "as_float_array",
    "check_finite",
    "check_positive",
    "check_shape_last",
    "check_positive_int",
    "check_out_dir",
]


def is_concrete(*xs) -> bool:
    """True when none of ``xs`` (pytrees) holds a JAX tracer, i.e. values can be inspected."""
    leaves = jax.tree_util.tree_leaves(xs)
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def as_float_array(name: str, x):
    """Convert ``x`` to a floating JAX array, raising ``TypeError`` naming ``name`` otherwise."""
    if isinstance(x, jax.core.Tracer):
        return x
    try:
        arr = jnp.asarray(x)
    except (TypeError, ValueError) as err:
        raise TypeError(f"`{name}` must be array-like of numbers, got {type(x).__name__}") from err
    if arr.dtype == jnp.bool_ or not (
        jnp.issubdtype(arr.dtype, jnp.floating) or jnp.issubdtype(arr.dtype, jnp.integer)
    ):
        raise TypeError(f"`{name}` must hold real numbers, got dtype {arr.dtype}")
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    return arr


def check_finite(name: str, x) -> None:
    """Raise ``ValueError`` if a concrete ``x`` holds NaN or +-inf."""
    if is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"`{name}` must be finite (no NaN or inf), got {np.asarray(x)!r}")


def check_positive(name: str, x, *, allow_zero: bool = False) -> None:
    """Raise ``ValueError`` if a concrete ``x`` is not (strictly) positive and finite."""
    if not is_concrete(x):
        return
    arr = np.asarray(x)
    ok = np.all(arr >= 0) if allow_zero else np.all(arr > 0)
    if not (ok and np.all(np.isfinite(arr))):
        what = "non-negative" if allow_zero else "positive"
        raise ValueError(f"`{name}` must be finite and {what}, got {arr!r}")


def check_shape_last(name: str, x, size: int) -> None:
    """Raise ``ValueError`` unless ``x.shape[-1] == size``."""
    shape = jnp.shape(x)
    if len(shape) == 0 or shape[-1] != size:
        raise ValueError(f"`{name}` must have a trailing axis of size {size}, got shape {shape}")


def check_positive_int(name: str, n) -> int:
    """Return ``n`` as a Python int: the one positive-integer check of the library.

    Raises:
        TypeError: ``n`` is not an integer (a bool or a float included).
        ValueError: ``n <= 0``.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"`{name}` must be a positive integer, got {n!r}")
    if n <= 0:
        raise ValueError(f"`{name}` must be a positive integer, got {n}")
    return int(n)


def check_out_dir(name: str, out, *, create: bool = False) -> Path:
    """``out`` as a ``Path`` to an output folder, raising ``ValueError`` naming ``name`` when it
    is an existing file (a run never overwrites a file with a folder). With ``create``, the
    folder (and its parents) is made."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"`{name}` {str(path)!r} is an existing file, not a directory; "
                         "refusing to overwrite it")
    if create:
        path.mkdir(parents=True, exist_ok=True)
    return path
