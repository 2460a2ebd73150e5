"""Batch shapes: a batch of fewer than `LARGEST` samples runs padded to one of a few sizes,
or is computed in blocks of `LARGEST`.

Every batch size is a compiled program of its own, and XLA:CPU computes arrays of only a
few samples by other loops than large ones, so the same sample may differ in its last bit
between a batch of 5 and a batch of 500. A small batch runs padded (its first sample repeated)
to the next of 64, 128, ..., `LARGEST`: few programs, and each sample the bits it has in a
large batch (one whose size is a multiple of 64: the last few samples of other sizes may run
by a loop of their own too). From `LARGEST` samples on a batch runs as it is (a study's
chunks: one program per study, nothing copied), or, where a program per batch size costs more
than the copy (the wind sampler), in `blocks` of `LARGEST` samples.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

SMALLEST = 64  # samples
LARGEST = 1024  # samples: larger batches are not padded


def padded_size(n: int) -> int:
    """The batch size a batch of n samples runs at."""
    if n >= LARGEST:
        return n
    size = SMALLEST
    while size < n:
        size *= 2
    return size


def padding(n: int) -> np.ndarray | None:
    """Row indices (padded_size(n),) padding a batch of n >= 1 samples (its first repeated),
    or None when it runs as it is."""
    size = padded_size(n)
    if size == n:
        return None
    return np.concatenate([np.arange(n), np.zeros(size - n, int)])


def padded(f: Callable[..., Any], *arrays: Any) -> Any:
    """f(*arrays) of a batch (the arrays' first axis) run at its padded size: the first n
    rows of every result f gives for the padded arrays."""
    n = len(arrays[0])
    rows = padding(n) if n else None
    if rows is None:
        return f(*arrays)
    return first_rows(f(*(a[rows] for a in arrays)), n)


@partial(jax.jit, static_argnums=1)
def first_rows(tree: Any, n: int) -> Any:
    """The first n rows of every array in a pytree."""
    return jax.tree.map(lambda a: a[:n], tree)


def blocks(n: int) -> list[np.ndarray]:
    """Row indices (LARGEST,) of the blocks covering a batch of n >= 1 samples, the last
    padded with the batch's first sample."""
    count = -(-n // LARGEST)
    rows = np.concatenate([np.arange(n), np.zeros(count * LARGEST - n, int)])
    return list(rows.reshape(count, LARGEST))


@partial(jax.jit, static_argnums=1)
def joined(parts: list[jax.Array], n: int) -> jax.Array:
    """The first n rows of the blocks' results, stacked."""
    return jnp.concatenate(parts)[:n]
