"""Array and key aliases shared across infomarl."""

from typing import TypeAlias

import jax

__all__ = ["Array", "ArrayLike", "PRNGKey"]

Array: TypeAlias = jax.Array
ArrayLike: TypeAlias = jax.typing.ArrayLike
#: A typed key from ``jax.random.key`` (legacy ``PRNGKey`` uint32 keys also work).
PRNGKey: TypeAlias = jax.Array
