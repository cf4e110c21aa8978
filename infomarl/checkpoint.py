"""Checkpoints: any pytree of arrays as equinox-serialised leaves plus a JSON header.

``PATH.eqx`` holds the leaves (``equinox.tree_serialise_leaves``; typed PRNG keys as their raw
data), ``PATH.json`` the header with the format version and the SHA-256 of the leaves file.
Both files are written atomically (a temporary file in the same folder, ``fsync``, then
``os.replace``), leaves first: a crash leaves the previous checkpoint or the new one, never a
half-written file, and a header never points at leaves it does not match. No pickle.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "read_header",
           "keys_to_data", "CHECKPOINT_FORMAT"]

CHECKPOINT_FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupted, or does not match the run it is loaded into."""


def _is_key(x) -> bool:
    return (isinstance(x, jax.Array | jax.ShapeDtypeStruct)
            and jnp.issubdtype(x.dtype, jax.dtypes.prng_key))


def keys_to_data(tree):
    """Typed PRNG keys (arrays or ``ShapeDtypeStruct``s) -> their raw ``uint32`` data."""
    def conv(x):
        if not _is_key(x):
            return x
        if isinstance(x, jax.ShapeDtypeStruct):
            return jax.eval_shape(jax.random.key_data, x)
        return jax.random.key_data(x)

    return jax.tree.map(conv, tree)


def _data_to_keys(tree, like):
    """Inverse of :func:`keys_to_data`, following the key leaves of ``like``."""
    def conv(x, y):
        if not _is_key(y):
            return x
        if isinstance(y, jax.ShapeDtypeStruct):  # keys of this library: the default impl
            return jax.random.wrap_key_data(x)
        return jax.random.wrap_key_data(x, impl=jax.random.key_impl(y))

    return jax.tree.map(conv, tree, like)


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        if hasattr(os, "O_DIRECTORY"):  # make the rename itself durable
            dir_fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(path, tree, header: dict) -> Path:
    """Write ``tree`` (any pytree of arrays, e.g. a :class:`TrainState`) and a JSON header.

    ``PATH.eqx`` holds the leaves (``equinox.tree_serialise_leaves``; PRNG keys as their raw
    data); ``PATH.json`` the header plus the format version and the SHA-256 of the leaves
    file. Both are written atomically (temporary file, then ``os.replace``), leaves first.

    Args:
        path: the checkpoint's path without suffix.
        tree: the pytree.
        header: JSON-ready description (config, env, step, spaces ...).

    Returns:
        the header's path.
    """
    path = Path(path)
    leaves_path, header_path = path.with_suffix(".eqx"), path.with_suffix(".json")
    digest = hashlib.sha256()

    def write_leaves(f):
        class Tee:
            def write(self, b):
                digest.update(b)
                return f.write(b)

        eqx.tree_serialise_leaves(Tee(), keys_to_data(tree))

    _atomic_write(leaves_path, write_leaves)
    full = {"format": CHECKPOINT_FORMAT, **header, "sha256": digest.hexdigest(),
            "leaves": leaves_path.name}
    _atomic_write(header_path, lambda f: f.write(json.dumps(full, indent=1).encode()))
    return header_path


def read_header(path) -> dict:
    """The JSON header of the checkpoint at ``path`` (with or without suffix).

    Raises:
        CheckpointError: missing or unreadable header.
    """
    header_path = Path(path).with_suffix(".json")
    if not header_path.is_file():
        raise CheckpointError(f"no checkpoint header at {str(header_path)!r}")
    try:
        header = json.loads(header_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"checkpoint header {str(header_path)!r} is not valid JSON: "
                              f"{err}") from err
    if not isinstance(header, dict) or header.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint header {str(header_path)!r} has an unknown format "
                              f"{header.get('format') if isinstance(header, dict) else None!r}"
                              f" (expected {CHECKPOINT_FORMAT})")
    return header


def load_checkpoint(path, like, expect: dict | None = None):
    """Read a checkpoint written by :func:`save_checkpoint` into the structure of ``like``.

    Args:
        path: the checkpoint's path (with or without suffix).
        like: a pytree of the same structure, shapes and dtypes: arrays or
            ``jax.ShapeDtypeStruct``s (``jax.eval_shape`` of an ``init``: nothing is computed).
        expect: header entries that must match (e.g. ``{"algorithm": "vm3ac", ...}``).

    Returns:
        ``(tree, header)``.

    Raises:
        CheckpointError: missing files, a header that does not match ``expect``, a leaves file
            whose SHA-256 differs from the header's (corrupted), or leaves that do not fit
            ``like`` (a checkpoint of another model).
    """
    header = read_header(path)
    for k, v in (expect or {}).items():
        if header.get(k) != v:
            raise CheckpointError(f"checkpoint mismatch: {k!r} is {header.get(k)!r} in the "
                                  f"checkpoint but {v!r} here")
    leaves_path = Path(path).with_suffix(".eqx")
    if not leaves_path.is_file():
        raise CheckpointError(f"checkpoint leaves file {str(leaves_path)!r} is missing")
    data = leaves_path.read_bytes()
    if hashlib.sha256(data).hexdigest() != header.get("sha256"):
        raise CheckpointError(f"checkpoint {str(leaves_path)!r} is corrupted (its SHA-256 "
                              f"does not match the header's)")
    try:
        tree = eqx.tree_deserialise_leaves(io.BytesIO(data), keys_to_data(like))
    except Exception as err:  # equinox/numpy raise several types on a shape mismatch
        raise CheckpointError(f"checkpoint {str(leaves_path)!r} does not fit this model: "
                              f"{err}") from err
    return _data_to_keys(tree, like), header
