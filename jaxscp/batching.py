"""Batch shapes: a batch of fewer than `LARGEST` samples runs padded to one of a few sizes.

Every batch size is a compiled program of its own, and XLA:CPU computes arrays of only a
few samples by other loops than large ones, so the same sample may differ in its last bit
between a batch of 5 and a batch of 500. A small batch runs padded (its first sample repeated)
to the next of 64, 128, ..., `LARGEST`: few programs, and each sample the bits it has in a
large batch (one whose size is a multiple of 64: the last few samples of other sizes may run
by a loop of their own too). From `LARGEST` samples on a batch runs as it is (a study's
chunks: one program per study, nothing copied).
"""

from __future__ import annotations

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
